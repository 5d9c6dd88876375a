"""Every bundled scene rendered by jaxppg and by Mitsuba 3 agrees, with NEE on and off.

Per 8×8-pixel block and channel the two means must agree within a Bonferroni z bound from
both renders' sample variances, and the image means within 1 %.
"""
import numpy as np
import pytest

import jaxppg
from estimates import block_means, bonferroni_z, render_with_variance, z_scores
from mitsuba_reference import mitsuba_render

SCENES = sorted(jaxppg.api.BUNDLED_SCENES.glob("*.xml"))
RES = 32
SPP = {"always": 256, "never": 1024}


@pytest.mark.parametrize("nee", ["always", "never"])
@pytest.mark.parametrize("path", SCENES, ids=lambda p: p.stem)
def test_bundled_scene_matches_mitsuba(path, nee):
    spp = SPP[nee]
    ours, var_ours, _ = render_with_variance(jaxppg.load_scene(path, res=str(RES)), spp, nee=nee)
    ref, var_ref = mitsuba_render(path, spp, res=RES)
    assert np.all(np.isfinite(ours))
    a, va = block_means(ours, var_ours, 8)
    b, vb = block_means(ref, var_ref, 8)
    z = z_scores(a, va, b, vb)
    assert np.max(np.abs(z)) < bonferroni_z(z.size), np.round(z, 1)
    mean_ours, mean_ref = ours.mean(), ref.mean()
    se = np.sqrt(var_ours.sum() + var_ref.sum()) / ours.size
    assert se < 0.0025 * mean_ref, "too few samples for the 1 % test to be meaningful"
    assert abs(mean_ours / mean_ref - 1) < 0.01, (mean_ours, mean_ref)
