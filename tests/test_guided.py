"""The guided integrator: schedule, parameters, agreement with Mitsuba 3, learned α behaviour."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxppg
from estimates import agreement, load
from jaxppg import backend, vecmath
from jaxppg.errors import JaxppgError
from jaxppg.guiding import parameters, schedule
from jaxppg.guiding.integrator import _trace_guided, render_ppg
from jaxppg.render import film as film_ops
from jaxppg.render.camera import generate_rays
from jaxppg.render.driver import path_settings
from jaxppg.render.path import trace
from mitsuba_reference import AGREEMENT_DEFAULTS, mitsuba_render

SCENES = jaxppg.api.BUNDLED_SCENES


def test_schedule_doubles_and_the_final_iteration_holds_at_least_half():
    # 64 passes: 1, 2, 4, 8, 16 leave 33, and 33 − 32 = 1 < 2·32, so the last takes all 33
    assert schedule.passes_per_iteration(64, 1) == [1, 2, 4, 8, 16, 33]
    # 16 spp at 4 spp/pass = 4 passes: 1 leaves 3 ≥ 2, then 2 would leave 1 < 4: take 3
    assert schedule.passes_per_iteration(16, 4) == [1, 3]
    assert schedule.passes_per_iteration(1, 1) == [1]
    for budget in range(1, 3000, 7):
        plan = schedule.passes_per_iteration(budget, 1)
        assert sum(plan) == budget and 2 * plan[-1] >= budget
        assert all(p == 2 ** k for k, p in enumerate(plan[:-1]))


def test_automatic_stops_when_the_extrapolated_variance_grows():
    # after iteration 1 (2 passes) with 13 passes left: σ² 1.0 → 13⁻¹ vs 1.5 → 15⁻¹ · 1.5
    assert not schedule.stop_learning([1.5, 1.0], [1, 2], 13)
    assert schedule.stop_learning([1.0, 1.0], [1, 2], 13)     # no improvement: 1/13 > 1/15


def test_automatic_takes_no_decision_on_an_unknown_variance():
    """σ² = 0 (a black image: the light not yet found) or inf (< 2 spp) says nothing about
    how well the distribution guides, so learning goes on, as the combination ignores it."""
    assert not schedule.stop_learning([0.0, 1.0], [1, 2], 13)
    assert not schedule.stop_learning([float("inf"), 1.0], [1, 2], 13)
    assert not schedule.stop_learning([1.0, 0.0], [1, 2], 13)


def test_presets_and_reference_names():
    paper, improved = parameters.resolve("paper"), parameters.resolve("improved")
    assert (paper.sample_combination, paper.spatial_filter, paper.directional_filter,
            paper.bsdf_sampling_fraction_loss, paper.s_tree_threshold, paper.spp_per_pass,
            paper.d_tree_threshold) == ("automatic", "nearest", "nearest", "none", 12000, 4, 0.01)
    assert (improved.sample_combination, improved.spatial_filter, improved.directional_filter,
            improved.bsdf_sampling_fraction_loss, improved.s_tree_threshold, improved.spp_per_pass,
            improved.d_tree_threshold) == ("inversevar", "stochastic", "box", "kl", 4000, 1, 0.01)
    p = parameters.resolve("paper", {"sTreeThreshold": "3000", "maxDepth": "5"}, {"spatialFilter": "box"})
    assert (p.s_tree_threshold, p.spatial_filter, p.sample_combination) == (3000.0, "box", "automatic")
    for bad, needle in [({"spatialFilter": "gaussian"}, "spatialFilter"), ({"sppPerPass": "0"}, "sppPerPass"),
                        ({"bsdfSamplingFraction": "1.5"}, "bsdfSamplingFraction"),
                        ({"sTreeThreshold": "lots"}, "sTreeThreshold"), ({"nosuch": "1"}, "nosuch")]:
        with pytest.raises(JaxppgError, match=needle):
            parameters.resolve(None, bad)


@pytest.mark.slow
def test_a_wavefront_of_the_first_live_paths_gives_them_the_full_batchs_radiance():
    """The final iteration's last batch traces only its first ``count`` passes (``live``
    paths): they get exactly what the full batch gives them (each path's random numbers
    are keyed by its index, also when compacted: N > backend.TRACE_CHUNK), the rest 0, and the film
    counts ``count`` samples per pixel."""
    scene = jaxppg.load_scene(SCENES / "cornell-box.xml", res="16")
    params = parameters.resolve("improved")
    tree = render_ppg(scene, params, spp=8, nee="always").tree
    settings = path_settings(scene, "always")
    passes, count = 160, 97
    n = passes * 16 * 16
    assert n > backend.TRACE_CHUNK
    trace = jax.jit(lambda live: _trace_guided(scene.arrays, settings, params, 16, 16, passes, tree,
                                               jax.random.key(4), jnp.asarray(True),
                                               jnp.asarray(True), live))
    full, full_tally, _ = trace(n)
    part, part_tally, _ = trace(count * 16 * 16)
    full, part = np.asarray(full), np.asarray(part)
    live = count * 16 * 16
    assert np.any(full[:, live:] > 0)
    np.testing.assert_array_equal(part[:, :live], full[:, :live])
    assert not np.any(part[:, live:])
    assert 0 < int(part_tally.rays) < int(full_tally.rays)
    film = film_ops.accumulate(film_ops.empty_film(16 * 16), jnp.asarray(part), count)
    assert np.all(np.asarray(film.samples) == count)
    np.testing.assert_allclose(np.asarray(film_ops.mean(film)),
                               full[:, :live].reshape(3, count, -1).mean(axis=1), rtol=1e-5, atol=1e-7)


def guided(name, spp, nee="never", preset="improved", res=32, seed=0, **overrides):
    scene = jaxppg.load_scene(SCENES / f"{name}.xml", res=str(res), **AGREEMENT_DEFAULTS.get(name, {}))
    return render_ppg(scene, parameters.resolve(preset, overrides), spp=spp, nee=nee, seed=seed)


def assert_matches_mitsuba(result, name, spp_ref, res=32, detectable=0.02):
    """Blocks and image mean agree with Mitsuba 3 within bounds from both renders' variance
    (`estimates.agreement`), with enough samples that an image-mean error of ``detectable``
    is 5 standard errors."""
    ref, var_ref = mitsuba_render(SCENES / f"{name}.xml", spp_ref, res=res,
                                  **AGREEMENT_DEFAULTS.get(name, {}))
    check = agreement(result.image, result.variance, ref, var_ref)
    assert check.se_relative < detectable / 5, f"too few samples to see a {detectable:.0%} error: {check}"
    assert check.ok, str(check)


@pytest.mark.parametrize("preset,nee", [pytest.param("improved", "never", marks=pytest.mark.slow),
                                        ("paper", "always")])
def test_guided_cornell_box_matches_mitsuba(preset, nee):
    result = guided("cornell-box", 384, nee=nee, preset=preset)
    assert sum(it["spp"] for it in result.stats["iterations"]) == 384
    assert_matches_mitsuba(result, "cornell-box", 1024, detectable=0.05)


# Every bundled scene with each preset and NEE mode, except NEE off on the small light: at 32²
# the guide cannot resolve a light of 0.0016 sr, so those renders are path tracing without NEE
# (kickstart: after 128 spp), which needs ~65536 spp before its heavy-tailed error is testable
# (tests/test_render_vs_mitsuba.py). The fast tests above cover the Cornell box's other modes.
MODES = (("improved", "never"), ("improved", "kickstart"), ("improved", "always"), ("paper", "always"))
SLOW_AGREEMENT = ([("cornell-box", "improved", "kickstart"), ("cornell-box", "improved", "always"),
                   ("cornell-box-small-light", "improved", "always"),
                   ("cornell-box-small-light", "paper", "always")]
                  + [(name, preset, nee) for name in ("cornell-box-glass", "cornell-box-metal", "material-spheres")
                     for preset, nee in MODES])


# light reaching the floor only through glass: at 1024 spp the image mean's standard error is
# 0.65–0.8 % (measured), too coarse to see a 2 % error, and at 4096 spp still 0.40 % for
# `paper` with NEE always (the bound is 0.40 %); the Cornell box with NEE off after the
# kickstart: 0.53 % at 1024 spp
SLOW_SPP = {"cornell-box-glass": 8192, ("cornell-box", "kickstart"): 2048}


@pytest.mark.slow
@pytest.mark.parametrize("name,preset,nee", SLOW_AGREEMENT)
def test_guided_bundled_scenes_match_mitsuba(name, preset, nee):
    spp = SLOW_SPP.get((name, nee), SLOW_SPP.get(name, 1024))
    assert_matches_mitsuba(guided(name, spp, nee=nee, preset=preset), name, 4 * spp)


def mean_learned_alpha(result):
    """Mean α over the final iteration's guided vertices: α after all the learning."""
    return result.stats["iterations"][-1]["mean_bsdf_fraction"]


@pytest.mark.slow
def test_learned_alpha_rises_on_near_specular_metal_under_a_large_light():
    assert mean_learned_alpha(guided("cornell-box-metal", 64, nee="never")) > 0.6


@pytest.mark.slow
def test_learned_alpha_falls_on_diffuse_box_with_a_small_light_and_no_nee():
    """Only records whose path later reached the light (F > 0) train α, and with a small light
    and NEE off they are rare; the guide must also first resolve the light within each leaf.
    The reference needs ~1024 spp at 128×128 before guiding pays off here, and so does α:
    it rises while the guide is blurred (0.53 at 64 spp here), then falls (1–2 minutes)."""
    assert mean_learned_alpha(guided("cornell-box-small-light", 1024, nee="never", res=128)) < 0.45


@pytest.mark.slow
def test_huge_radiance_and_tiny_light_stay_finite(tmp_path):
    text = (SCENES / "cornell-box-small-light.xml").read_text()
    text = text.replace('<scale x="0.04" y="0.04" z="0.04"/>', '<scale x="0.0005" y="0.0005" z="0.0005"/>')
    text = text.replace('value="502.0, 381.9, 184.4"', 'value="3e9, 2e9, 1e9"')
    path = tmp_path / "tiny.xml"
    path.write_text(text)
    scene = jaxppg.load_scene(path, res="16")
    result = render_ppg(scene, parameters.resolve("improved"), spp=16, nee="never")
    assert np.all(np.isfinite(result.image)) and np.all(np.isfinite(result.variance))
    for leaf in (result.tree.sampling.sums, result.tree.payload.theta):
        assert np.all(np.isfinite(np.asarray(leaf)))


BSDF_ONLY = """<scene version="3.0.0">
  <integrator type="path"><integer name="max_depth" value="16"/><integer name="rr_depth" value="100"/></integrator>
  <sensor type="perspective">
    <float name="fov" value="50"/>
    <transform name="to_world"><lookat origin="0, 0.6, 2.2" target="0, 0, 0" up="0, 1, 0"/></transform>
    <film type="hdrfilm"><integer name="width" value="16"/><integer name="height" value="12"/><rfilter type="box"/></film>
  </sensor>
  <emitter type="constant"><rgb name="radiance" value="1, 0.8, 0.6"/></emitter>
  <shape type="rectangle">
    <transform name="to_world"><scale value="3"/><rotate x="1" angle="-90"/><translate y="-0.5"/></transform>
    <bsdf type="diffuse"><rgb name="reflectance" value="0.6"/></bsdf>
  </shape>
  <shape type="cube">
    <transform name="to_world"><scale value="0.4"/><rotate x="0.3" y="0.9" z="0.3162278" angle="30"/></transform>
    <bsdf type="roughdielectric"><string name="distribution" value="ggx"/><float name="alpha" value="0.5"/>
      <float name="int_ior" value="1.9"/></bsdf>
  </shape>
</scene>"""


@pytest.mark.slow
def test_guiding_with_alpha_one_traces_the_paths_of_bsdf_sampling(tmp_path):
    """With α = 1 every guided direction is the BSDF's own draw, so a guided trace must give
    each path the radiance the unguided tracer gives it (same rays, same random numbers,
    Russian roulette out of reach): in particular the draws the BSDF sampler rejects (a rough
    dielectric's reflections that leave below the surface) must end the path there too."""
    scene = load(BSDF_ONLY, tmp_path)
    params = parameters.resolve("improved", None, {"bsdfSamplingFractionLoss": "none",
                                                   "bsdfSamplingFraction": "1"})
    tree = render_ppg(scene, params, spp=8, nee="never").tree
    settings = path_settings(scene, "never")
    spp, key = 32, jax.random.key(5)
    guided, _, _ = _trace_guided(scene.arrays, settings, params, scene.width, scene.height, spp,
                                 tree, key, jnp.asarray(True), jnp.asarray(False))
    k_jitter, k_trace = jax.random.split(key)
    pixels = scene.width * scene.height
    origin, direction = generate_rays(scene.arrays.camera, scene.width, scene.height,
                                      jnp.arange(spp * pixels, dtype=jnp.int32) % pixels,
                                      vecmath.uniform(k_jitter, (2, spp * pixels)))
    plain, _, _ = trace(scene.arrays, settings, k_trace, origin, direction)
    plain = np.asarray(plain)
    assert np.mean(plain > 0) > 0.5
    np.testing.assert_allclose(np.asarray(guided), plain, rtol=1e-4, atol=1e-6)
