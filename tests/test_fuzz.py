"""Hostile input: mutated copies of the bundled scenes and meshes either load or fail with one
`JaxppgError` line, never another exception, a numpy warning or a hang; a sample of those
that load renders to a finite image, and a few go through the command line.

Each case starts from a bundled scene (``scenes/*.xml``, ``tests/scenes/*.xml``) shrunk to
8×8 pixels and 1 spp, and applies mutations drawn by hypothesis (derandomized, so every run
draws the same cases): attribute values (out of range, NaN, Inf, huge, negative, empty,
wrong types), plugin types and tags, ids and references, deleted, duplicated, moved and
deeply nested elements, mesh files (truncated, garbage, tokens and bytes replaced), and the
XML's bytes (truncation, non-UTF-8 bytes, encodings, entity expansion). The case is written
to its own folder beside every bundled mesh and image, under the names the scenes use.

The slow test runs ``JAXPPG_FUZZ_CASES`` cases (10,000 by default):
``JAXPPG_FUZZ_CASES=20000 .venv/bin/pytest -m slow tests/test_fuzz.py``.
"""
import os
import re
import shutil
import signal
import subprocess
import sys
import warnings
import xml.etree.ElementTree as ET
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxppg import api
from jaxppg.errors import JaxppgError

ROOT = Path(__file__).resolve().parent.parent
SCENES = sorted((ROOT / "scenes").glob("*.xml")) + sorted((ROOT / "tests" / "scenes").glob("*.xml"))
# Every case folder holds all bundled meshes and images under the names the scenes give them.
MESHES = {"meshes/sphere-320.obj": ROOT / "scenes/meshes/sphere-320.obj",
          "meshes/sphere-5k.ply": ROOT / "scenes/meshes/sphere-5k.ply",
          "ico.obj": ROOT / "tests/scenes/ico.obj",
          **{f"textures/{p.name}": p for p in sorted((ROOT / "scenes" / "textures").glob("*.*"))
             if p.suffix in (".png", ".exr")}}
MESH_NAMES = sorted(MESHES)

FAST_CASES = 300
SLOW_CASES = int(os.environ.get("JAXPPG_FUZZ_CASES", "10000"))
CASE_SECONDS = 60        # a load that takes longer counts as a hang
RENDER_EVERY = 10        # render every 10th case that loads ...
RENDER_PIXELS = 64       # ... when its film is this small ...
RENDERS = {"fast": 2, "slow": 40}   # ... at most this many times per test

VALUES = ["nan", "NaN", "-nan", "inf", "-inf", "Infinity", "1e39", "-1e39", "3.4028236e38",
          "3.4028234e38", "1e38", "1e400", "-1e400", "1e30", "1e20", "1e-45", "1e-400", "0",
          "-0", "-1", "-1e-30", "1", "0.5", "2", "179.9999", "180", "-180", "360", "1e9", "",
          " ", "abc", "1,2", "1, 2, 3", "1 2 3 4", "0, 0, 0", "1e39, 0, 0", "true", "false",
          "2147483647", "2147483648", "4294967296", "46341", "9223372036854775807",
          "9223372036854775808", "-9223372036854775809", "9" * 30, "9" * 5000, "$res", "$spp",
          "$nope", "$", "1_0", "0x10", "\u0661\u0662", "1e", ".", "+", "ggx", "beckmann", "bk7",
          "Au", "none", "x", "y", "diagonal", "smaller", "\n", "a\nb", "\t", "\x85", "\u2028",
          "&", "<", "\u00e9", "\U0001f600", "meshes/sphere-320.obj", "meshes/sphere-5k.ply",
          "ico.obj", "missing.obj", "scene.xml", "/dev/null", "/", ".", "..", "meshes"]
VALUE = st.one_of(st.sampled_from(VALUES), st.floats().map(repr),
                  st.integers(-2 ** 70, 2 ** 70).map(str),
                  st.text(st.characters(blacklist_categories=("Cs", "Cc")), max_size=12))
ATTRIBUTES = ["value", "name", "type", "id", "x", "y", "z", "angle", "origin", "target", "up",
              "version", "filename", "foo"]
TYPES = ["diffuse", "conductor", "roughconductor", "dielectric", "roughdielectric", "twosided",
         "plastic", "rectangle", "cube", "obj", "ply", "sphere", "area", "constant", "point",
         "perspective", "orthographic", "hdrfilm", "box", "gaussian", "independent", "path",
         "guided_path", "volpath", "", "foo"]
TAGS = ["float", "integer", "boolean", "string", "rgb", "spectrum", "point", "vector",
        "transform", "translate", "rotate", "scale", "matrix", "lookat", "bsdf", "shape",
        "emitter", "ref", "sensor", "film", "sampler", "rfilter", "integrator", "default",
        "include", "scene", "texture", "medium", "foo"]
IDS = ["white", "red", "green", "gold", "glass", "light", "floor", "small-box", "nope", ""]
NUMBERS = ("value", "x", "y", "z", "angle", "origin", "target", "up")
BYTES = [b"\xff", b"\xfe\xff", b"\xc3\x28", b"\xe2\x82", b"\x00", b"\xef\xbb\xbf", b"\x80\x80",
         b"]]>", b"<!--", b"&bogus;", b"&#0;", b"&#x110000;", b"<", b"\r", b"\x1b[2J"]
ENCODINGS = ["latin-1", "utf-16", "ascii", "foo", "utf-8"]
# Billion laughs: expat's amplification limit must refuse it quickly.
ENTITIES = (b'<!DOCTYPE scene [<!ENTITY a "aaaaaaaaaa">'
            + b"".join(b'<!ENTITY %c "%s">' % (ord("b") + i, b"&%c;" % (ord("a") + i) * 10)
                       for i in range(9))
            + b"]>")


def weighted(**kinds):
    """Mutations ``(kind, *arguments)``; ``kinds`` maps each kind to
    ``(weight, *strategies of its arguments)``."""
    names = [name for name, (weight, *_) in kinds.items() for _ in range(weight)]
    return st.sampled_from(names).flatmap(lambda name: st.tuples(st.just(name), *kinds[name][1:]))


pick = st.integers(0, 2 ** 16)      # an element, attribute or token, modulo their count
MESH_MUTATION = weighted(
    truncate=(2, st.floats(0, 1)),
    garbage=(1, st.binary(max_size=64)),
    text=(1, st.text(max_size=64)),
    token=(4, pick, VALUE),
    bytes=(2, st.floats(0, 1), st.binary(min_size=1, max_size=8)),
    no_faces=(1,),
)
MUTATION = weighted(
    value=(10, pick, pick, VALUE),
    attribute=(1, pick, st.sampled_from(ATTRIBUTES), VALUE),
    type=(2, pick, st.sampled_from(TYPES)),
    tag=(1, pick, st.sampled_from(TAGS)),
    delete=(2, pick),
    duplicate=(2, pick),
    move=(2, pick, pick, pick),
    drop_attribute=(1, pick, pick),
    id=(1, pick, st.sampled_from(IDS)),
    ref=(1, pick, st.sampled_from(IDS), st.booleans()),
    wrap=(1, pick, st.sampled_from(TAGS)),
    nest=(1, pick, st.integers(1, 300)),
    mesh=(6, st.sampled_from(MESH_NAMES), MESH_MUTATION),
)
BYTE_MUTATION = weighted(
    none=(40,),
    truncate=(2, st.floats(0, 1)),
    insert=(4, st.floats(0, 1), st.sampled_from(BYTES)),
    encoding=(1, st.sampled_from(ENCODINGS)),
    entities=(1,),
)


@st.composite
def cases(draw, min_mutations=1):
    """``(scene, element and mesh mutations, XML byte mutation)``."""
    scene = draw(st.sampled_from(SCENES))
    mutations = draw(st.lists(MUTATION, min_size=min_mutations, max_size=3))
    return scene.relative_to(ROOT).as_posix(), mutations, draw(BYTE_MUTATION)


# --- applying a case ------------------------------------------------------------------------

def shrunk(scene):
    """The scene's element tree at 8×8 pixels and 1 spp."""
    root = ET.parse(ROOT / scene).getroot()
    for node in root.iter():
        name, value = node.get("name"), node.get("value", "")
        if node.tag == "default" and name in ("res", "spp"):
            node.set("value", "8" if name == "res" else "1")
        elif node.tag == "integer" and name in ("width", "height") and "$" not in value:
            node.set("value", "8")
        elif node.tag == "integer" and name == "sample_count" and "$" not in value:
            node.set("value", "1")
    return root


def _parents(root):
    return {child: parent for parent in root.iter() for child in parent}


def mutate_tree(root, mutation, meshes):
    """Apply one element mutation in place (indices pick elements modulo their count)."""
    kind, *args = mutation
    nodes = list(root.iter())
    node = nodes[args[0] % len(nodes)] if kind != "mesh" else None
    parent = _parents(root).get(node)
    if kind == "value":
        names = [n for n in NUMBERS if n in node.attrib] or sorted(node.attrib) or ["value"]
        node.set(names[args[1] % len(names)], args[2])
    elif kind == "attribute":
        node.set(args[1], args[2])
    elif kind == "type":
        node.set("type", args[1])
    elif kind == "tag":
        node.tag = args[1]
    elif kind == "delete" and parent is not None:
        parent.remove(node)
    elif kind == "duplicate" and parent is not None:
        parent.insert(list(parent).index(node), ET.fromstring(ET.tostring(node)))
    elif kind == "move" and parent is not None:
        parent.remove(node)
        targets = list(root.iter())
        target = targets[args[1] % len(targets)]
        target.insert(args[2] % (len(target) + 1), node)
    elif kind == "drop_attribute" and node.attrib:
        del node.attrib[sorted(node.attrib)[args[1] % len(node.attrib)]]
    elif kind == "id":
        node.set("id", args[1])
    elif kind == "ref":
        ref = ET.SubElement(node, "ref", id=args[1])
        if args[2]:
            ref.set("name", "bsdf")
    elif kind == "wrap" and parent is not None:
        wrapper = ET.Element(args[1], type="diffuse", name="inner")
        parent.insert(list(parent).index(node), wrapper)
        parent.remove(node)
        wrapper.append(node)
    elif kind == "nest":
        for _ in range(args[1]):
            node = ET.SubElement(node, "bsdf", type="twosided")
        ET.SubElement(node, "bsdf", type="diffuse")
    elif kind == "mesh":
        name, change = args
        meshes[name] = mutate_mesh(meshes[name] if name in meshes else MESHES[name].read_bytes(),
                                   change)
        if not any(n.get("value") == name for n in nodes):
            shape = ET.SubElement(root, "shape", type=name.rsplit(".", 1)[1])
            ET.SubElement(shape, "string", name="filename", value=name)


def mutate_mesh(data, change):
    """The bytes of a mesh file after one change."""
    kind, *args = change
    if kind == "truncate":
        return data[:int(args[0] * len(data))]
    if kind == "garbage":
        return args[0]
    if kind == "text":
        return args[0].encode("utf-8", "surrogatepass")
    if kind == "bytes":
        at = int(args[0] * len(data))
        return data[:at] + args[1] + data[at + len(args[1]):]
    if kind == "token":
        tokens = data.split(b" ")
        tokens[args[0] % len(tokens)] = args[1].encode("utf-8", "surrogatepass")
        return b" ".join(tokens)
    if not data.startswith(b"ply"):                    # no_faces: drop the f lines ...
        return b"\n".join(line for line in data.split(b"\n") if not line.startswith(b"f "))
    head, _, body = data.partition(b"end_header\n")
    count = re.search(rb"element vertex (\d+)", head)
    if count is None:
        return data
    vertex = head.split(b"element face")[0]          # ... or keep the (float) vertices alone
    size = int(count.group(1)) * 4 * vertex.count(b"property float")
    return vertex + b"end_header\n" + body[:size]


def mutate_bytes(data, change):
    """The bytes of the XML file after one byte-level change (``none``: unchanged)."""
    kind, *args = change
    if kind == "none":
        return data
    if kind == "truncate":
        return data[:int(args[0] * len(data))]
    if kind == "insert":
        at = int(args[0] * len(data))
        return data[:at] + args[1] + data[at:]
    body = data.split(b"?>", 1)[-1] if data.startswith(b"<?xml") else data
    if kind == "encoding":
        return b'<?xml version="1.0" encoding="%s"?>' % args[0].encode() + body
    return ENTITIES + body.replace(b'version="3.0.0">', b'version="3.0.0">&j;', 1)   # entities


def write_case(folder, case):
    """Write the case's scene and meshes into ``folder``; returns the scene's path."""
    scene, mutations, tail = case
    root, meshes = shrunk(scene), {}
    for mutation in mutations:
        mutate_tree(root, mutation, meshes)
    data = ET.tostring(root, encoding="utf-8")
    data = mutate_bytes(data, tail)
    for name, source in MESHES.items():
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        if name in meshes:
            (folder / name).write_bytes(meshes[name])
        else:
            (folder / name).symlink_to(source)
    path = folder / "scene.xml"
    path.write_bytes(data)
    return path


# --- checking a case ------------------------------------------------------------------------

class Hang(BaseException):
    """A case ran past its time (a BaseException, so no ``except Exception`` swallows it)."""


@contextmanager
def time_limit(seconds):
    def expire(signum, frame):
        raise Hang(f"no result after {seconds} s")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


@contextmanager
def strict_warnings():
    """jaxppg's own warnings pass; a numpy overflow or invalid-value warning is a failure."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        warnings.simplefilter("error", RuntimeWarning)
        yield


def assert_one_line(message, path):
    assert message and len(message.splitlines()) == 1, repr(message)
    assert message.startswith(str(path)), repr(message)


def assert_finite(d):
    """What a scene that loads hands the renderer is finite, its camera sound."""
    for values in (d.p0, d.p1, d.p2, d.n0, d.n1, d.n2, d.area_radiance, d.camera.to_world):
        assert np.all(np.isfinite(values))
    assert d.env_radiance is None or np.all(np.isfinite(d.env_radiance))
    assert 0 < d.camera.fov_x_degrees < 180 and d.camera.width * d.camera.height >= 1


class Fuzzer:
    """Loads cases, renders every `RENDER_EVERY`th one that loads (up to ``renders``); a
    failing case's folder is kept."""

    def __init__(self, base, renders):
        self.base, self.renders = base, renders
        self.count = self.loaded = self.rendered = 0

    def check(self, case):
        self.count += 1
        folder = self.base / f"case-{self.count}"
        with strict_warnings():
            self._load_and_render(write_case(folder, case))
        shutil.rmtree(folder)

    def _load_and_render(self, path):
        try:
            with time_limit(CASE_SECONDS):
                scene = api.load_scene(path)
        except JaxppgError as e:
            assert_one_line(str(e), path)
            return
        self.loaded += 1
        assert_finite(scene.description)
        if (self.loaded % RENDER_EVERY == 0 and self.rendered < self.renders
                and scene.width * scene.height <= RENDER_PIXELS):
            self.rendered += 1
            with time_limit(10 * CASE_SECONDS):
                image = api.render(scene, spp=1, integrator="path").image
            assert image.shape == (scene.height, scene.width, 3)
            assert np.all(np.isfinite(image))


def fuzz_settings(cases_count):
    """The same cases on every run, no time limit per case (`time_limit` bounds hangs)."""
    return settings(max_examples=cases_count, derandomize=True, database=None, deadline=None,
                    suppress_health_check=list(HealthCheck))


def run_fuzzer(tmp_path_factory, cases_count, renders):
    fuzzer = Fuzzer(tmp_path_factory.mktemp("fuzz"), renders)

    @fuzz_settings(cases_count)
    @given(cases())
    def check(case):
        fuzzer.check(case)

    check()
    return fuzzer


def test_mutated_scenes_load_or_fail_in_one_line(tmp_path_factory):
    fuzzer = run_fuzzer(tmp_path_factory, FAST_CASES, RENDERS["fast"])
    print(f"{fuzzer.count} cases, {fuzzer.loaded} loaded, {fuzzer.rendered} rendered")
    assert fuzzer.count >= FAST_CASES and fuzzer.rendered > 0


@pytest.mark.slow
def test_many_mutated_scenes_load_or_fail_in_one_line(tmp_path_factory):
    fuzzer = run_fuzzer(tmp_path_factory, SLOW_CASES, RENDERS["slow"])
    print(f"{fuzzer.count} cases, {fuzzer.loaded} loaded, {fuzzer.rendered} rendered")
    assert fuzzer.count >= SLOW_CASES and fuzzer.rendered > 0


@pytest.mark.slow
@fuzz_settings(4)
@given(case=cases(min_mutations=0))
def test_mutated_scenes_through_the_command_line(tmp_path_factory, case):
    folder = tmp_path_factory.mktemp("cli")
    path = write_case(folder / "case", case)
    result = subprocess.run([sys.executable, "-m", "jaxppg.cli", "render", str(path), "--spp", "1",
                             "--out", str(folder / "x.exr")], capture_output=True, text=True,
                            errors="replace", timeout=10 * CASE_SECONDS, cwd=ROOT)
    assert result.returncode in (0, 2), result.stderr
    assert "Traceback" not in result.stderr, result.stderr
    errors = [line for line in result.stderr.splitlines() if line.startswith("jaxppg: error: ")]
    assert len(errors) == (result.returncode == 2), result.stderr
