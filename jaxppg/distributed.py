"""Several processes rendering one image together (`jax.distributed`).

Each process runs the same render on its local devices; the device mesh
(`jaxppg.render.devices`) spans the devices of all processes, and the collectives that merge
films and training records cross the processes (NCCL between GPUs, gloo between CPUs).
`initialize` starts JAX's distributed runtime: the coordinator address (host:port of
process 0), the number of processes and this process's id come from the arguments, or, when
they are not given, from the environment as JAX detects it (SLURM, Open MPI, or
``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` / ``JAX_PROCESS_ID``). Only process 0
writes the image and the stats.

Every process must take the same decisions (when to stop, how many launches): `agree` makes
each one a collective, true when it is true in any process (so an interrupt of one process
stops them all at the same launch).

Failure: a process other than 0 first waits up to ``timeout`` seconds for the coordinator's
port to accept a connection (`_reach`), and ends with one line naming the address when it
does not (JAX's own client would abort the process with a stack trace); a process whose
peer dies gets an error from JAX's coordination service (missed heartbeats: within
``timeout`` seconds) rather than waiting for ever.
"""
import os
import socket
import time

import jax
import numpy as np

from .errors import JaxppgError

DEFAULT_TIMEOUT = 60
ENVIRONMENT = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")


def requested(coordinator=None, num_processes=None, process_id=None) -> bool:
    """Whether the arguments or the environment ask for several processes."""
    if coordinator is not None or num_processes is not None or process_id is not None:
        return True
    if any(name in os.environ for name in ENVIRONMENT):
        return True
    return int(os.environ.get("SLURM_NTASKS", "1")) > 1 or int(os.environ.get("OMPI_COMM_WORLD_SIZE", "1")) > 1


def initialize(coordinator=None, num_processes=None, process_id=None, timeout=DEFAULT_TIMEOUT):
    """Start JAX's distributed runtime (before any other JAX work); see the module docstring.
    ``coordinator``: ``host:port`` of process 0; ``num_processes``, ``process_id``: this
    render's process count and this process's id (0 … count − 1)."""
    if num_processes is not None and num_processes < 1:
        raise JaxppgError(f"num_processes={num_processes!r}: expected at least 1")
    if process_id is not None and num_processes is not None and not 0 <= process_id < num_processes:
        raise JaxppgError(f"process_id={process_id!r}: expected 0 … {num_processes - 1}")
    coordinator = coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS")
    process_id = process_id if process_id is not None else os.environ.get("JAX_PROCESS_ID")
    if coordinator is not None and process_id is not None and int(process_id) != 0:
        _reach(coordinator, timeout)
    # CPU devices of different processes talk through gloo (unused on GPUs)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                                   process_id=process_id, initialization_timeout=timeout,
                                   heartbeat_timeout_seconds=timeout)
    except (RuntimeError, ValueError) as e:
        raise JaxppgError(f"coordinator {coordinator or 'from the environment'}: {e}") from None


def _reach(coordinator: str, timeout: float):
    """Wait until ``host:port`` accepts a TCP connection; `JaxppgError` after ``timeout`` s."""
    host, _, port = coordinator.rpartition(":")
    if not host or not port.isdigit():
        raise JaxppgError(f"coordinator {coordinator!r}: expected host:port")
    deadline = time.monotonic() + timeout
    while True:
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=1.0):
                return
        except OSError as e:
            if time.monotonic() >= deadline:
                raise JaxppgError(f"coordinator {coordinator}: not reachable within {timeout:g} s "
                                  f"({e.strerror or e}); is process 0 running?") from None
            time.sleep(0.2)


def is_writer() -> bool:
    """Whether this process writes the outputs (process 0)."""
    return jax.process_index() == 0


def own_stop(stop):
    """``stop`` where this process alone decides when to stop; with several processes a stop
    that never triggers (a launch is not abandoned half-way: the next `agree` ends them all)."""
    if jax.process_count() == 1:
        return stop
    from .render.interrupt import Stop
    return Stop()


def stop_reason(stop) -> str:
    """Why a render that every process agreed to stop stops: this process's ``stop``
    reason, or that another process stopped."""
    return stop.reason or "stopped in another process"


def agree(flag: bool) -> bool:
    """``flag`` of every process, or-ed (a collective when there are several processes)."""
    if jax.process_count() == 1:
        return bool(flag)
    from jax.experimental import multihost_utils
    return bool(np.any(multihost_utils.process_allgather(np.bool_(flag))))
