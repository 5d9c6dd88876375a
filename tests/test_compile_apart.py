"""Compile time is kept apart from render time: nothing is compiled while a render's clock
runs (a compile there would be counted as rendering or, subtracted, hide the device's work).

The clock is taken to run from the progress bar's creation (after the render's compiles)
to the stats (after its last result is ready). Each render uses an image size no other test
uses, so every shape-dependent operation is new to the process and would compile if the
timed loop called it uncompiled."""
import jax
import pytest

import jaxppg
from jaxppg.guiding import integrator, parameters
from jaxppg.render import driver

from test_guided import SCENES


@pytest.fixture
def compiled_while_timed(monkeypatch):
    """The names of the functions compiled while a render's clock ran."""
    running, compiled = [False], []
    make_progress, make_stats = driver.Progress, driver.run_stats

    def listener(event, duration, fun_name="?", **_):
        if event == "/jax/core/compile/backend_compile_duration" and running[0]:
            compiled.append(fun_name)

    def progress(*args, **kwargs):
        running[0] = True
        return make_progress(*args, **kwargs)

    def run_stats(*args, **kwargs):
        running[0] = False
        return make_stats(*args, **kwargs)

    for module in (driver, integrator):
        monkeypatch.setattr(module, "Progress", progress)
        monkeypatch.setattr(module, "run_stats", run_stats)
    jax.monitoring.register_event_duration_secs_listener(listener)
    yield compiled
    jax.monitoring.unregister_event_duration_listener(listener)


@pytest.mark.slow
def test_nothing_compiles_while_a_guided_render_is_timed(compiled_while_timed):
    scene = jaxppg.load_scene(SCENES / "cornell-box.xml", res="11")
    result = integrator.render_ppg(scene, parameters.resolve("improved"), spp=7, nee="always")
    assert [it["spp"] for it in result.stats["iterations"]] == [1, 2, 4]
    assert compiled_while_timed == []


def test_nothing_compiles_while_a_path_render_is_timed(compiled_while_timed):
    scene = jaxppg.load_scene(SCENES / "cornell-box.xml", res="13")
    driver.render_path(scene, spp=3, nee="always")
    assert compiled_while_timed == []
