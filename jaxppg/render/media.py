"""Absorbing homogeneous media: Mitsuba 3's ``homogeneous`` medium of albedo 0 under ``volpath``.

Light crossing a length t of medium m keeps the fraction exp(−σ_t,m · t) per RGB channel
(Beer–Lambert), σ_t,m being the medium's ``sigma_t · scale``. The path tracer multiplies a
path's throughput by it for every segment it travels inside a medium: to the next surface,
to infinity when it escapes to the environment (0 where σ_t > 0), and along NEE's shadow
segment to the light.

Mitsuba 3's ``volpath`` samples this instead: it draws a free-flight distance
s ~ σ_t,c exp(−σ_t,c s) in a channel c picked uniformly per path; reaching the surface at t
first (probability exp(−σ_t,c t)) it weights the throughput by exp(−σ_t t) / exp(−σ_t,c t),
and at a medium interaction before it the path scatters with weight σ_s = albedo · σ_t = 0,
i.e. it ends. The expectation is exp(−σ_t t) in every channel, for any c: the same as the
deterministic attenuation here, which adds no noise of its own. Its shadow rays are
attenuated the same way. (A channel of σ_t = 0 keeps a path that escapes to the environment
in that channel here; Mitsuba's free-flight weight is then 0 · ∞, NaN, and the loader warns.)

Which medium a path is in follows Mitsuba's ``target_medium``: a ray leaving a surface of a
shape with an ``interior`` or ``exterior`` medium is in the exterior one when it goes to the
side of the geometric normal (d · n_g > 0), else in the interior one (−1: vacuum, where
none was given); a surface of any other shape leaves the medium as it was. Camera rays
start in the sensor's medium.
"""
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .. import backend, vecmath

VACUUM = -1


class Media(NamedTuple):
    """The media of a scene on the device (None in a scene without any)."""
    sigma_t: jnp.ndarray    # [3, M] extinction σ_t · scale per medium and channel
    interior: jnp.ndarray   # [P] int32 medium inside each primitive's shape (VACUUM: none)
    exterior: jnp.ndarray   # [P] int32 medium outside it
    sensor: jnp.ndarray     # [] int32 medium the camera is in


def pack(description, order, primitives):
    """`Media` of a `jaxppg.scene.description.MediaDescription` (None gives None): the
    triangles' rows in the accelerator's ``order``, then the analytic shapes', ``primitives``
    rows in all (a scene without triangles has one placeholder primitive)."""
    if description is None:
        return None
    triangles = np.asarray(description.triangles, np.int32).reshape(-1, 2)
    triangles = triangles[order] if len(triangles) else np.full((len(order), 2), VACUUM, np.int32)
    rows = np.concatenate([triangles, np.asarray(description.analytic, np.int32).reshape(-1, 2)])
    assert len(rows) == primitives, (len(rows), primitives)
    return Media(sigma_t=jnp.asarray(np.asarray(description.sigma_t, np.float32).reshape(-1, 3).T),
                 interior=jnp.asarray(rows[:, 0]), exterior=jnp.asarray(rows[:, 1]),
                 sensor=jnp.asarray(description.sensor, jnp.int32))


def camera_media(media: Media, n):
    """``[n]`` int32: the medium every camera ray starts in."""
    return jnp.full((n,), media.sensor, jnp.int32)


def transmittance(media: Media, medium, distance):
    """``[3, N]`` exp(−σ_t · distance) of a segment of ``distance [N]`` (may be inf) in
    ``medium [N]``: 1 in vacuum and in channels where σ_t = 0 (also at infinite distance)."""
    sigma = backend.take(media.sigma_t, jnp.maximum(medium, 0))
    absorbs = (medium >= 0) & (sigma > 0)
    return jnp.where(absorbs, jnp.exp(-jnp.where(absorbs, sigma, 0.0) * distance), 1.0)


def after_surface(media: Media, prim, ng, direction, medium):
    """``[N]`` int32: the medium of a ray leaving primitive ``prim`` (geometric normal ``ng``)
    along ``direction``, from ``medium`` (Mitsuba's ``target_medium`` where the shape has a
    medium of either side)."""
    interior, exterior = backend.take(media.interior, prim), backend.take(media.exterior, prim)
    transition = (interior != VACUUM) | (exterior != VACUUM)
    target = jnp.where(vecmath.dot(direction, ng) > 0, exterior, interior)
    return jnp.where(transition, target, medium)
