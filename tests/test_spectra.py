"""Spectra given as wavelength:value lists or files: the RGB colours jaxppg loads against those
Mitsuba 3 (``scalar_rgb``) holds for the same scene (`mitsuba.traverse`) — reflectances,
a texture's colour, a conductor's unbounded eta and k, and every emitter kind — for random
irregular spectra reaching outside 360–830 nm, with negative values and values above 1;
its CIE tables against Mitsuba's; and bad input refused as Mitsuba refuses it."""
import numpy as np
import pytest

from jaxppg.errors import SceneError
from jaxppg.scene import load_description, spectra

from cie_table import mitsuba_cie_tables

mi = pytest.importorskip("mitsuba")
mi.set_variant("scalar_rgb")
mi.set_log_level(mi.LogLevel.Error)     # Mitsuba warns where it clamps a colour


def random_spectrum(rng):
    """Sorted, irregular wavelengths in a random range (often partly outside 360–830 nm) with
    values from −0.3 to 3."""
    low = rng.uniform(250, 700)
    high = low + rng.uniform(30, 600)
    inner = np.sort(rng.uniform(low, high, rng.integers(0, 10)))
    wavelengths = np.unique(np.round(np.concatenate([[low], inner, [high]]), 3))
    return wavelengths.tolist(), rng.uniform(-0.3, 3.0, len(wavelengths)).tolist()


SPECTRA = [random_spectrum(np.random.default_rng(seed)) for seed in range(12)] + [
    ([360.0, 830.0], [1.0, 1.0]),                   # the tables' range exactly
    ([300.0, 900.0], [0.5, 0.5]),                   # beyond it on both sides
    ([401.0, 401.6, 403.0], [2.0, 0.0, 1.0]),       # narrower than one table step
    ([100.0, 359.0], [1.0, 1.0]),                   # entirely below: black
    ([400.0, 500.0, 600.0, 700.0], [0.1, 0.4, 0.6, 0.2]),
]


SENSOR = """<sensor type="perspective"><film type="hdrfilm"><integer name="width" value="4"/>
    <integer name="height" value="4"/></film></sensor>"""


def pairs(wavelengths, values):
    return ", ".join(f"{w!r}:{v!r}" for w, v in zip(wavelengths, values))


def scene_with(spectrum):
    """A scene where every parameter that takes a colour is given the ``<spectrum ...>``
    attributes ``spectrum``: rectangles r0 (diffuse, also an area light), r1 (conductor),
    r2 (checkerboard texture), and point, directional and constant emitters."""
    s = f"<spectrum {spectrum}"
    return f"""<scene version="3.0.0">
{SENSOR}
<bsdf type="diffuse" id="diffuse">{s} name="reflectance"/></bsdf>
<bsdf type="conductor" id="conductor">{s} name="eta"/>{s} name="k"/></bsdf>
<bsdf type="diffuse" id="textured"><texture type="checkerboard" name="reflectance">
    {s} name="color0"/></texture></bsdf>
<shape type="rectangle" id="r0"><ref id="diffuse"/><emitter type="area">{s} name="radiance"/>
    </emitter></shape>
<shape type="rectangle" id="r1"><ref id="conductor"/></shape>
<shape type="rectangle" id="r2"><ref id="textured"/></shape>
<emitter type="point" id="point">{s} name="intensity"/></emitter>
<emitter type="directional" id="sun">{s} name="irradiance"/></emitter>
<emitter type="constant" id="sky">{s} name="radiance"/></emitter>
</scene>
"""


MITSUBA_KEYS = {"reflectance": "diffuse.reflectance.value", "eta": "conductor.eta.value",
                "k": "conductor.k.value", "texture": "textured.reflectance.color0.value",
                "area": "r0.emitter.radiance.value", "point": "point.intensity.value",
                "directional": "sun.irradiance.value", "constant": "sky.radiance.value"}


def jaxppg_colours(path):
    """The colours of `scene_with`'s parameters as jaxppg loads them, by `MITSUBA_KEYS`."""
    d = load_description(path)
    material = [d.bsdfs[d.material[2 * i]] for i in range(3)]   # two triangles a rectangle
    texture = dict(material[2].textures)["reflectance"]
    return {"reflectance": material[0].reflectance, "eta": material[1].cond_eta,
            "k": material[1].cond_k, "texture": texture.color0,
            "area": d.area_radiance[d.emitter[0]], "point": d.delta_lights[0].intensity,
            "directional": d.delta_lights[1].intensity, "constant": d.env_radiance}


def mitsuba_colours(path):
    params = mi.traverse(mi.load_file(str(path)))
    return {name: np.array(params[key], np.float64) for name, key in MITSUBA_KEYS.items()}


def assert_colours_agree(path):
    ours, theirs = jaxppg_colours(path), mitsuba_colours(path)
    for name in MITSUBA_KEYS:
        np.testing.assert_allclose(np.asarray(ours[name], np.float64), theirs[name],
                                   rtol=1e-5, atol=1e-7, err_msg=name)


@pytest.mark.parametrize("wavelengths, values", SPECTRA)
def test_wavelength_lists_are_read_as_mitsuba_reads_them(tmp_path, wavelengths, values):
    path = tmp_path / "scene.xml"
    path.write_text(scene_with(f'value="{pairs(wavelengths, values)}"'))
    assert_colours_agree(path)


def test_spectrum_files_are_read_as_mitsuba_reads_them(tmp_path):
    """A file beside the scene, with comments, empty lines, tabs, a leading ``+`` and text
    after the pair, which Mitsuba 3 ignores."""
    (tmp_path / "colour.spd").write_text(
        "# a measured colour\n380 0.05\n\n420\t0.5  first peak\n+480 0.9\n510 -0.1\r\n"
        "600 0.7\n#\n700 1.4\n760 0.2")
    path = tmp_path / "scene.xml"
    path.write_text(scene_with('filename="colour.spd"'))
    assert_colours_agree(path)


def test_single_values_stay_mitsuba_s_uniform_spectra(tmp_path):
    """One value is a uniform spectrum, not a list: grey on a BSDF, Mitsuba's flat-spectrum
    colour on an emitter."""
    path = tmp_path / "scene.xml"
    path.write_text(scene_with('value="0.75"'))
    assert_colours_agree(path)


def test_tables_are_mitsubas():
    xyz, d65, y_normalization, d65_normalization = mitsuba_cie_tables()
    np.testing.assert_array_equal(spectra.CIE1931_XYZ, xyz)
    np.testing.assert_array_equal(spectra.CIE_D65, d65)
    assert (spectra.Y_NORMALIZATION, spectra.D65_NORMALIZATION) == (y_normalization,
                                                                    d65_normalization)


def test_flat_spectra_in_closed_form():
    """A flat reflectance of 1 over the tables' range is white within the Riemann sum's error
    (D65 is normalised to luminance 1); emitted, its luminance Y is 1."""
    reflectance = spectra.srgb([360, 830], [1, 1])
    np.testing.assert_allclose(reflectance, 1, atol=2e-3)
    emitted = spectra.srgb([360, 830], [1, 1], emitter=True)
    luminance = np.linalg.solve(spectra.XYZ_TO_SRGB, emitted)[1]
    assert abs(luminance - 1) < 1e-5


# --- bad input ----------------------------------------------------------------------------

LONG = ", ".join(f"{400 + i}:0.5" for i in range(300))      # about 2,700 characters


@pytest.mark.parametrize("attributes, fragment", [
    ('value="500:0.1, 400:0.2"', "the wavelengths must increase, but 400 follows 500"),
    ('value="400:0.1, 400:0.2"', "the wavelengths must increase"),
    ('value="500:0.1"', "at least two wavelength:value samples, got 1"),
    ('value="0.1 0.2"', 'invalid spectrum entry "0.1" (expected one value or wavelength:'),
    ('value="400:0.1:3, 500:1"', 'invalid spectrum entry "400:0.1:3"'),
    ('value="400:abc, 500:1"', 'could not parse floating point value "abc"'),
    ('value="4x0:1, 500:1"', 'could not parse floating point wavelength "4x0"'),
    ('value=""', 'needs either a "value" or a "filename" attribute (not both)'),
    ('value="400:1, 500:1" filename="a.spd"', 'needs either a "value" or a "filename"'),
    ('filename="missing.spd"', 'spectrum file "missing.spd" not found (searched'),
    ('filename="bad.spd"', 'spectrum file "bad.spd", line 3: could not read a value in "510"'),
    ('filename="one.spd"', "at least two wavelength:value samples, got 1"),
    (f'value="{LONG}, 900:x"', 'could not parse floating point value "x"'),
])
def test_bad_spectra_are_refused_naming_the_element(tmp_path, attributes, fragment):
    (tmp_path / "bad.spd").write_text("400 0.1\n# comment\n510\n")
    (tmp_path / "one.spd").write_text("400 0.1\n")
    path = tmp_path / "scene.xml"
    path.write_text(f'<scene version="3.0.0">\n<shape type="rectangle"><bsdf type="diffuse">\n'
                    f'<spectrum name="reflectance" {attributes}/></bsdf></shape>\n{SENSOR}\n'
                    '</scene>\n')
    with pytest.raises(SceneError) as info:
        load_description(path)
    message = str(info.value)
    assert f'scene.xml:3: <spectrum name="reflectance"' in message, message
    assert fragment in message, message
    assert len(message) < 300 + len(str(tmp_path)), message      # long values shortened
    with pytest.raises(RuntimeError):                               # Mitsuba refuses it too
        mi.load_file(str(path))


def test_values_beyond_float32_are_refused(tmp_path):
    """As everywhere in jaxppg (Mitsuba 3 would load the NaN colour they give)."""
    for attributes, file in (('value="400:inf, 500:1"', None),
                             ('filename="big.spd"', "400 1e39\n500 1\n")):
        if file:
            (tmp_path / "big.spd").write_text(file)
        path = tmp_path / "scene.xml"
        path.write_text(f'<scene version="3.0.0">\n<shape type="rectangle"><bsdf type="diffuse">'
                        f'\n<spectrum name="reflectance" {attributes}/></bsdf></shape>\n'
                        f'{SENSOR}\n</scene>\n')
        with pytest.raises(SceneError, match=r"scene.xml:3: .*(must be finite|beyond float32)"):
            load_description(path)
