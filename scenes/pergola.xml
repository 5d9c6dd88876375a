<!-- Dappled sunlight, the hard case path guiding is for: a canopy of leaves (a mask whose
     opacity is a bitmap of leaf shapes) over principled and plastic objects, lit by a sky
     with a sun (an envmap). Shadow rays stop at the canopy, so the sun reaches what lies
     under it only by directions sampled through the gaps. The floor is a principled BSDF
     with a bitmap base colour. The images are made by scenes/textures/make_textures.py and
     make_envmap.py. -->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="res" value="192"/>
    <default name="max_depth" value="8"/>

    <integrator type="path">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="45"/>
        <transform name="to_world">
            <lookat origin="1.2, 1.1, 4.8" target="0.2, 0.7, -0.4" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res"/>
            <integer name="height" value="$res"/>
        </film>
    </sensor>

    <emitter type="envmap">
        <string name="filename" value="textures/sky.exr"/>
        <float name="scale" value="0.3"/>
        <!-- the sky's sun raised to 60° above the horizon, behind the camera on its left -->
        <transform name="to_world">
            <rotate x="0.66913" y="0" z="0.74314" angle="-28"/>
        </transform>
    </emitter>

    <!-- the ground: tiles as a principled base colour -->
    <shape type="rectangle">
        <transform name="to_world">
            <scale value="6"/>
            <rotate x="1" angle="-90"/>
        </transform>
        <bsdf type="principled">
            <texture type="bitmap" name="base_color">
                <string name="filename" value="textures/tiles.png"/>
                <transform name="to_uv">
                    <scale value="5"/>
                </transform>
            </texture>
            <float name="roughness" value="0.6"/>
        </bsdf>
    </shape>

    <!-- the canopy, between the sun and the objects -->
    <shape type="rectangle">
        <transform name="to_world">
            <scale x="1.8" y="1.6" z="1"/>
            <rotate x="1" angle="90"/>
            <translate x="-0.5" y="2.0" z="0.3"/>
        </transform>
        <bsdf type="mask">
            <texture type="bitmap" name="opacity">
                <string name="filename" value="textures/leaves.png"/>
                <transform name="to_uv">
                    <scale value="2"/>
                </transform>
            </texture>
            <bsdf type="twosided">
                <bsdf type="diffuse">
                    <rgb name="reflectance" value="0.12, 0.3, 0.06"/>
                </bsdf>
            </bsdf>
        </bsdf>
    </shape>

    <shape type="sphere">
        <point name="center" x="-0.2" y="0.5" z="-0.6"/>
        <float name="radius" value="0.5"/>
        <bsdf type="principled">
            <rgb name="base_color" value="0.7, 0.08, 0.05"/>
            <float name="roughness" value="0.4"/>
            <float name="clearcoat" value="1"/>
            <float name="clearcoat_gloss" value="0.9"/>
        </bsdf>
    </shape>

    <shape type="sphere">
        <point name="center" x="1.0" y="0.4" z="0.1"/>
        <float name="radius" value="0.4"/>
        <bsdf type="principled">
            <rgb name="base_color" value="0.9, 0.75, 0.4"/>
            <float name="metallic" value="1"/>
            <float name="roughness" value="0.25"/>
        </bsdf>
    </shape>

    <shape type="cube">
        <transform name="to_world">
            <scale x="0.35" y="0.35" z="0.35"/>
            <rotate y="1" angle="25"/>
            <translate x="0.9" y="0.35" z="-1.3"/>
        </transform>
        <bsdf type="plastic">
            <rgb name="diffuse_reflectance" value="0.1, 0.25, 0.6"/>
        </bsdf>
    </shape>
</scene>
