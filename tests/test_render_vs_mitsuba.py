"""Every bundled scene rendered by jaxppg's path tracer and by Mitsuba 3 agrees, NEE on and off.

Per 8×8-pixel block and channel the two means must agree within a Bonferroni z bound from
both renders' sample variances, and the image means within 1 % — with enough samples that
the standard error of that difference (its channels taken as fully correlated, as a pixel's
are under a white light) is under 0.25 %, so a correct renderer passes the 1 %
test by 4σ and a 2 % error cannot hide. The spp per scene and mode below are what that
needs at 32×32; the expensive cases run with ``-m slow``. Scenes written here on one stage
are rendered by the path tracer and the guided one (plastics, textures) or by the path
tracer (named conductors behind a thin dielectric pane).
"""
import pytest

import jaxppg
from estimates import agreement, render_with_variance
from jaxppg.guiding import parameters
from jaxppg.guiding.integrator import render_ppg
from mitsuba_reference import AGREEMENT_DEFAULTS, mitsuba_render

SCENES = jaxppg.api.BUNDLED_SCENES
RES = 32
# (scene, nee): spp, slow
CASES = {
    ("cornell-box", "always"): (3072, False),
    ("cornell-box", "never"): (4096, True),
    ("material-spheres", "always"): (1024, False),
    ("material-spheres", "never"): (2048, True),
    ("cornell-box-small-light", "always"): (1024, True),
    ("cornell-box-small-light", "never"): (262144, True),   # heavy tail: se 0.44 % at 65536
    ("cornell-box-glass", "always"): (16384, True),
    ("cornell-box-glass", "never"): (16384, True),
    ("cornell-box-metal", "always"): (4096, True),
    ("cornell-box-metal", "never"): (4096, True),
    ("textured-spheres", "always"): (1536, False),
    ("textured-spheres", "never"): (8192, True),    # the sun: se 0.29 % at 4096
    # the sun under the canopy is found by BSDF sampling alone
    ("pergola", "always"): (8192, True),
    ("pergola", "never"): (32768, True),        # se 0.34 % at 16384
}


def test_every_bundled_scene_has_cases():
    assert {name for name, _ in CASES} == {p.stem for p in SCENES.glob("*.xml")}


def assert_agrees(ours, var_ours, ref, var_ref):
    check = agreement(ours, var_ours, ref, var_ref)
    assert check.se_relative < 0.0025, f"too few samples for the 1 % test: {check}"
    assert check.ok and abs(check.mean_ratio - 1) < 0.01, str(check)


@pytest.mark.parametrize("name,nee", [pytest.param(*case, marks=[pytest.mark.slow] if slow else [])
                                      for case, (_, slow) in CASES.items()])
def test_bundled_scene_matches_mitsuba(name, nee):
    spp = CASES[name, nee][0]
    path = SCENES / f"{name}.xml"
    defaults = AGREEMENT_DEFAULTS.get(name, {})
    ours, var_ours, _ = render_with_variance(jaxppg.load_scene(path, res=str(RES), **defaults), spp, nee=nee)
    ref, var_ref = mitsuba_render(path, spp, res=RES, **defaults)
    assert_agrees(ours, var_ours, ref, var_ref)


# a camera, an area light and the environment over a floor, for two spheres (MESH) of the
# BSDFs under test
STAGE = """<scene version="3.0.0">
    <integrator type="path"><integer name="max_depth" value="6"/></integrator>
    <sensor type="perspective">
        <float name="fov" value="45"/>
        <transform name="to_world">
            <lookat origin="0, 1.6, 4.5" target="0, 0.5, 0" up="0, 1, 0"/></transform>
        <sampler type="independent"><integer name="sample_count" value="64"/></sampler>
        <film type="hdrfilm"><integer name="width" value="32"/><integer name="height" value="32"/>
            <rfilter type="box"/></film>
    </sensor>
    <emitter type="constant"><rgb name="radiance" value="0.3, 0.35, 0.4"/></emitter>
    <shape type="rectangle">
        <transform name="to_world"><scale x="1.2" y="0.6" z="1"/><rotate x="1" angle="90"/>
            <translate x="-0.5" y="3" z="1"/></transform>
        <emitter type="area"><rgb name="radiance" value="8, 7.5, 7"/></emitter>
    </shape>
    <shape type="rectangle">
        <transform name="to_world"><scale value="5"/><rotate x="1" angle="-90"/></transform>
        FLOOR
    </shape>
"""


def _on_stage(floor, left, right, more=""):
    """A `STAGE` scene with the ``floor`` BSDF, spheres (MESH) of BSDFs ``left`` and
    ``right``, and the shapes ``more``."""
    spheres = "".join(f"""
    <shape type="obj">
        <string name="filename" value="MESH"/>
        <transform name="to_world"><scale value="0.6"/><translate x="{x}" y="0.6"/></transform>
        {bsdf}
    </shape>""" for x, bsdf in ((-0.75, left), (0.75, right)))
    return STAGE.replace("FLOOR", floor) + spheres + more + "\n</scene>\n"


PLASTICS = _on_stage(
    '<bsdf type="roughplastic"><rgb name="diffuse_reflectance" value="0.5, 0.45, 0.4"/></bsdf>',
    '<bsdf type="plastic"><rgb name="diffuse_reflectance" value="0.1, 0.3, 0.7"/></bsdf>',
    """<bsdf type="roughplastic">
            <string name="distribution" value="ggx"/><float name="alpha" value="0.3"/>
            <rgb name="diffuse_reflectance" value="0.8, 0.3, 0.1"/>
            <boolean name="nonlinear" value="true"/>
        </bsdf>""")
PLASTICS_SPP = 512


def _write_spheres(path, xml):
    """``xml`` (a `STAGE` scene) written to ``path``, its spheres a bundled mesh."""
    path.write_text(xml.replace("MESH", (SCENES / "meshes" / "sphere-320.obj").as_posix()))
    return path


def assert_renders_agree(path, spp, integrator="path"):
    """jaxppg's render of ``path`` (``integrator`` ``path`` or ``ppg`` with the improved
    preset, NEE on, ``spp``) agrees with Mitsuba 3's at 2 · ``spp``."""
    scene = jaxppg.load_scene(path)
    if integrator == "path":
        ours, var_ours, _ = render_with_variance(scene, spp, nee="always")
    else:
        result = render_ppg(scene, parameters.resolve("improved"), spp=spp, nee="always")
        ours, var_ours = result.image, result.variance
    ref, var_ref = mitsuba_render(path, 2 * spp)
    assert_agrees(ours, var_ours, ref, var_ref)


@pytest.mark.parametrize("integrator", ["path", pytest.param("ppg", marks=[pytest.mark.slow])])
def test_plastics_match_mitsuba(tmp_path, integrator):
    """A smooth and a rough plastic sphere (GGX α 0.3, ``nonlinear``) on a rough plastic
    floor (Mitsuba's defaults: Beckmann α 0.1, polypropylene in air), under an area light
    and the environment, NEE on: the path tracer's and the guided one's renders (the guide
    sees the smooth plastic's delta lobe) agree with Mitsuba 3's."""
    assert_renders_agree(_write_spheres(tmp_path / "plastics.xml", PLASTICS), PLASTICS_SPP, integrator)


CONDUCTORS_PANE = _on_stage(
    '<bsdf type="diffuse"><rgb name="reflectance" value="0.5, 0.45, 0.4"/></bsdf>',
    '<bsdf type="conductor"><string name="material" value="Au"/></bsdf>',
    """<bsdf type="roughconductor"><string name="material" value="Cu"/>
            <string name="distribution" value="ggx"/><float name="alpha" value="0.3"/></bsdf>""",
    """
    <shape type="rectangle">
        <transform name="to_world"><scale x="1.1" y="0.8" z="1"/><rotate x="1" angle="-15"/>
            <rotate y="1" angle="25"/><translate x="0.2" y="0.7" z="1.8"/></transform>
        <bsdf type="thindielectric"><string name="int_ior" value="diamond"/>
            <rgb name="specular_transmittance" value="0.7, 0.85, 0.95"/></bsdf>
    </shape>""")


def test_named_conductors_and_thin_pane_match_mitsuba(tmp_path):
    """A smooth gold and a rough copper sphere (GGX α 0.3; Mitsuba's RGB values of the named
    materials) seen partly through a tinted thin dielectric pane of diamond's IOR (taking
    its reflectance as one face's R, not 2R / (1 + R) over its inter-reflections, fails
    this), NEE on: shadow rays stop at the pane in both renderers."""
    assert_renders_agree(_write_spheres(tmp_path / "conductors.xml", CONDUCTORS_PANE), PLASTICS_SPP)


TEXTURED = STAGE.replace("FLOOR", """<bsdf type="diffuse">
            <texture type="checkerboard" name="reflectance">
                <rgb name="color0" value="0.8, 0.75, 0.7"/><rgb name="color1" value="0.1, 0.15, 0.3"/>
                <transform name="to_uv"><scale value="6"/></transform>
            </texture></bsdf>""") + """
    <texture type="bitmap" id="photo">
        <string name="filename" value="photo.png"/>
        <transform name="to_uv"><scale x="2" y="1.5"/><translate x="0.1"/></transform>
    </texture>
    <shape type="cube">
        <transform name="to_world"><scale value="0.45"/><rotate y="1" angle="30"/>
            <translate x="-0.8" y="0.45"/></transform>
        <bsdf type="diffuse"><ref name="reflectance" id="photo"/></bsdf>
    </shape>
    <shape type="obj">
        <string name="filename" value="MESH"/>
        <transform name="to_world"><scale value="0.55"/><translate x="0.6" y="0.55" z="0.3"/></transform>
        <bsdf type="roughplastic">
            <string name="distribution" value="ggx"/><float name="alpha" value="0.2"/>
            <texture type="bitmap" name="diffuse_reflectance">
                <string name="filename" value="stripes.exr"/>
                <string name="wrap_mode" value="mirror"/><string name="filter_type" value="nearest"/>
            </texture>
        </bsdf>
    </shape>
</scene>
"""


def _texture_images(folder):
    """The textured scene's images: an sRGB PNG of smooth colour ramps and a linear EXR of
    coloured stripes, both made here."""
    import numpy as np
    import OpenEXR
    from PIL import Image
    y, x = np.mgrid[0:24, 0:40] / np.array([24.0, 40.0])[:, None, None]
    png = np.stack([x, y, 0.5 + 0.5 * np.sin(9 * x * y)], axis=-1)
    Image.fromarray(np.round(255 * png).astype(np.uint8), "RGB").save(folder / "photo.png")
    stripes = np.zeros((8, 6, 3), np.float32)
    stripes[:, :, 0] = np.linspace(0.1, 0.9, 6)
    stripes[::2, :, 1] = 0.7
    stripes[:, :, 2] = 0.2
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {"RGB": stripes}).write(str(folder / "stripes.exr"))


@pytest.mark.parametrize("integrator", ["path", pytest.param("ppg", marks=[pytest.mark.slow])])
def test_textures_match_mitsuba(tmp_path, integrator):
    """A checkerboard floor, a cube with an sRGB bitmap (shared by id, scaled ``to_uv``) and a
    rough plastic sphere with a nearest-filtered, mirrored EXR bitmap on its base, NEE on:
    both of jaxppg's integrators agree with Mitsuba 3 (interpolating a hit's uv with its
    barycentrics swapped fails this)."""
    _texture_images(tmp_path)
    assert_renders_agree(_write_spheres(tmp_path / "textured.xml", TEXTURED), PLASTICS_SPP, integrator)


MASKED = _on_stage(
    '<bsdf type="diffuse"><rgb name="reflectance" value="0.6, 0.55, 0.5"/></bsdf>',
    """<bsdf type="mask"><float name="opacity" value="0.4"/>
            <bsdf type="plastic"><rgb name="diffuse_reflectance" value="0.1, 0.3, 0.7"/></bsdf>
        </bsdf>""",
    """<bsdf type="roughconductor"><string name="material" value="Cu"/>
            <texture type="bitmap" name="alpha"><string name="filename" value="roughness.png"/>
                <transform name="to_uv"><scale x="3" y="2"/></transform></texture>
        </bsdf>""",
    """
    <shape type="rectangle">
        <transform name="to_world"><scale x="0.3" y="0.3" z="1"/><rotate x="1" angle="90"/>
            <translate x="0.3" y="2.2" z="1.7"/></transform>
        <emitter type="area"><rgb name="radiance" value="15, 15, 14"/></emitter>
    </shape>
    <shape type="rectangle">
        <transform name="to_world"><scale x="1.4" y="0.9" z="1"/><rotate x="1" angle="80"/>
            <translate x="0.3" y="1.2" z="1.7"/></transform>
        <bsdf type="mask">
            <texture type="bitmap" name="opacity"><string name="filename" value="leaf.png"/></texture>
            <bsdf type="twosided"><bsdf type="diffuse">
                <texture type="checkerboard" name="reflectance">
                    <transform name="to_uv"><scale value="4"/></transform></texture>
            </bsdf></bsdf>
        </bsdf>
    </shape>""")


def _mask_images(folder):
    """A grey PNG of round holes (opacity 0 inside, 1 outside, a soft rim) and a grey PNG
    ramp of roughness values, both made here."""
    import numpy as np
    from PIL import Image
    y, x = np.mgrid[0:32, 0:48] / np.array([32.0, 48.0])[:, None, None]
    holes = np.clip(4 * (np.hypot((3 * x) % 1 - 0.5, (2 * y) % 1 - 0.5) - 0.3), 0, 1)
    Image.fromarray(np.round(255 * holes).astype(np.uint8), "L").save(folder / "leaf.png")
    ramp = 0.05 + 0.6 * x * (0.5 + 0.5 * y)
    Image.fromarray(np.round(255 * ramp).astype(np.uint8), "L").save(folder / "roughness.png")


@pytest.mark.parametrize("integrator", ["path", pytest.param("ppg", marks=[pytest.mark.slow])])
def test_masks_and_roughness_textures_match_mitsuba(tmp_path, integrator):
    """A leaf-like cut-out (a bitmap opacity with round holes over a two-sided checkerboard
    diffuse) under a small area light, a plastic sphere of opacity 0.4 and a copper sphere
    whose roughness is a bitmap, NEE on: the small light reaches the floor only through the
    holes, by the null lobe (shadow rays stop at the cut-out in both renderers), and both of
    jaxppg's integrators agree with Mitsuba 3 (taking the null lobe for a non-delta one, so
    that MIS weights the light found through the holes, fails this by 1 %, z −4.8)."""
    _mask_images(tmp_path)
    assert_renders_agree(_write_spheres(tmp_path / "masked.xml", MASKED), 2 * PLASTICS_SPP, integrator)


PRINCIPLED = _on_stage(
    """<bsdf type="principled">
            <texture type="checkerboard" name="base_color">
                <rgb name="color0" value="0.6, 0.5, 0.4"/><rgb name="color1" value="0.2, 0.3, 0.5"/>
                <transform name="to_uv"><scale value="5"/></transform></texture>
            <float name="roughness" value="0.4"/><float name="sheen" value="0.5"/></bsdf>""",
    """<bsdf type="principled"><rgb name="base_color" value="0.9, 0.5, 0.2"/>
            <float name="metallic" value="0.7"/><float name="roughness" value="0.3"/>
            <float name="anisotropic" value="0.5"/><float name="clearcoat" value="0.8"/>
        </bsdf>""",
    """<bsdf type="principled"><rgb name="base_color" value="0.7, 0.9, 0.8"/>
            <float name="spec_trans" value="0.8"/><float name="roughness" value="0.2"/>
            <float name="eta" value="1.4"/></bsdf>""")


@pytest.mark.parametrize("integrator", ["path", pytest.param("ppg", marks=[pytest.mark.slow])])
def test_principled_matches_mitsuba(tmp_path, integrator):
    """Principled BSDFs (a sheen floor with a checkerboard base colour, an anisotropic
    clear-coated metal and a rough transmissive sphere) under the stage's lights, NEE on: both of jaxppg's integrators
    agree with Mitsuba 3."""
    assert_renders_agree(_write_spheres(tmp_path / "principled.xml", PRINCIPLED), PLASTICS_SPP,
                         integrator)
