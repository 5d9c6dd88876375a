"""Scaling over devices and processes: paths/s of `path` and `ppg` on 1, 2, 4 devices and
on 2 processes, and the cost of the collectives of a guided pass.

    python benchmarks/scaling.py [--scene scenes/cornell-box.xml] [--res 64] [--spp 32]
                                 [--devices 1,2,4] [--processes 2] [--integrators path,ppg]

Each configuration runs in a subprocess of its own. On the CPU the devices are forced host
devices (``--xla_force_host_platform_device_count``), which share the machine's cores: the
figures then measure the overhead of splitting a render, not a speed-up. With GPUs the
real devices are used. The processes run on localhost (gloo collectives on the CPU).

For `ppg` it also times, on the mesh, the collectives one learning call makes with each
reduction (`jaxppg.guiding.integrator._train_on_devices`): ``sum`` (a psum of the building
D-tree sums and weights, plus the gather of α's samples) and ``gather`` (a gather of all
the records), and gives their share of the call (the call's time from the render's stats:
the learning iterations' seconds per call).
"""
import argparse
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

MEASURE = """
import json, sys, time
import numpy as np
SCENE, RES, SPP, DEVICES, INTEGRATOR, PROCESS, PROCESSES, PORT = sys.argv[1:9]
if int(PROCESSES) > 1:
    from jaxppg import distributed
    distributed.initialize(f"127.0.0.1:{PORT}", int(PROCESSES), int(PROCESS))
import jax, jax.numpy as jnp
import jaxppg
from jaxppg.guiding import integrator, schedule, sdtree
from jaxppg.render import devices as mesh_ops
scene = jaxppg.load_scene(SCENE, res=int(RES))
n = int(DEVICES)
out = {"integrator": INTEGRATOR, "devices_per_process": n, "processes": jax.process_count(),
       "device": f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind}"}
if INTEGRATOR == "path":
    stats = jaxppg.render(scene, spp=int(SPP), integrator="path", devices=n).stats
else:
    stats = jaxppg.render(scene, spp=int(SPP), integrator="ppg", preset="improved", devices=n).stats
    learning = [it["seconds"] for it in stats["iterations"][:-1]]
    out["learning_seconds"] = sum(learning)
mesh = mesh_ops.mesh(n)
out.update(devices=stats["devices"], paths_per_second=stats["paths_per_second"],
           render_seconds=stats["render_seconds"], compile_seconds=stats["compile_seconds"])
if INTEGRATOR == "ppg" and mesh is not None and jax.process_count() == 1:
    # the collectives of one learning call, on arrays of its shapes
    tree = sdtree.new(scene.bbox_min, scene.bbox_max)
    m, pixels = 1, scene.width * scene.height      # sppPerPass of the improved preset
    plan = schedule.passes_per_iteration(int(SPP), m)
    # the render's learning calls trace `batch` passes per device (as `render_ppg` sizes them)
    batch = integrator._batch_size(pixels, m, integrator.MAX_LEARNING_PATHS, max(plan[:-1], default=1))
    lanes = batch * m * pixels
    k = integrator.UNBOUNDED_RECORDED_VERTICES
    records = jnp.zeros((mesh.size, 14, k * lanes), jnp.float32)    # a Training's 14 rows
    selection = records[:, :6]
    def summed(sums, weight, selection):
        return (jax.lax.psum(sums, mesh_ops.AXIS), jax.lax.psum(weight, mesh_ops.AXIS),
                mesh_ops.gather_lanes(mesh_ops.local(selection)))
    def gathered(records):
        return mesh_ops.gather_lanes(mesh_ops.local(records))
    S, P = mesh_ops.SHARED, mesh_ops.SPLIT
    reductions = {"sum": (jax.jit(mesh_ops.on_mesh(mesh, summed, (S, S, P), (S, S, S))),
                          mesh_ops.replicated(mesh, (tree.building.sums, tree.build_weight)) + (selection,)),
                  "gather": (jax.jit(mesh_ops.on_mesh(mesh, gathered, (P,), S)), (records,))}
    calls = max(1, sum(-(-2 ** i // (batch * mesh.size)) for i in range(len(stats["iterations"]) - 1)))
    for name, (fn, args) in reductions.items():
        jax.block_until_ready(fn(*args))
        t0 = time.perf_counter()
        for _ in range(5):
            jax.block_until_ready(fn(*args))
        seconds = (time.perf_counter() - t0) / 5
        out[f"{name}_collective_seconds"] = seconds
        out[f"{name}_share"] = seconds / max(out["learning_seconds"] / calls, 1e-9)
if jax.process_index() == 0:
    print("RESULT " + json.dumps(out), flush=True)
"""


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(scene, res, spp, devices, integrator, processes=1, timeout=3600):
    """One configuration in subprocesses: its RESULT dict (from process 0)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAXPPG_CACHE_DIR="")
    if os.environ.get("JAX_PLATFORMS", "cpu") == "cpu" or not _has_gpu():
        env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    port = _free_port()
    procs = [subprocess.Popen([sys.executable, "-c", MEASURE, str(scene), str(res), str(spp), str(devices),
                               integrator, str(i), str(processes), str(port)],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(processes)]
    outputs = [p.communicate(timeout=timeout) for p in procs]
    for p, (_, err) in zip(procs, outputs):
        if p.returncode != 0:
            raise RuntimeError(err[-3000:])
    line = next(line for line in outputs[0][0].splitlines() if line.startswith("RESULT "))
    return json.loads(line[len("RESULT "):])


def _has_gpu():
    import jax
    return jax.default_backend() == "gpu"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default=str(ROOT / "scenes" / "cornell-box.xml"))
    ap.add_argument("--res", type=int, default=64)
    ap.add_argument("--spp", type=int, default=32)
    ap.add_argument("--devices", default="1,2,4")
    ap.add_argument("--processes", type=int, default=2, help="also run this many processes of 1 device (0: not)")
    ap.add_argument("--integrators", default="path,ppg")
    args = ap.parse_args()
    rows = []
    for integrator in args.integrators.split(","):
        base = None
        configs = [(int(n), 1) for n in args.devices.split(",")]
        if args.processes > 1:
            configs.append((1, args.processes))
        for n, processes in configs:
            r = run(args.scene, args.res, args.spp, n, integrator, processes)
            base = base or r["paths_per_second"]
            r["scaling"] = r["paths_per_second"] / base
            rows.append(r)
            extra = "".join(f", {name} collectives {r[f'{name}_collective_seconds'] * 1e3:.1f} ms "
                            f"({r[f'{name}_share']:.1%} of a call)"
                            for name in ("sum", "gather") if f"{name}_share" in r)
            print(f"{integrator:4s} {processes} process(es) x {n} device(s) [{r['device']}]: "
                  f"{r['paths_per_second'] / 1e6:.3f} Mpaths/s, x{r['scaling']:.2f} "
                  f"(render {r['render_seconds']:.1f} s, compile {r['compile_seconds']:.1f} s){extra}",
                  flush=True)
    print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
