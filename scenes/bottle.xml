<scene version="3.0.0">
    <!-- The bottle of Open CASCADE's tutorial (planes, cylinders, spheres, tori
         and B-spline faces, 72 faces in all), made by vecsurf.cad_parts and
         imported from bottle.step (`python -m vecsurf import scenes/bottle.step`):
         every face traced as it is, trimmed by its loops. -->
    <default name="spp" value="16"/>
    <default name="resx" value="400"/>
    <default name="resy" value="300"/>
    <default name="dist" value="5.0"/>
    <default name="height" value="2.2"/>
    <default name="floor" value="-0.9625"/>
    <include filename="stage.xml"/>
    <shape type="vectorsurface" id="bottle">
        <string name="filename" value="bottle.vsp"/>
        <transform name="to_world">
            <translate z="-38.5"/><scale value="0.025"/><rotate z="1" angle="-30"/>
        </transform>
        <bsdf type="roughplastic">
            <rgb name="diffuse_reflectance" value="0.12, 0.3, 0.55"/>
            <float name="alpha" value="0.08"/>
        </bsdf>
    </shape>
</scene>
