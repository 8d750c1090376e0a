<scene version="3.0.0">
    <!-- The default vecsurf scene: a torus written as a formula, on a floor. -->
    <default name="spp" value="32"/>
    <default name="resx" value="512"/>
    <default name="resy" value="512"/>

    <integrator type="path">
        <integer name="max_depth" value="5"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="35"/>
        <transform name="to_world">
            <lookat origin="0, -5.2, 2.6" target="0, 0, 0.1" up="0, 0, 1"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$resx"/>
            <integer name="height" value="$resy"/>
            <rfilter type="gaussian"/>
        </film>
    </sensor>

    <shape type="vectorsurface" id="torus">
        <string name="x" value="(R + r*cos(v)) * cos(u)"/>
        <string name="y" value="(R + r*cos(v)) * sin(u)"/>
        <string name="z" value="r*sin(v)"/>
        <float name="u_min" value="0"/> <string name="u_max" value="2*pi"/>
        <float name="v_min" value="0"/> <string name="v_max" value="2*pi"/>
        <float name="R" value="1"/> <float name="r" value="0.35"/>
        <transform name="to_world">
            <rotate x="1" angle="30"/>
            <translate z="0.45"/>
        </transform>
        <bsdf type="roughconductor">
            <string name="material" value="Au"/>
            <float name="alpha" value="0.12"/>
        </bsdf>
    </shape>

    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <scale value="6"/>
            <translate z="-0.62"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.55, 0.56, 0.6"/>
        </bsdf>
    </shape>

    <emitter type="constant">
        <rgb name="radiance" value="0.35, 0.38, 0.45"/>
    </emitter>

    <shape type="sphere" id="key_light">
        <point name="center" x="-3" y="-2.5" z="5"/>
        <float name="radius" value="0.9"/>
        <emitter type="area">
            <rgb name="radiance" value="9, 8.5, 8"/>
        </emitter>
    </shape>
</scene>
