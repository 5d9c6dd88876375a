"""The Python API refuses unusable arguments with one `JaxppgError` naming the argument, in
Python's terms, before any work starts; a render returns one `RenderResult` whichever the
integrator."""
import numpy as np
import pytest

import jaxppg
from jaxppg.errors import JaxppgError


@pytest.fixture(scope="module")
def scene():
    return jaxppg.load_scene(res=4)


@pytest.mark.parametrize("kwargs,needle", [
    ({"spp": "x"}, "spp='x'"),
    ({"spp": 0}, "spp=0"),
    ({"spp": 2.5}, "spp=2.5"),
    ({"spp": True}, "spp=True"),
    ({"seconds": float("inf")}, "seconds=inf"),
    ({"seconds": float("nan")}, "seconds=nan"),
    ({"seconds": -1}, "seconds=-1"),
    ({"spp": 4, "seconds": 1.0}, "not both"),
    ({"seed": None}, "seed=None"),
    ({"seed": 2 ** 64}, "seed=18446744073709551616"),
    ({"seed": 1.5}, "seed=1.5"),
    ({"integrator": "bdpt"}, "integrator='bdpt'"),
    ({"nee": "sometimes"}, "nee='sometimes'"),
    ({"integrator": "ppg", "preset": "fancy"}, "preset='fancy'"),
    ({"integrator": "ppg", "params": ["sTreeThreshold"]}, "params=['sTreeThreshold']"),
    ({"integrator": "path", "nee": "kickstart"}, "nee 'kickstart'"),
])
def test_bad_render_arguments_are_one_error(scene, kwargs, needle):
    with pytest.raises(JaxppgError) as error:
        jaxppg.render(scene, **kwargs)
    assert needle in str(error.value) and "--" not in str(error.value), str(error.value)


def test_a_path_instead_of_a_scene_says_how_to_load_it():
    with pytest.raises(JaxppgError, match="load_scene"):
        jaxppg.render("scenes/cornell-box.xml", spp=1)


@pytest.mark.parametrize("integrator", ["path", "ppg"])
def test_a_render_is_one_result_whose_variance_is_its_noise(integrator):
    """Two renders of different seeds differ by their noise: (a − b)² over var_a + var_b has
    mean 1 (a variance not divided by the sample count, 16 here, is 16 times too large); the
    guided one also returns its SD-tree and α per spatial node, in [0, 1]."""
    scene = jaxppg.load_scene(res=16)
    a, b = (jaxppg.render(scene, spp=16, integrator=integrator, nee="always", seed=s) for s in (1, 2))
    assert isinstance(a, jaxppg.RenderResult) and a.image.shape == a.variance.shape == (16, 16, 3)
    ratio = np.mean((a.image - b.image) ** 2 / np.maximum(a.variance + b.variance, 1e-12))
    assert 0.5 < ratio < 2, ratio
    if integrator == "path":
        assert a.tree is None and a.alpha is None
    else:
        assert a.alpha.shape == a.tree.payload.theta.shape and np.all((a.alpha >= 0) & (a.alpha <= 1))
