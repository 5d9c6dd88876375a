<!-- Three spheres of the non-diffuse BSDFs on a diffuse floor, lit by a rectangular area
     light and a constant environment: checks meshes (PLY, OBJ with vertex normals),
     conductors, dielectrics, twosided and the environment against Mitsuba 3.
     About 5,800 triangles (the 5,120-triangle PLY sphere dominates). -->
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
            <lookat origin="0, 2.2, 6" target="0, 0.5, 0" up="0, 1, 0"/>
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

    <emitter type="constant">
        <rgb name="radiance" value="0.25, 0.3, 0.4"/>
    </emitter>

    <shape type="rectangle">
        <transform name="to_world">
            <scale x="1.5" y="0.75" z="1"/>
            <rotate x="1" angle="90"/>
            <translate y="4"/>
        </transform>
        <emitter type="area">
            <rgb name="radiance" value="6, 5.5, 5"/>
        </emitter>
    </shape>

    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <scale value="6"/>
            <rotate x="1" angle="-90"/>
            <translate y="-0.001"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.6, 0.6, 0.55"/>
        </bsdf>
    </shape>

    <shape type="rectangle" id="screen">
        <transform name="to_world">
            <scale x="1.2" y="0.8" z="1"/>
            <rotate y="1" angle="30"/>
            <translate x="2.3" y="0.8" z="-1.5"/>
        </transform>
        <bsdf type="twosided">
            <bsdf type="diffuse">
                <rgb name="reflectance" value="0.2, 0.5, 0.7"/>
            </bsdf>
        </bsdf>
    </shape>

    <shape type="ply" id="gold">
        <string name="filename" value="meshes/sphere-5k.ply"/>
        <transform name="to_world">
            <scale value="0.7"/>
            <translate x="-1.6" y="0.7" z="0"/>
        </transform>
        <bsdf type="roughconductor">
            <string name="distribution" value="ggx"/>
            <float name="alpha" value="0.25"/>
            <rgb name="eta" value="0.143, 0.374, 1.442"/>
            <rgb name="k" value="3.983, 2.385, 1.603"/>
        </bsdf>
    </shape>

    <shape type="obj" id="glass">
        <string name="filename" value="meshes/sphere-320.obj"/>
        <transform name="to_world">
            <scale value="0.7"/>
            <translate x="0" y="0.7" z="0.4"/>
        </transform>
        <bsdf type="dielectric">
            <float name="int_ior" value="1.5"/>
        </bsdf>
    </shape>

    <shape type="obj" id="frosted">
        <string name="filename" value="meshes/sphere-320.obj"/>
        <boolean name="face_normals" value="true"/>
        <transform name="to_world">
            <scale value="0.6"/>
            <translate x="1.5" y="0.6" z="0.6"/>
        </transform>
        <bsdf type="roughdielectric">
            <string name="distribution" value="ggx"/>
            <float name="alpha" value="0.2"/>
            <float name="int_ior" value="1.33"/>
        </bsdf>
    </shape>

    <shape type="cube" id="mirror">
        <transform name="to_world">
            <scale x="1.2" y="0.9" z="0.05"/>
            <translate x="-0.6" y="0.9" z="-2"/>
        </transform>
        <bsdf type="conductor"/>
    </shape>
</scene>
