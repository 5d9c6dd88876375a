"""The ``jaxppg`` command line (options and exit status: README.md, "Rendering").

    jaxppg render [SCENE.xml] [--spp N | --time SECONDS] [--integrator path|ppg]
                  [--preset paper|improved] [--nee never|always|kickstart] [--seed S]
                  [--devices N] [--coordinator HOST:PORT --num-processes N --process-id I]
                  [--set NAME=VALUE ...] [--out IMAGE.exr] [--stats STATS.json]

Writes IMAGE.exr and a tonemapped IMAGE.png beside it (and the stats JSON), all or none;
the output paths are checked before the scene is loaded. Bad input prints one message and
exits with status 2. With several processes (`jaxppg.distributed`: the flags, or the
environment as JAX detects it) only process 0 checks and writes the outputs and prints.

Compiled programs are kept on disk between runs (JAX's persistent compilation cache), as
Mitsuba 3 keeps its kernels in ~/.drjit: in `JAXPPG_CACHE_DIR`, by default
``$XDG_CACHE_HOME/jaxppg`` (``~/.cache/jaxppg``); set it empty to switch that off. A cache that
JAX_COMPILATION_CACHE_DIR names is left as it is.
"""
import argparse
import math
import os
import sys
import warnings
from pathlib import Path

import jax

from . import api, distributed, io
from .render import interrupt
from .render.driver import NEE_MODES
from .guiding import parameters
from .errors import JaxppgError

# exit status of a render ended by a signal (the shell's 128 + signal number)
EXIT_STATUS = {"SIGINT": 130, "SIGTERM": 143}
# `--set` routes the guided integrator's reference parameter names there, `accel` to the
# scene loader, the rest to XML.
PPG_PARAMETERS = tuple(parameters.REFERENCE_NAMES)
ACCEL_PARAMETER = "accel"


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise JaxppgError(message)


def _number(convert, kind, valid, requirement):
    """An argparse type: ``convert(text)`` that is a ``kind`` and passes ``valid``."""
    def parse(text):
        try:
            value = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: expected {kind}") from None
        if not valid(value):
            raise argparse.ArgumentTypeError(f"{text}: {requirement}")
        return value
    return parse


_seconds = _number(float, "a number of seconds", lambda v: 0 < v < math.inf,
                   "must be a positive, finite number of seconds")
_count = _number(int, "a whole number", lambda v: v >= 1, "must be at least 1")
_spp = _count
_id = _number(int, "a whole number", lambda v: v >= 0, "must be at least 0")
_seed = _number(int, "an integer", lambda v: api.SEED_RANGE[0] <= v < api.SEED_RANGE[1],
                "must lie in [-2^63, 2^63)")


def _parser():
    p = _Parser(prog="jaxppg", description="Practical Path Guiding in JAX")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    r = sub.add_parser("render", help="render a Mitsuba 3 XML scene")
    r.add_argument("scene", nargs="?", help="scene file (default: the bundled Cornell box)")
    budget = r.add_mutually_exclusive_group()
    budget.add_argument("--spp", type=_spp, help="samples per pixel (default: the scene's sample_count)")
    budget.add_argument("--time", type=_seconds, dest="seconds", help="time budget in seconds")
    r.add_argument("--integrator", choices=api.INTEGRATORS,
                   help="path or ppg (default: the scene's integrator, path unless it is guided_path)")
    r.add_argument("--preset", choices=("paper", "improved"), help="guided integrator preset")
    r.add_argument("--nee", choices=NEE_MODES,
                   help="next-event estimation (default: always for path, never for ppg; "
                        "kickstart is ppg only)")
    r.add_argument("--seed", type=_seed, default=0)
    r.add_argument("--devices", type=_count,
                   help="local devices (of each process) that share the render (default: all)")
    r.add_argument("--coordinator", metavar="HOST:PORT",
                   help="address of process 0 of a render on several processes (jax.distributed)")
    r.add_argument("--num-processes", type=_count, help="processes of the render")
    r.add_argument("--process-id", type=_id, help="this process's id, 0 … num-processes − 1")
    r.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="a guided-integrator parameter, accel=auto|embree|bvh (the ray-query "
                        "accelerator) or an XML <default> parameter")
    r.add_argument("--out", help="output EXR (default: SCENE-NAME.exr here); a PNG is written beside it")
    r.add_argument("--stats", help="write the stats JSON here")
    return p


def _split_settings(items):
    defaults, guided = {}, {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise JaxppgError(f"--set {item}: expected NAME=VALUE")
        (guided if name in PPG_PARAMETERS else defaults)[name] = value
    return defaults, guided


def _render(args):
    if distributed.requested(args.coordinator, args.num_processes, args.process_id):
        distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    writer = distributed.is_writer()
    defaults, guided = _split_settings(args.set)
    scene_path = args.scene or str(api.DEFAULT_SCENE)
    out = Path(args.out or Path(scene_path).with_suffix(".exr").name)
    if out.suffix.lower() != ".exr":
        raise JaxppgError(f"--out {out}: the image is written as OpenEXR; use a .exr name")
    if writer:
        io.check_output(out, "--out")
        io.check_output(out.with_suffix(".png"), "--out (its PNG preview)")
        if args.stats:
            io.check_output(args.stats, "--stats")
    scene = api.load_scene(scene_path, accel=defaults.pop(ACCEL_PARAMETER, "auto"), **defaults)
    with interrupt.signals(interrupt.Stop()) as stop:
        result = api.render(scene, spp=args.spp, seconds=args.seconds,
                            integrator=args.integrator, nee=args.nee, seed=args.seed,
                            preset=args.preset, params=guided, stop=stop, devices=args.devices)
        stats = result.stats
        if writer:
            io.write_render(out, result.image, args.stats, stats)
    if not writer:
        return EXIT_STATUS.get(stats["partial_reason"], 0)
    print(f"{out}: {stats['width']}x{stats['height']}, {stats['spp']} spp in "
          f"{stats['render_seconds']:.2f} s ({stats['paths_per_second'] / 1e6:.3f} Mpaths/s, "
          f"compile {stats['compile_seconds']:.1f} s, {stats['device']})")
    if stats["partial"]:
        print(f"jaxppg: {stats['partial_reason']}: the render was cut short; the {stats['paths']} "
              "samples taken were written", file=sys.stderr)
    return EXIT_STATUS.get(stats["partial_reason"], 0)


def use_compile_cache():
    """Point JAX's persistent compilation cache at `JAXPPG_CACHE_DIR` (see the module
    docstring); JAX caches the programs that take a second or more to compile."""
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return
    default = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "jaxppg"
    folder = os.environ.get("JAXPPG_CACHE_DIR", str(default))
    if folder:
        jax.config.update("jax_compilation_cache_dir", folder)


def _show_warning(message, category, filename, lineno, file=None, line=None):
    print(f"jaxppg: warning: {message}", file=sys.stderr)


def main(argv=None):
    warnings.showwarning = _show_warning
    try:
        with interrupt.aborting_signals():
            args = _parser().parse_args(argv)
            use_compile_cache()
            return _render(args)
    except JaxppgError as e:
        print(f"jaxppg: error: {e}", file=sys.stderr)
        return 2
    except interrupt.NothingRendered as e:
        print(f"jaxppg: {e}; nothing was written", file=sys.stderr)
        return EXIT_STATUS[e.reason]
    except (interrupt.Aborted, KeyboardInterrupt) as e:
        name = str(e) if isinstance(e, interrupt.Aborted) else "SIGINT"
        print(f"jaxppg: stopped by {name}; nothing was written", file=sys.stderr)
        return EXIT_STATUS[name]


def run():
    """The ``jaxppg`` command: `main`'s status as the process's exit status."""
    status = main()
    # a render stopped by a signal dropped the launch (or compilation) in flight, which runs
    # on: leave without waiting for it (its output is not needed; the files are written)
    if status in EXIT_STATUS.values() or interrupt.workers_running():
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
    sys.exit(status)


if __name__ == "__main__":
    run()
