"""How the path tracer draws a continuation direction: the interface a guide implements, and
the BSDF's own sampler, which the unguided tracer uses.

At each vertex the tracer (`jaxppg.render.path`) asks its sampler, a pytree passed into the
traced program:

- ``locate(p)``: the sampler's region of each vertex ``p [3, N]`` (e.g. an SD-tree's
  spatial leaf; None when it has none), handed back to the other calls and recorded;
- ``sample(g, region, frame, wi, u)``: a `VertexSample` for materials ``g`` (`bsdf.gather`),
  the shading ``frame`` (s, t, n), the local incident direction ``wi`` and uniforms
  ``u [6, N]`` (rows 0–2 for the BSDF's draw, as `bsdf.sample_at` takes them, rows 3–5
  for the sampler's own choices);
- ``pdf(g, region, frame, p_bsdf, wo)``: the density with which ``sample`` draws the
  world directions ``wo`` whose BSDF density is ``p_bsdf`` (next-event estimation is
  MIS-weighted against it);
- ``survival(throughput)``: Russian roulette's survival probability;
- ``selection(region)``: the probability of drawing from the BSDF, summed for the stats
  (None: not a mixture);
- ``nee_on``: whether next-event estimation runs in this trace.

A sampler whose ``pdf`` is the density of its ``sample`` keeps the tracer unbiased; the
guided integrator's is `jaxppg.guiding.mixture.Guide`.
"""
from typing import NamedTuple, Protocol

import jax.numpy as jnp

from .. import vecmath
from . import bsdf


class VertexSample(NamedTuple):
    direction: jnp.ndarray  # [3, N] world
    weight: jnp.ndarray     # [3, N] f·cos / pdf (delta: the lobe's weight, / α if guided)
    pdf: jnp.ndarray        # [N] density of the direction (delta: the lobe probability, × α if guided)
    delta: jnp.ndarray      # [N] bool
    f_cos: jnp.ndarray      # [3, N] f·cos (delta: weight · lobe probability)
    p_bsdf: jnp.ndarray     # [N]
    p_guide: jnp.ndarray    # [N]
    leaf: jnp.ndarray       # [N] int32 the sampler's region of the vertex
    null: jnp.ndarray       # [N] bool: a mask's null lobe (`bsdf.BSDFSample.null`)


class DirectionSampler(Protocol):
    """What the path tracer needs of a direction sampler (see the module docstring)."""
    nee_on: object

    def locate(self, p): ...

    def sample(self, g, region, frame, wi, u) -> VertexSample: ...

    def pdf(self, g, region, frame, p_bsdf, wo): ...

    def survival(self, throughput): ...

    def selection(self, region): ...


class BsdfSampler(NamedTuple):
    """The BSDF alone (Mitsuba 3's ``path``): its own draw and density, and Mitsuba's Russian
    roulette, survival min(max β, 0.95)."""
    nee_on: bool = True

    def locate(self, p):
        return None

    def sample(self, g, region, frame, wi, u) -> VertexSample:
        bs = bsdf.sample_at(g, wi, u[0], u[1:3])
        return VertexSample(direction=vecmath.to_world(bs.wo, *frame), weight=bs.weight,
                            pdf=bs.pdf, delta=bs.delta, f_cos=bs.weight * bs.pdf,
                            p_bsdf=bs.pdf, p_guide=jnp.zeros_like(bs.pdf),
                            leaf=jnp.zeros(bs.pdf.shape, jnp.int32), null=bs.null)

    def pdf(self, g, region, frame, p_bsdf, wo):
        return p_bsdf

    def survival(self, throughput):
        return jnp.minimum(vecmath.max3(throughput), 0.95)

    def selection(self, region):
        return None
