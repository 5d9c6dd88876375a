"""The path tracer's direction-sampler interface (`jaxppg.render.sampler`) is enough for a
guide written outside `jaxppg.guiding`: a mixture of the BSDF and the uniform sphere renders
the white furnace's closed form, and the same mixture with a wrong density for NEE's MIS
weights is caught."""
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from estimates import load
from jaxppg import vecmath
from jaxppg.render import bsdf
from jaxppg.render.camera import generate_rays
from jaxppg.render.driver import path_settings
from jaxppg.render.path import trace
from jaxppg.render.sampler import BsdfSampler, VertexSample
from test_render_closed_form import ALBEDO, FURNACE, LE, furnace_radiance

MAX_DEPTH = 4


class SphereMixture(NamedTuple):
    """With probability ``alpha`` the BSDF's draw, else a uniform direction on the sphere:
    density α p_bsdf + (1 − α) / 4π (NEE is weighted against ``pdf``; ``honest`` False
    gives it p_bsdf alone, which biases the image)."""
    alpha: jnp.ndarray
    nee_on: jnp.ndarray
    honest: bool = True

    def locate(self, p):
        return None

    def sample(self, g, region, frame, wi, u) -> VertexSample:
        bs = bsdf.sample_at(g, wi, u[0], u[1:3])
        z = 1.0 - 2.0 * u[4]
        r = jnp.sqrt(jnp.maximum(0.0, 1.0 - z * z))
        phi = 2.0 * math.pi * u[5]
        sphere = jnp.stack([r * jnp.cos(phi), r * jnp.sin(phi), z])
        use_bsdf = u[3] < self.alpha
        direction = jnp.where(use_bsdf, vecmath.to_world(bs.wo, *frame), sphere)
        wo = jnp.where(use_bsdf, bs.wo, vecmath.to_local(sphere, *frame))
        f_cos, p_bsdf = bsdf.eval_pdf_at(g, wi, wo)
        p = self.alpha * p_bsdf + (1.0 - self.alpha) / (4.0 * math.pi)
        ok = use_bsdf & (bs.pdf > 0) | ~use_bsdf
        return VertexSample(direction=direction, weight=jnp.where(ok, f_cos / p, 0.0), pdf=p,
                            delta=jnp.zeros(p.shape, bool), f_cos=f_cos, p_bsdf=p_bsdf,
                            p_guide=jnp.full(p.shape, 1.0 / (4.0 * math.pi)),
                            leaf=jnp.zeros(p.shape, jnp.int32), null=jnp.zeros(p.shape, bool))

    def pdf(self, g, region, frame, p_bsdf, wo):
        mixed = self.alpha * p_bsdf + (1.0 - self.alpha) / (4.0 * math.pi)
        return jnp.where(self.honest, mixed, p_bsdf)

    def survival(self, throughput):
        return BsdfSampler().survival(throughput)

    def selection(self, region):
        return None


def _furnace_mean(tmp_path, sampler, nee, spp=256, seed=2):
    """The furnace's mean radiance over its pixels with ``sampler`` and its standard error."""
    scene = load(FURNACE.format(albedo=ALBEDO, le=LE), tmp_path, max_depth=str(MAX_DEPTH))
    settings = path_settings(scene, nee)
    n = scene.width * scene.height * spp
    pixel = jnp.arange(n, dtype=jnp.int32) % (scene.width * scene.height)
    key = jax.random.key(seed)
    o, d = generate_rays(scene.arrays.camera, scene.width, scene.height, pixel, vecmath.uniform(key, (2, n)))
    radiance, _, _ = jax.jit(lambda s: trace(scene.arrays, settings, key, o, d, s))(sampler)
    values = np.asarray(radiance, np.float64).mean(axis=0)
    return values.mean(), values.std() / np.sqrt(values.size)


@pytest.mark.parametrize("nee", ["never", "always"])
def test_a_sphere_mixture_renders_the_furnace(tmp_path, nee):
    expected = furnace_radiance(MAX_DEPTH)
    mixture = SphereMixture(alpha=jnp.float32(0.5), nee_on=jnp.bool_(True))
    mean, error = _furnace_mean(tmp_path, mixture, nee)
    assert error < 0.01 * expected / 5          # would see a 1 % error
    assert abs(mean - expected) < 5 * error, (mean, expected, error)


def test_a_wrong_density_for_nee_is_caught(tmp_path):
    """NEE's MIS weights taken against p_bsdf while the directions come from the mixture:
    the two weights of a light path no longer sum to one, and the furnace test sees it."""
    expected = furnace_radiance(MAX_DEPTH)
    wrong = SphereMixture(alpha=jnp.float32(0.5), nee_on=jnp.bool_(True), honest=False)
    mean, error = _furnace_mean(tmp_path, wrong, "always")
    assert abs(mean - expected) > 5 * error, (mean, expected, error)
