<scene version="3.0.0">
    <!-- Newell's teapot: 32 bicubic Bezier patches in one classification tree.
         The lid's top and the bottom collapse a row of control points to one point. -->
    <default name="spp" value="16"/>
    <default name="resx" value="400"/>
    <default name="resy" value="300"/>
    <default name="dist" value="13"/>
    <default name="height" value="6.5"/>
    <default name="floor" value="-1.4"/>
    <include filename="stage.xml"/>
    <shape type="vectorsurface" id="teapot">
        <!-- data/teapot.bpt: in the vecsurf package folder, which importing vecsurf
             (or mitsuba -a "$(python -m vecsurf plugin-dir)") puts on the file resolver -->
        <string name="filename" value="data/teapot.bpt"/>
        <transform name="to_world">
            <rotate z="1" angle="-25"/>
            <translate z="-1.4"/>
        </transform>
        <bsdf type="roughplastic">
            <rgb name="diffuse_reflectance" value="0.62, 0.18, 0.12"/>
            <float name="alpha" value="0.12"/>
        </bsdf>
    </shape>
</scene>
