"""Mitsuba 3's ``tent`` and ``gaussian`` pixel filters, importance-sampled by the camera
(`jaxppg.render.camera.PixelFilter`, `film_position`).

A pixel's film positions follow its kernel restricted to the image (KS tests against the
closed-form CDF, border pixels included); the loader reads the filters with Mitsuba's names,
defaults and radii; and a checkerboard of emitters seen directly renders as Mitsuba 3 renders
it (block means, where Mitsuba's own box image fails), each pixel's mean at the filtered image
computed here by quadrature (where the kernel not restricted to the image fails at the border).
"""
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import kstest, norm

import jaxppg
from estimates import agreement, bonferroni_z, render_with_variance, z_scores
from jaxppg.errors import SceneError
from jaxppg.guiding import parameters
from jaxppg.guiding.integrator import render_ppg
from jaxppg.render.camera import PixelFilter, film_position
from jaxppg.scene import load_description
from mitsuba_reference import mitsuba_render


def truncated_cdf(kind, radius, a, b):
    """The CDF of the kernel (`PixelFilter`'s formulas) restricted to [a, b]."""
    def below(x):   # ∫ k from −radius to x
        x = np.clip(x, -radius, radius)
        if kind == "tent":
            t = x / radius
            return radius * np.where(t < 0, (1 + t) ** 2 / 2, 1 - (1 - t) ** 2 / 2)
        sigma = radius / 4
        return sigma * np.sqrt(2 * np.pi) * norm.cdf(x / sigma) - np.exp(-8.0) * (x + radius)
    return lambda x: (below(np.clip(x, a, b)) - below(a)) / (below(b) - below(a))


# (kind, radius, pixels along the axis, pixel index): inside, at either border, truncated on
# both sides, and a Gaussian far wider than the image (uniform over it)
OFFSET_CASES = [("gaussian", 2.0, 32, 16), ("gaussian", 2.0, 32, 0), ("gaussian", 2.0, 32, 1),
                ("gaussian", 2.0, 32, 31), ("tent", 1.0, 32, 7), ("tent", 1.0, 32, 0),
                ("tent", 3.7, 4, 1), ("gaussian", 5.2, 3, 2), ("gaussian", 4e4, 8, 3)]


@pytest.mark.parametrize("kind,radius,size,index", OFFSET_CASES)
def test_offsets_follow_the_kernel_restricted_to_the_image(kind, radius, size, index):
    n = 100_000
    u = np.random.default_rng(index).random(n, dtype=np.float32)
    sample = jax.jit(film_position, static_argnums=(0, 2))
    offset = np.asarray(sample(PixelFilter(kind, radius), jnp.full(n, index, jnp.float32),
                               size, jnp.asarray(u)), np.float64) - (index + 0.5)
    a, b = max(-radius, -index - 0.5), min(radius, size - index - 0.5)
    assert a - 1e-5 <= offset.min() and offset.max() <= b + 1e-5
    assert kstest(offset, truncated_cdf(kind, radius, a, b)).pvalue > 1e-3


FILTER_SCENE = """<scene version="3.0.0"><sensor type="perspective">
    <film type="hdrfilm"><integer name="width" value="4"/><integer name="height" value="4"/>
    {rfilter}</film></sensor></scene>"""


@pytest.mark.parametrize("rfilter,kind,radius", [
    ("", "gaussian", 2.0),                                         # Mitsuba's default
    ('<rfilter type="gaussian"><float name="stddev" value="0.3"/></rfilter>', "gaussian", 1.2),
    ('<rfilter type="tent"/>', "tent", 1.0),
    ('<rfilter type="tent"><float name="radius" value="2.5"/></rfilter>', "tent", 2.5),
    ('<rfilter type="box"/>', "box", 0.5),
    # Mitsuba takes any filter of radius ½ for the box
    ('<rfilter type="tent"><float name="radius" value="0.5"/></rfilter>', "box", 0.5),
    ('<rfilter type="gaussian"><float name="stddev" value="0.125"/></rfilter>', "box", 0.5),
])
def test_filters_are_read_as_mitsuba_reads_them(tmp_path, rfilter, kind, radius):
    import mitsuba as mi
    mi.set_variant("scalar_rgb")
    xml = FILTER_SCENE.format(rfilter=rfilter)
    (tmp_path / "scene.xml").write_text(xml)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        f = load_description(tmp_path / "scene.xml").camera.pixel_filter
    assert f.kind == kind and f.radius == pytest.approx(radius, rel=1e-6)
    assert mi.load_string(xml).sensors()[0].film().rfilter().radius() == pytest.approx(radius, rel=1e-6)


def test_without_a_film_the_filter_is_mitsubas_gaussian(tmp_path):
    (tmp_path / "scene.xml").write_text('<scene version="3.0.0"><sensor type="perspective"/></scene>')
    assert load_description(tmp_path / "scene.xml").camera.pixel_filter == PixelFilter("gaussian", 2.0)


@pytest.mark.parametrize("rfilter,message", [
    ('<rfilter type="gaussian"><float name="stddev" value="0"/></rfilter>', "'stddev' must be positive"),
    ('<rfilter type="tent"><float name="radius" value="-1"/></rfilter>', "'radius' must be positive"),
    ('<rfilter type="gaussian"><float name="radius" value="1"/></rfilter>', "radius"),
    ('<rfilter type="sinc"/>', "unsupported rfilter type 'sinc'"),
])
def test_bad_filters_are_refused(tmp_path, rfilter, message):
    (tmp_path / "scene.xml").write_text(FILTER_SCENE.format(rfilter=rfilter))
    with pytest.raises(SceneError, match=message):
        load_description(tmp_path / "scene.xml")


def test_negative_lobed_filters_become_the_box_with_a_warning(tmp_path):
    (tmp_path / "scene.xml").write_text(FILTER_SCENE.format(rfilter='<rfilter type="lanczos"/>'))
    with pytest.warns(UserWarning, match="'lanczos' has negative lobes.*box"):
        assert load_description(tmp_path / "scene.xml").camera.pixel_filter == PixelFilter()


# A 9×9 checkerboard of emitting squares (two radiances, the others empty) turned 17° about
# the view axis, seen directly (max_depth 1) against black: sharp edges everywhere, running
# off the image's borders.
RES, SPP, SIDE, TURN, FOV = 32, 1024, 0.36, 17.0, 40.0
TAN = np.tan(np.radians(FOV / 2))
RADIANCE = np.array([[3.0, 1.5, 0.6], [0.4, 1.2, 2.5]])


def checkerboard(rfilter):
    squares = "".join(
        f'<shape type="rectangle"><transform name="to_world"><scale value="{SIDE / 2}"/>'
        f'<translate x="{i * SIDE:.4f}" y="{j * SIDE:.4f}"/><rotate z="1" angle="{TURN}"/>'
        f'</transform><emitter type="area"><rgb name="radiance" value="'
        f'{", ".join(map(str, RADIANCE[int((3 * i + j) % 4 != 0)]))}"/></emitter></shape>\n'
        for i in range(-4, 5) for j in range(-4, 5) if (i + j) % 2 == 0)
    return f"""<scene version="3.0.0">
    <integrator type="path"><integer name="max_depth" value="1"/></integrator>
    <sensor type="perspective"><float name="fov" value="{FOV}"/>
        <transform name="to_world"><lookat origin="0.05, 0.1, 4" target="0.05, 0.1, 0" up="0, 1, 0"/></transform>
        <film type="hdrfilm"><integer name="width" value="{RES}"/><integer name="height" value="{RES}"/>
            {rfilter}</film>
    </sensor>
    {squares}</scene>"""


def checkerboard_radiance(x, y):
    """Radiance ``[..., 3]`` seen at film positions (x, y) in pixels (also off the image)."""
    wx, wy = 0.05 + (2 * x / RES - 1) * 4 * TAN, 0.1 - (2 * y / RES - 1) * 4 * TAN
    c, s = np.cos(np.radians(TURN)), np.sin(np.radians(TURN))
    i, j = np.round((c * wx + s * wy) / SIDE), np.round((c * wy - s * wx) / SIDE)
    lit = ((i + j) % 2 == 0) & (np.abs(i) <= 4) & (np.abs(j) <= 4)
    return np.where(lit[..., None], RADIANCE[((3 * i + j) % 4 != 0).astype(int)], 0.0)


def filtered_image(pixel_filter, restricted=True, sub=64):
    """A pixel's mean E[L] = ∫∫ k(x − c_x) k(y − c_y) L / ∫∫ k and the variance of one sample,
    E[L²] − E[L]², ``[H, W, 3]`` each (midpoint rule, ``sub`` points per pixel and axis),
    over the image or, ``restricted`` False, the kernel's whole support."""
    pad = int(np.ceil(pixel_filter.radius)) if not restricted else 0
    t = (np.arange(-pad * sub, (RES + pad) * sub) + 0.5) / sub
    centre = np.arange(RES) + 0.5
    d = np.abs(t[None, :] - centre[:, None])
    if pixel_filter.kind == "tent":
        w = np.maximum(0.0, 1 - d / pixel_filter.radius)
    else:
        sigma = pixel_filter.radius / 4
        w = np.where(d <= pixel_filter.radius, np.exp(-d ** 2 / (2 * sigma ** 2)) - np.exp(-8.0), 0.0)
    radiance = checkerboard_radiance(t[None, :], t[:, None])
    total = w.sum(axis=1)
    moments = (np.einsum("py,qx,yxc->pqc", w, w, np.concatenate([radiance, radiance ** 2], -1),
                         optimize=True) / (total[:, None] * total[None, :])[..., None])
    return moments[..., :3], moments[..., 3:] - moments[..., :3] ** 2


FILTERS = {"gaussian": ("", PixelFilter("gaussian", 2.0)),      # the default: no <rfilter>
           "tent": ('<rfilter type="tent"><float name="radius" value="1.5"/></rfilter>',
                    PixelFilter("tent", 1.5))}


@pytest.mark.parametrize("name,integrator", [
    ("gaussian", "path"), pytest.param("tent", "path", marks=pytest.mark.slow),
    pytest.param("gaussian", "ppg", marks=pytest.mark.slow)])
def test_filtered_checkerboard_matches_mitsuba_and_the_filtered_image(tmp_path, name, integrator):
    rfilter, pixel_filter = FILTERS[name]
    path, box = tmp_path / "filtered.xml", tmp_path / "box.xml"
    path.write_text(checkerboard(rfilter))
    box.write_text(checkerboard('<rfilter type="box"/>'))
    scene = jaxppg.load_scene(path)
    assert scene.arrays.camera.pixel_filter == pixel_filter
    if integrator == "path":
        ours, var_ours, _ = render_with_variance(scene, SPP)
    else:
        result = render_ppg(scene, parameters.resolve("improved"), spp=SPP, nee="always")
        ours, var_ours = result.image, result.variance
    ref, var_ref = mitsuba_render(path, SPP)
    check = agreement(ours, var_ours, ref, var_ref)
    assert check.ok, str(check)
    mitsuba_box = agreement(*mitsuba_render(box, SPP), ref, var_ref)
    assert not mitsuba_box.ok, f"the box image passes for {name}: {mitsuba_box}"

    # each pixel's mean against the filtered image, with its exact variance (a pixel that a
    # bright square reaches only in the kernel's tail has too few such samples to estimate
    # its own); the quadrature's error is below 1e-3
    expected, variance = filtered_image(pixel_filter)
    bound = bonferroni_z(ours.size)
    z = z_scores(ours, variance / SPP + 1e-3 ** 2, expected)
    assert np.abs(z).max() < bound, np.unravel_index(np.argmax(np.abs(z)), z.shape)
    border = np.ones((RES, RES), bool)
    border[2:-2, 2:-2] = False
    unrestricted = z_scores(ours, variance / SPP + 1e-3 ** 2,
                            filtered_image(pixel_filter, restricted=False)[0])
    assert np.abs(unrestricted[border]).max() > 2 * bound
