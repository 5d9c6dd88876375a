"""Every bundled scene rendered by jaxppg's path tracer and by Mitsuba 3 agrees, NEE on and off.

Per 8×8-pixel block and channel the two means must agree within a Bonferroni z bound from
both renders' sample variances, and the image means within 1 % — with enough samples that
the standard error of that difference (its channels taken as fully correlated, as a pixel's
are under a white light) is under 0.25 %, so a correct renderer passes the 1 %
test by 4σ and a 2 % error cannot hide. The spp per scene and mode below are what that
needs at 32×32; the expensive cases run with ``-m slow``.
"""
import pytest

import jaxppg
from estimates import agreement, render_with_variance
from mitsuba_reference import AGREEMENT_DEFAULTS, mitsuba_render

SCENES = jaxppg.api.BUNDLED_SCENES
RES = 32
# (scene, nee): spp, slow
CASES = {
    ("cornell-box", "always"): (3072, False),
    ("cornell-box", "never"): (4096, True),
    ("material-spheres", "always"): (1024, False),
    ("material-spheres", "never"): (2048, True),
    ("cornell-box-small-light", "always"): (1024, True),
    ("cornell-box-small-light", "never"): (262144, True),   # heavy tail: se 0.44 % at 65536
    ("cornell-box-glass", "always"): (16384, True),
    ("cornell-box-glass", "never"): (16384, True),
    ("cornell-box-metal", "always"): (4096, True),
    ("cornell-box-metal", "never"): (4096, True),
}


def test_every_bundled_scene_has_cases():
    assert {name for name, _ in CASES} == {p.stem for p in SCENES.glob("*.xml")}


def assert_agrees(ours, var_ours, ref, var_ref):
    check = agreement(ours, var_ours, ref, var_ref)
    assert check.se_relative < 0.0025, f"too few samples for the 1 % test: {check}"
    assert check.ok and abs(check.mean_ratio - 1) < 0.01, str(check)


@pytest.mark.parametrize("name,nee", [pytest.param(*case, marks=[pytest.mark.slow] if slow else [])
                                      for case, (_, slow) in CASES.items()])
def test_bundled_scene_matches_mitsuba(name, nee):
    spp = CASES[name, nee][0]
    path = SCENES / f"{name}.xml"
    defaults = AGREEMENT_DEFAULTS.get(name, {})
    ours, var_ours, _ = render_with_variance(jaxppg.load_scene(path, res=str(RES), **defaults), spp, nee=nee)
    ref, var_ref = mitsuba_render(path, spp, res=RES, **defaults)
    assert_agrees(ours, var_ours, ref, var_ref)
