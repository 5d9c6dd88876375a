"""Every bundled scene rendered by jaxppg's path tracer and by Mitsuba 3 agrees, NEE on and off.

Per 8×8-pixel block and channel the two means must agree within a Bonferroni z bound from
both renders' sample variances, and the image means within 1 % — with enough samples that
the standard error of that difference (its channels taken as fully correlated, as a pixel's
are under a white light) is under 0.25 %, so a correct renderer passes the 1 %
test by 4σ and a 2 % error cannot hide. The spp per scene and mode below are what that
needs at 32×32; the expensive cases run with ``-m slow``. A scene of the plastics, written
here, is rendered by both the path tracer and the guided one.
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


PLASTICS = """<scene version="3.0.0">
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
        <bsdf type="roughplastic"><rgb name="diffuse_reflectance" value="0.5, 0.45, 0.4"/></bsdf>
    </shape>
    <shape type="obj">
        <string name="filename" value="MESH"/>
        <transform name="to_world"><scale value="0.6"/><translate x="-0.75" y="0.6"/></transform>
        <bsdf type="plastic"><rgb name="diffuse_reflectance" value="0.1, 0.3, 0.7"/></bsdf>
    </shape>
    <shape type="obj">
        <string name="filename" value="MESH"/>
        <transform name="to_world"><scale value="0.6"/><translate x="0.75" y="0.6"/></transform>
        <bsdf type="roughplastic">
            <string name="distribution" value="ggx"/><float name="alpha" value="0.3"/>
            <rgb name="diffuse_reflectance" value="0.8, 0.3, 0.1"/>
            <boolean name="nonlinear" value="true"/>
        </bsdf>
    </shape>
</scene>
"""
PLASTICS_SPP = 512


@pytest.mark.parametrize("integrator", ["path", pytest.param("ppg", marks=[pytest.mark.slow])])
def test_plastics_match_mitsuba(tmp_path, integrator):
    """A smooth and a rough plastic sphere (GGX α 0.3, ``nonlinear``) on a rough plastic
    floor (Mitsuba's defaults: Beckmann α 0.1, polypropylene in air), under an area light
    and the environment, NEE on: the path tracer's and the guided one's renders (the guide
    sees the smooth plastic's delta lobe) agree with Mitsuba 3's."""
    path = tmp_path / "plastics.xml"
    path.write_text(PLASTICS.replace("MESH", (SCENES / "meshes" / "sphere-320.obj").as_posix()))
    scene = jaxppg.load_scene(path)
    if integrator == "path":
        ours, var_ours, _ = render_with_variance(scene, PLASTICS_SPP, nee="always")
    else:
        result = render_ppg(scene, parameters.resolve("improved"), spp=PLASTICS_SPP, nee="always")
        ours, var_ours = result.image, result.variance
    ref, var_ref = mitsuba_render(path, 2 * PLASTICS_SPP)
    assert_agrees(ours, var_ours, ref, var_ref)
