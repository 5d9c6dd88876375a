"""Unpolarised Fresnel reflectance of dielectric and conductor interfaces (Mitsuba 3's forms)."""
import jax.numpy as jnp


def dielectric(cos_theta_i, eta):
    """Fresnel reflectance of a dielectric interface with relative IOR ``eta`` = n_int / n_ext.

    ``cos_theta_i`` is measured against the normal, which points to the exterior; a negative
    value means incidence from the interior. Returns ``(F, cos_theta_t, eta_it, eta_ti)``:
    F = (r_s² + r_p²) / 2 with r_s = (cos_i − η cos_t)/(cos_i + η cos_t),
    r_p = (cos_t − η cos_i)/(cos_t + η cos_i), η = eta_it the IOR ratio across the interface
    (eta_ti = 1/η), and cos_t the signed transmitted cosine (opposite side to cos_i;
    0 under total internal reflection, where F = 1).
    """
    outside = cos_theta_i >= 0.0
    eta_it = jnp.where(outside, eta, 1.0 / eta)
    eta_ti = jnp.where(outside, 1.0 / eta, eta)
    cos_t2 = 1.0 - (1.0 - cos_theta_i * cos_theta_i) * eta_ti * eta_ti
    ci = jnp.abs(cos_theta_i)
    ct = jnp.sqrt(jnp.maximum(cos_t2, 0.0))
    a_s = (ci - eta_it * ct) / jnp.maximum(ci + eta_it * ct, 1e-30)
    a_p = (ct - eta_it * ci) / jnp.maximum(ct + eta_it * ci, 1e-30)
    f = 0.5 * (a_s * a_s + a_p * a_p)
    f = jnp.where(eta == 1.0, 0.0, jnp.where(ci == 0.0, 1.0, f))
    return f, jnp.where(outside, -ct, ct), eta_it, eta_ti


def conductor(cos_theta_i, eta, k):
    """Fresnel reflectance of a conductor with complex relative IOR ``eta + i k`` (per channel).

    The exact unpolarised formula (Moeller, "Optics"): with s² = sin²θ, t = η² − k² − s²,
    a² + b² = √(t² + 4η²k²), a = √((a² + b² + t)/2):
    R_s = (a²+b² + cos² − 2a cos)/(a²+b² + cos² + 2a cos),
    R_p = R_s (cos²(a²+b²) + s⁴ − 2a cos s²)/(cos²(a²+b²) + s⁴ + 2a cos s²), F = (R_s+R_p)/2.
    Mitsuba's ``material="none"`` is eta = 0, k = 1, which gives F = 1.
    """
    c2 = cos_theta_i * cos_theta_i
    s2 = 1.0 - c2
    t = eta * eta - k * k - s2
    ek2 = eta * eta * k * k
    ab2 = jnp.sqrt(t * t + 4.0 * ek2)
    # a² = (a²+b² + t)/2 cancels for t < 0 (e.g. eta = 0, k = 1, where a = 0 exactly and
    # F = 1): there use the equal form 2η²k² / (a²+b² − t)
    a = jnp.sqrt(jnp.where(t > 0.0, 0.5 * (ab2 + t), 2.0 * ek2 / jnp.maximum(ab2 - t, 1e-30)))
    t1 = ab2 + c2
    t2 = 2.0 * cos_theta_i * a
    r_s = (t1 - t2) / jnp.maximum(t1 + t2, 1e-30)
    t3 = ab2 * c2 + s2 * s2
    t4 = t2 * s2
    r_p = r_s * (t3 - t4) / jnp.maximum(t3 + t4, 1e-30)
    return 0.5 * (r_s + r_p)


def diffuse_reflectance(eta):
    """Mitsuba 3's fit of the diffuse Fresnel reflectance, the cosine-weighted hemispherical
    average F_dr = ∫ F(cos θ, η) 2 cos θ dcos θ of a dielectric interface with relative IOR
    ``eta`` (a host-side float), as two polynomial fits in η and 1/η:

    η < 1   F_dr ≈ 0.6681 + 0.7099 η − 1.4399 η² + 0.0636 / η         (Egan and Hilgeman 1973),
    η ≥ 1   F_dr ≈ 0.919317 − 3.4793/η + 6.75335/η² − 7.80989/η³ + 4.98554/η⁴ − 1.36881/η⁵
                                                                       (d'Eon and Irving 2011).
    """
    eta = float(eta)
    if eta < 1.0:
        return 0.6681 + eta * (0.7099 - 1.4399 * eta) + 0.0636 / eta
    coefficients = (0.919317, -3.4793, 6.75335, -7.80989, 4.98554, -1.36881)
    return sum(c * eta ** -k for k, c in enumerate(coefficients))
