"""Training data for the SD-tree and α from a pass's vertex records (`jaxppg.render.vertices`;
docs/algorithm.md §4).

Local radiance per channel = later radiance / throughput (0 where throughput·p_final < 1e-4,
the reference's cut-off); the recorded scalar is its channel average L, the D-tree gets
(L / p_final)·weight, and α trains on F = the channel average of local radiance · f·cos (as
the reference's ``product``).
"""
from typing import NamedTuple

import jax.numpy as jnp

from .. import vecmath
from ..render.vertices import VertexRecords

from .alpha import SelectionSamples

MIN_THROUGHPUT_PDF = 1e-4


class Training(NamedTuple):
    """Flattened ``[K·N]`` training data of a pass."""
    position: jnp.ndarray    # [3, M]
    direction: jnp.ndarray   # [3, M]
    irradiance: jnp.ndarray  # [M] (L / p_final): the D-tree's value
    weight: jnp.ndarray      # [M] statistical weight (0: not recorded into the D-tree)
    selection: SelectionSamples


def _flat(a):
    """``[K, N] -> [K·N]``, ``[3, K, N] -> [3, K·N]`` (vertex-major within each path batch)."""
    return a.reshape(a.shape[:-2] + (-1,))


def training_data(rec: VertexRecords, record_weight) -> Training:
    """Local radiance at every vertex, as D-tree records and α samples (all finite).

    Row by row (K is small and static): the radiance after vertex i is Σ_{e > i} credit[e],
    gathered from the paths' slots into the row's lanes."""
    k = rec.pdf.shape[0]
    after = [rec.credit[k]] * k                               # Σ_{e > i} credit[e], per path
    for i in reversed(range(k - 1)):
        after[i] = after[i + 1] + rec.credit[i + 1]
    radiance, product = [], []
    for i in range(k):
        later = jnp.take_along_axis(after[i], rec.path[i][None, :], axis=1)   # into the row's lanes
        throughput = rec.throughput[:, i]
        per_channel = rec.valid[i] & (throughput * rec.pdf[i] > MIN_THROUGHPUT_PDF)
        local = vecmath.divide_where(per_channel, later, throughput)
        radiance.append(vecmath.mean3(local))
        product.append(vecmath.mean3(local * rec.f_cos[:, i]))
    radiance, product = jnp.stack(radiance), jnp.stack(product)
    has_pdf = rec.valid & (rec.pdf > 0)
    irradiance = vecmath.divide_where(has_pdf, radiance, rec.pdf)
    ok = has_pdf & jnp.isfinite(irradiance) & jnp.isfinite(radiance)
    selection = SelectionSamples(leaf=_flat(rec.leaf), weight=_flat(jnp.where(ok, record_weight, 0.0)),
                                 product=_flat(jnp.where(ok, product, 0.0)), sample_pdf=_flat(rec.pdf),
                                 p_bsdf=_flat(rec.p_bsdf), p_guide=_flat(rec.p_guide))
    return Training(position=_flat(rec.position), direction=_flat(rec.direction),
                    irradiance=_flat(jnp.where(ok, irradiance, 0.0)),
                    weight=_flat(jnp.where(ok & ~rec.delta, record_weight, 0.0)),
                    selection=selection)
