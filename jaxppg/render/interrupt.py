"""Ending a render early and keeping what it rendered.

The render loops ask a `Stop` between launches and while they wait for one; when it is set
they end with the samples of the launches that completed (the launch in flight is dropped),
and the result says ``partial`` with the reason. Waiting polls rather than blocks, and
compilation runs in a worker thread, so that a signal handler (which Python runs only in the
main thread, between bytecodes) acts within milliseconds, not after a launch or a compile.

`signals` makes SIGINT and SIGTERM set a `Stop` while a render runs; outside a render, and at
a second signal, they end the process at once (`Aborted`).
"""
import signal
import threading
import time
from contextlib import contextmanager

POLL_SECONDS = 0.005
WORKER_NAME = "jaxppg-compile"


class NothingRendered(Exception):
    """The render was stopped before its first launch completed: there is no image."""

    def __init__(self, reason):
        super().__init__(f"stopped by {reason} before any sample was rendered")
        self.reason = reason


class Aborted(BaseException):
    """A signal that ends the process at once (BaseException: no ``except Exception`` keeps it)."""

    def __init__(self, signum):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class Stop:
    """A request to end the render, with its reason (e.g. ``"SIGINT"``); false until `request`."""

    def __init__(self):
        self.reason = None

    def request(self, reason: str):
        self.reason = self.reason or reason

    def __bool__(self):
        return self.reason is not None


def wait(array, stop) -> bool:
    """Wait until ``array`` is computed; False (and stop waiting) as soon as ``stop`` is set."""
    while not array.is_ready():
        if stop:
            return False
        time.sleep(POLL_SECONDS)
    return not stop


def in_thread(work, stop=None):
    """``work()`` run in a worker thread while the main thread stays responsive to signals;
    raises `NothingRendered` if ``stop`` is set first (the worker's result is then dropped;
    the worker runs on, and Python waits for it at exit: see `workers_running`)."""
    result = {}

    def run():
        try:
            result["value"] = work()
        except BaseException as e:          # handed to the main thread below
            result["error"] = e

    if stop:
        raise NothingRendered(stop.reason)
    worker = threading.Thread(target=run, name=WORKER_NAME)
    worker.start()
    while worker.is_alive():
        if stop:
            raise NothingRendered(stop.reason)
        worker.join(POLL_SECONDS * 10)
    if "error" in result:
        raise result["error"]
    return result["value"]


def workers_running() -> bool:
    """Whether a dropped `in_thread` worker (a compilation) still runs. A process that must
    end at once then leaves by ``os._exit``: ending the interpreter under a thread that is
    inside XLA aborts it."""
    return any(t.name == WORKER_NAME and t.is_alive() for t in threading.enumerate())


@contextmanager
def _handling(handler):
    """``handler`` for SIGINT and SIGTERM while inside (in the main thread, the only one
    Python delivers signals to; elsewhere nothing changes); the previous handlers after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


@contextmanager
def signals(stop: Stop):
    """While inside, the first SIGINT or SIGTERM sets ``stop``; a second one raises `Aborted`."""
    def handler(signum, frame):
        if stop:
            raise Aborted(signum)
        stop.request(signal.Signals(signum).name)

    with _handling(handler):
        yield stop


@contextmanager
def aborting_signals():
    """While inside, SIGINT and SIGTERM raise `Aborted` (where there is nothing to keep)."""
    def handler(signum, frame):
        raise Aborted(signum)

    with _handling(handler):
        yield
