"""The Python API refuses unusable arguments with one `JaxppgError` naming the argument, in
Python's terms, before any work starts."""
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
