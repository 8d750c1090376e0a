<scene version="3.0.0">
    <!-- A helicoid: a ruled minimal surface. -->
    <default name="spp" value="16"/>
    <default name="resx" value="400"/>
    <default name="resy" value="300"/>
    <default name="dist" value="6.5"/>
    <default name="height" value="1.5"/>
    <default name="floor" value="-1.05"/>
    <include filename="stage.xml"/>
    <shape type="vectorsurface" id="helicoid">
        <string name="x" value="v*cos(u)"/>
        <string name="y" value="v*sin(u)"/>
        <string name="z" value="c*u"/>
        <string name="u_min" value="-pi"/> <string name="u_max" value="pi"/>
        <string name="v_min" value="-1"/> <string name="v_max" value="1"/>
        <float name="c" value="0.3"/>
        <bsdf type="twosided"><bsdf type="roughplastic"><rgb name="diffuse_reflectance" value="0.5, 0.15, 0.55"/><float name="alpha" value="0.2"/></bsdf></bsdf>
    </shape>
</scene>
