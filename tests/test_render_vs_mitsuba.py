"""Every bundled scene rendered by jaxppg's path tracer and by Mitsuba 3 agrees, NEE on and off.

Per 8×8-pixel block and channel the two means must agree within a Bonferroni z bound from
both renders' sample variances, and the image means within 1 % — with enough samples that
the standard error of that difference is under 0.25 %, so a correct renderer passes the 1 %
test by 4σ and a 2 % error cannot hide. The spp per scene and mode below are what that
needs at 32×32; the expensive cases run with ``-m slow``.
"""
import numpy as np
import pytest

import jaxppg
from estimates import block_means, bonferroni_z, render_with_variance, z_scores
from mitsuba_reference import AGREEMENT_DEFAULTS, mitsuba_render

SCENES = jaxppg.api.BUNDLED_SCENES
RES = 32
# (scene, nee): spp, slow
CASES = {
    ("cornell-box", "always"): (2048, False),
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
    assert np.all(np.isfinite(ours))
    a, va = block_means(ours, var_ours, 8)
    b, vb = block_means(ref, var_ref, 8)
    z = z_scores(a, va, b, vb)
    assert np.max(np.abs(z)) < bonferroni_z(z.size), np.round(z, 1)
    mean_ours, mean_ref = ours.mean(), ref.mean()
    se = np.sqrt(var_ours.sum() + var_ref.sum()) / ours.size
    assert se < 0.0025 * mean_ref, f"too few samples for the 1 % test: se {se / mean_ref:.4f}"
    assert abs(mean_ours / mean_ref - 1) < 0.01, (mean_ours, mean_ref)


@pytest.mark.parametrize("name,nee", [pytest.param(*case, marks=[pytest.mark.slow] if slow else [])
                                      for case, (_, slow) in CASES.items()])
def test_bundled_scene_matches_mitsuba(name, nee):
    spp = CASES[name, nee][0]
    path = SCENES / f"{name}.xml"
    defaults = AGREEMENT_DEFAULTS.get(name, {})
    ours, var_ours, _ = render_with_variance(jaxppg.load_scene(path, res=str(RES), **defaults), spp, nee=nee)
    ref, var_ref = mitsuba_render(path, spp, res=RES, **defaults)
    assert_agrees(ours, var_ours, ref, var_ref)
