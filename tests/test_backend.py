"""The CPU backend's choices (`jaxppg.backend`) change how the numbers are computed, not which:
with the scheduling choices turned off (``JAXPPG_PLAIN``) a render is the same bit for bit,
and with the polynomials off too it differs only in the last bits of some pixels."""
from pathlib import Path

import jax
import numpy as np
import pytest

import jaxppg
from jaxppg import backend
from jaxppg.errors import JaxppgError
from jaxppg.render.driver import render_path

SCENES = Path(__file__).resolve().parent.parent / "scenes"


def _render(monkeypatch, plain, integrator, name):
    monkeypatch.setenv("JAXPPG_PLAIN", plain)
    jax.clear_caches()          # the choices are read when a program is traced
    scene = jaxppg.load_scene(SCENES / f"{name}.xml", res="16", accel="bvh")
    if integrator == "path":
        return render_path(scene, spp=4, seed=3)[0]
    from jaxppg.guiding import parameters
    from jaxppg.guiding.integrator import render_ppg
    return render_ppg(scene, parameters.resolve("improved"), spp=8, seed=3).image


@pytest.mark.parametrize("integrator,name", [
    ("path", "cornell-box"), ("path", "material-spheres"),
    pytest.param("ppg", "cornell-box", marks=pytest.mark.slow)])
def test_the_cpu_choices_change_no_result(monkeypatch, integrator, name):
    """The Cornell box's 36 triangles are tested one by one, the material spheres' 5778 by
    BVH traversal: both carry `backend.hit_record`s."""
    tuned = _render(monkeypatch, "", integrator, name)
    scheduling = _render(monkeypatch, "once,take,running_count,hit_record", integrator, name)
    plain = _render(monkeypatch, "all", integrator, name)
    jax.clear_caches()
    assert tuned.max() > 0
    np.testing.assert_array_equal(scheduling, tuned)
    np.testing.assert_allclose(plain, tuned, rtol=1e-5, atol=1e-6 * tuned.max())


def test_plain_is_named_and_off_the_cpu(monkeypatch):
    monkeypatch.setenv("JAXPPG_PLAIN", "once, atan2")
    assert backend.plain("once") and backend.plain("atan2") and not backend.plain("take")
    monkeypatch.setenv("JAXPPG_PLAIN", "")
    assert not any(backend.plain(c) for c in backend.CHOICES)
    monkeypatch.setenv("JAXPPG_PLAIN", "onse")
    with pytest.raises(JaxppgError, match="JAXPPG_PLAIN='onse': onse is not one of"):
        backend.plain("once")
    monkeypatch.setenv("JAXPPG_PLAIN", "")
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert all(backend.plain(c) for c in backend.CHOICES)
