"""Mitsuba 3 ``<transform>``: 4×4 float64 matrices composed in document order.

Each operation is applied after the ones before it, so
``<translate/><rotate/><scale/>`` gives ``M = S · R · T`` (a point is translated first).
Points map as ``M [p; 1]``; normals by the inverse transpose of the linear part.
"""
import numpy as np


def identity():
    return np.eye(4)


def translate(v):
    m = np.eye(4)
    m[:3, 3] = v
    return m


def scale(v):
    return np.diag([v[0], v[1], v[2], 1.0])


def rotate(axis, angle_degrees):
    """Rodrigues' rotation ``cos θ I + sin θ [a]× + (1 − cos θ) a aᵀ`` about ``axis``.

    Like Mitsuba 3, the axis is used as given (not normalised).
    """
    a = np.asarray(axis, np.float64)
    theta = np.radians(angle_degrees)
    cross = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    m = np.eye(4)
    m[:3, :3] = np.cos(theta) * np.eye(3) + np.sin(theta) * cross + (1 - np.cos(theta)) * np.outer(a, a)
    return m


def coordinate_system(n):
    """First tangent of Mitsuba's ``coordinate_system(n)`` (Duff et al. 2017) for unit ``n``."""
    sign = 1.0 if n[2] >= 0 else -1.0
    a = -1.0 / (sign + n[2])
    b = n[0] * n[1] * a
    return np.array([1.0 + sign * n[0] * n[0] * a, sign * b, -sign * n[0]])


def look_at(origin, target, up=None):
    """Camera-to-world matrix with columns ``(left, up', dir, origin)``.

    ``dir = normalize(target − origin)``, ``left = normalize(up × dir)``, ``up' = dir × left``
    (Mitsuba's ``Transform::look_at``; camera +x is the image's left). Without ``up``,
    Mitsuba's parser uses the first tangent of ``coordinate_system(dir)``.
    """
    origin = np.asarray(origin, np.float64)
    direction = np.asarray(target, np.float64) - origin
    length = np.linalg.norm(direction)
    if length == 0:
        raise ValueError("origin and target coincide")
    direction = direction / length
    up = coordinate_system(direction) if up is None else np.asarray(up, np.float64)
    left = np.cross(up, direction)
    length = np.linalg.norm(left)
    if not length > 1e-9 * np.linalg.norm(up):
        raise ValueError("the up vector is zero or parallel to the viewing direction")
    left = left / length
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = left, np.cross(direction, left), direction, origin
    return m


def orthonormality_error(m):
    """``max |L Lᵀ − I|`` of the linear part ``L`` of ``m``: 0 for a rotation, mirrored or not;
    Mitsuba's ``Transform::has_scale`` is this above 1e-3."""
    linear = m[:3, :3]
    return float(np.abs(linear @ linear.T - np.eye(3)).max())


def transform_points(m, p):
    """``[N, 3]`` points through the affine 4×4 ``m`` (with the projective divide)."""
    h = p @ m[:3, :3].T + m[:3, 3]
    w = p @ m[3, :3] + m[3, 3]
    return h / w[:, None]


def transform_normals(m, n):
    """``[N, 3]`` normals by the inverse transpose of ``m``'s linear part, normalised
    (a zero or non-invertible result is returned as zero). Directions do not depend on
    scale, so matrix and normals are scaled to unit size first: no tiny or huge transform
    overflows."""
    linear = m[:3, :3] / max(np.abs(m[:3, :3]).max(), np.finfo(np.float64).tiny)
    try:
        inv_t = np.linalg.inv(linear).T
    except np.linalg.LinAlgError:
        return np.zeros_like(n)
    out = _unit_rows(n) @ (inv_t / np.abs(inv_t).max()).T
    length = np.linalg.norm(out, axis=1, keepdims=True)
    return np.where(length > 0, out / np.where(length > 0, length, 1.0), 0.0)


def _unit_rows(v):
    """``v``'s rows divided by their largest absolute entry (zero rows stay zero)."""
    largest = np.abs(v).max(axis=1, keepdims=True)
    return v / np.where(largest > 0, largest, 1.0)
