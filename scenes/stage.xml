<scene version="3.0.0">
    <!-- The stage every gallery scene shares: camera, lights, floor.
         Parameters: $spp, $resx, $resy, $dist (camera distance), $height,
         $floor (floor height). -->
    <integrator type="path">
        <integer name="max_depth" value="5"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="35"/>
        <transform name="to_world">
            <lookat origin="0, -$dist, $height" target="0, 0, 0" up="0, 0, 1"/>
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

    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <scale value="12"/>
            <translate z="$floor"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.55, 0.56, 0.6"/>
        </bsdf>
    </shape>

    <emitter type="constant">
        <rgb name="radiance" value="0.3, 0.33, 0.4"/>
    </emitter>

    <shape type="sphere" id="key_light">
        <point name="center" x="-4" y="-3.5" z="6"/>
        <float name="radius" value="1.2"/>
        <emitter type="area">
            <rgb name="radiance" value="7, 6.6, 6.2"/>
        </emitter>
    </shape>
</scene>
