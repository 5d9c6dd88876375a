<!-- Analytic spheres and a disk on a textured plastic floor, as published scenes use them:
     an sRGB PNG on the floor's diffuse base (tiles, repeated by to_uv), a linear EXR on a
     diffuse sphere, a rough plastic and a glass sphere, a spherical area light and a disk
     light, under a dim sky with a sun (an envmap). The images are made by
     scenes/textures/make_textures.py and make_envmap.py. No triangles but the floor's two. -->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="res" value="192"/>
    <default name="max_depth" value="8"/>

    <integrator type="path">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="40"/>
        <transform name="to_world">
            <lookat origin="0, 2.0, 6" target="0, 0.6, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res"/>
            <integer name="height" value="$res"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <emitter type="envmap">
        <string name="filename" value="textures/sky.exr"/>
        <float name="scale" value="0.15"/>
    </emitter>

    <shape type="sphere">
        <point name="center" x="-1.2" y="3.2" z="1.5"/>
        <float name="radius" value="0.35"/>
        <emitter type="area">
            <rgb name="radiance" value="30, 26, 22"/>
        </emitter>
    </shape>

    <shape type="disk">
        <transform name="to_world">
            <scale value="0.6"/>
            <rotate x="1" angle="60"/>
            <translate x="2" y="2.5" z="-1.5"/>
        </transform>
        <emitter type="area">
            <rgb name="radiance" value="4, 5, 8"/>
        </emitter>
    </shape>

    <shape type="rectangle">
        <transform name="to_world">
            <scale value="6"/>
            <rotate x="1" angle="-90"/>
        </transform>
        <bsdf type="roughplastic">
            <float name="alpha" value="0.15"/>
            <texture type="bitmap" name="diffuse_reflectance">
                <string name="filename" value="textures/tiles.png"/>
                <transform name="to_uv">
                    <scale value="4"/>
                </transform>
            </texture>
        </bsdf>
    </shape>

    <shape type="sphere">
        <point name="center" x="-1.3" y="0.6" z="0"/>
        <float name="radius" value="0.6"/>
        <bsdf type="diffuse">
            <texture type="bitmap" name="reflectance">
                <string name="filename" value="textures/bands.exr"/>
            </texture>
        </bsdf>
    </shape>

    <shape type="sphere">
        <point name="center" x="0" y="0.6" z="-0.4"/>
        <float name="radius" value="0.6"/>
        <bsdf type="roughplastic">
            <string name="distribution" value="ggx"/>
            <float name="alpha" value="0.3"/>
            <rgb name="diffuse_reflectance" value="0.1, 0.35, 0.15"/>
        </bsdf>
    </shape>

    <shape type="sphere">
        <point name="center" x="1.3" y="0.6" z="0"/>
        <float name="radius" value="0.6"/>
        <bsdf type="dielectric"/>
    </shape>
</scene>
