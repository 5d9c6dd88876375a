"""One-sample MIS between the BSDF and the SD-tree at a path vertex (docs/algorithm.md §6).

With probability α the BSDF is sampled, otherwise the vertex's spatial leaf's sampling
D-tree; either way the direction's density is p_final = α p_bsdf + (1 − α) p_guide and its
weight f·cos / p_final (0 for a draw the BSDF sampler rejected: p_bsdf is the density of the
draws that succeed), p_bsdf being the density of the BSDF's non-delta lobes. Delta-only BSDFs
(and every vertex while the SD-tree is not built yet) sample the BSDF alone:
p_final = p_bsdf, p_guide = 0.

A BSDF with both kinds of lobe (a smooth plastic) is guided, and its BSDF sample may come
from a delta lobe of probability P: the guide cannot draw that direction, so, as in the PPG
reference, it is not a mixture sample: its probability is α P, its weight the lobe's weight
/ α, p_bsdf = P and p_guide = 0, and it counts as a delta sample (no MIS of what it hits).
"""
from typing import NamedTuple

import jax.numpy as jnp

from .. import vecmath
from ..render import bsdf
from ..render.sampler import VertexSample
from . import sdtree


class Guide(NamedTuple):
    """What the path tracer needs of the guiding state during one pass (a pytree): the
    `jaxppg.render.sampler.DirectionSampler` of the BSDF/SD-tree mixture."""
    tree: sdtree.SDTree
    leaf_grid: jnp.ndarray  # int32 [4096] `sdtree.leaf_grid` of the tree: where leaf lookups start
    tables: sdtree.SamplingTables  # `sdtree.sampling_tables` of the tree: where its queries start
    alpha: jnp.ndarray     # [S] BSDF selection probability per spatial node
    built: jnp.ndarray     # [] bool: the sampling trees hold a learned distribution
    nee_on: jnp.ndarray    # [] bool: next-event estimation in this pass (kickstart switches it)

    def locate(self, p):
        """The spatial leaf of each vertex ``p [3, N]``."""
        return sdtree.leaf_index(self.tree, p, self.leaf_grid)[0]

    def sample(self, g, leaf, frame, wi, u) -> VertexSample:
        """`sample` with ``u`` rows (lobe, direction ×2, selection, guide ×2)."""
        return sample(self, g, leaf, frame, wi, u[3], u[0], u[1:3], u[4:6])

    def pdf(self, g, leaf, frame, p_bsdf, wo):
        return mis_pdf(self, g, leaf, p_bsdf, wo)

    def survival(self, throughput):
        """The PPG reference's Russian roulette: clamp(max β, 0.1, 0.99) before the tree is
        built, 0.99 after."""
        return jnp.where(self.built, 0.99, jnp.clip(vecmath.max3(throughput), 0.1, 0.99))

    def selection(self, leaf):
        """α at the vertices (1 while the tree is not built: the BSDF alone)."""
        return jnp.where(self.built, self.alpha[leaf], 1.0)


def make_guide(tree, alpha, built, nee_on, tables=None) -> Guide:
    """The `Guide` of one trace: ``tree`` with what its lookups and draws start from
    (``tables``: its `sdtree.sampling_tables`, computed here when not given)."""
    tables = sdtree.sampling_tables(tree) if tables is None else tables
    return Guide(tree=tree, leaf_grid=sdtree.leaf_grid(tree), tables=tables,
                 alpha=alpha, built=built, nee_on=nee_on)


def p_final(a, p_bsdf, p_guide):
    """The mixture's density α p_bsdf + (1 − α) p_guide."""
    return a * p_bsdf + (1 - a) * p_guide


def guided_here(guide: Guide, g):
    """``bool [N]``: the vertex samples the mixture (smooth BSDF and a built tree); ``g``
    its `bsdf.gather`-ed materials."""
    return bsdf.is_smooth(g) & guide.built


def mis_pdf(guide: Guide, g, leaf, p_bsdf, wo_world):
    """p_final of given world directions (for weighting NEE samples), their BSDF density
    ``p_bsdf`` given."""
    a = guide.alpha[leaf]
    mixed = p_final(a, p_bsdf, sdtree.pdf(guide.tree, leaf, wo_world, guide.tables))
    return jnp.where(guided_here(guide, g), mixed, p_bsdf)


def sample(guide: Guide, g, leaf, frame, wi, u_select, u_lobe, u_dir, u_guide) -> VertexSample:
    """Draw the continuation direction at vertices in spatial ``leaf[N]`` with shading
    ``frame = (s, t, n)``, ``wi`` local, ``g`` the vertices' `bsdf.gather`-ed materials."""
    guided = guided_here(guide, g)
    a = guide.alpha[leaf]
    bs = bsdf.sample_at(g, wi, u_lobe, u_dir)
    use_guide = guided & (u_select >= a)
    direction, p_guide = sdtree.sample_or_pdf(guide.tree, leaf, u_guide,
                                              vecmath.to_world(bs.wo, *frame), use_guide, guide.tables)
    wo_local = jnp.where(use_guide, vecmath.to_local(direction, *frame), bs.wo)
    f_cos, p_bsdf = bsdf.eval_pdf_at(g, wi, wo_local)
    p_mix = p_final(a, p_bsdf, p_guide)
    # a draw the BSDF sampler rejected (e.g. a rough dielectric's reflection off a microfacet
    # that leaves below the surface) is a failed sample of weight 0: p_bsdf counts only the
    # draws that succeed, so weighting the direction by f·cos / p_final would count it twice
    ok = (p_mix > 0) & (use_guide | (bs.pdf > 0))
    weight = vecmath.divide_where(ok, f_cos, p_mix)
    delta = bs.delta & ~use_guide
    mixed = guided & ~delta            # a mixture sample; else the BSDF's alone
    scale = jnp.where(guided, a, 1.0)  # a guided vertex chose the BSDF with probability α
    return VertexSample(
        direction=direction,
        weight=jnp.where(mixed, weight, bs.weight / jnp.where(scale > 0, scale, 1.0)),
        pdf=jnp.where(mixed, p_mix, scale * bs.pdf),
        delta=delta,
        f_cos=jnp.where(mixed, f_cos, bs.weight * bs.pdf),
        p_bsdf=jnp.where(mixed, p_bsdf, bs.pdf),
        p_guide=jnp.where(mixed, p_guide, 0.0),
        leaf=leaf, null=bs.null & ~use_guide)
