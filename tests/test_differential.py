"""Agreement with Mitsuba 3 beyond the bundled scenes (`differential`).

- Scenes that once disagreed, kept as regressions: a Cornell box lit only by a light facing
  the ceiling (NEE's shadow rays stopped on the light itself), a light mirrored by a negative
  scale (NEE read its side from the winding), and two random rooms with meshes under
  non-uniform scales and rotations, dielectrics and mirrored lights.
- Random scenes (`random_scenes`): one seed in the default run, 200 with ``-m slow``,
  ``tests/differential.py --seeds A:B`` for more.
- Per-ray quantities against Mitsuba 3's Python API on random scenes (`differential.check_rays`).

Every comparison's tolerance comes from both renders' variances (`estimates.agreement`); the
image mean's standard error must be small enough that a 3 % error is 5 of them (the errors
these scenes once had were 9–78 %).
"""
from pathlib import Path

import pytest

import jaxppg
from differential import MITSUBA_SPP, check_rays, check_render, check_seed
from mitsuba_reference import mitsuba_render
from random_scenes import random_scene

HERE = Path(__file__).resolve().parent / "scenes"
DETECTABLE = 0.03


def light_facing_up(folder):
    """The bundled Cornell box with its light (0.46 × 0.38, radiance (36.8, 28.0, 13.5)) at
    y = 0.8 facing the ceiling: the room is lit by light bounced off the ceiling alone."""
    text = (jaxppg.api.BUNDLED_SCENES / "cornell-box.xml").read_text()
    light = '<rotate x="1" angle="90"/>\n            <translate x="0" y="0.99" z="0.01"/>'
    assert light in text and 'value="18.387, 13.9873, 6.75357"' in text
    text = text.replace(light, '<rotate x="1" angle="-90"/>\n            <translate x="0" y="0.8" z="0.01"/>')
    text = text.replace('value="18.387, 13.9873, 6.75357"', 'value="36.8, 28.0, 13.5"')
    path = Path(folder) / "light-facing-up.xml"
    path.write_text(text)
    return path


# name: (scene path given a folder, XML defaults)
REGRESSIONS = {
    "light-facing-up": (light_facing_up, {"res": "32", "max_depth": "4"}),
    "mirrored-emitter": (lambda folder: HERE / "mirrored-emitter.xml", {"sx": "-1"}),
    "random-room-1": (lambda folder: HERE / "random-room-1.xml", {"res": "32"}),
    "random-room-2": (lambda folder: HERE / "random-room-2.xml", {"res": "32"}),
}
# (integrator, preset, nee): spp; the fast ones run by default, on every regression scene
MODES = {("path", None, "always"): 1024, ("path", None, "never"): 4096,
         ("ppg", "improved", "never"): 4096, ("ppg", "improved", "always"): 2048,
         ("ppg", "improved", "kickstart"): 4096, ("ppg", "paper", "always"): 2048}
FAST = {("light-facing-up", ("path", None, "always")), ("mirrored-emitter", ("path", None, "always"))}


@pytest.mark.parametrize("name,mode", [
    pytest.param(name, mode, marks=[] if (name, mode) in FAST else [pytest.mark.slow],
                 id="-".join([name] + [m for m in mode if m]))
    for name in REGRESSIONS for mode in MODES])
def test_regression_scene_matches_mitsuba(tmp_path, name, mode):
    make, defaults = REGRESSIONS[name]
    path = make(tmp_path)
    integrator, preset, nee = mode
    spp = MODES[mode]
    reference = mitsuba_render(path, max(MITSUBA_SPP, 2 * spp), **defaults)
    result = check_render(path, integrator, nee=nee, preset=preset or "improved", spp=spp,
                          reference=reference, defaults=defaults)
    assert result.se_relative < DETECTABLE / 5, f"too few samples to see a {DETECTABLE:.0%} error: {result}"
    assert result.ok, str(result)


# seed 11: a hidden light seen from behind (camera rays must pass through it)
FAST_SEEDS = (11,)


@pytest.mark.parametrize("seed", [pytest.param(s, marks=[] if s in FAST_SEEDS else [pytest.mark.slow])
                                  for s in range(200)])
def test_random_scene_matches_mitsuba(tmp_path, seed):
    """``path`` with NEE on and off; ``ppg`` on every fourth seed (`differential.guided_mode`
    cycles through the presets and NEE modes); per-ray checks on the slow seeds."""
    messages = check_seed(seed, tmp_path, guided=seed % 4 == 0, rays=seed not in FAST_SEEDS)
    assert not messages, f"seed {seed} {random_scene(seed).features}: " + "; ".join(messages)


@pytest.mark.parametrize("seed", range(3))
def test_random_scene_rays_match_mitsuba(tmp_path, seed):
    problems = check_rays(random_scene(seed).write(tmp_path), seed=seed)
    assert not problems, "\n".join(problems[:10])
