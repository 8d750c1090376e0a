<scene version="3.0.0">
    <!-- The figure-8 immersion of the Klein bottle: a closed surface that crosses itself. -->
    <default name="spp" value="16"/>
    <default name="resx" value="400"/>
    <default name="resy" value="300"/>
    <default name="dist" value="12"/>
    <default name="height" value="6"/>
    <default name="floor" value="-1.6"/>
    <include filename="stage.xml"/>
    <shape type="vectorsurface" id="klein">
        <string name="x" value="(a + cos(u/2)*sin(v) - sin(u/2)*sin(2*v))*cos(u)"/>
        <string name="y" value="(a + cos(u/2)*sin(v) - sin(u/2)*sin(2*v))*sin(u)"/>
        <string name="z" value="sin(u/2)*sin(v) + cos(u/2)*sin(2*v)"/>
        <string name="u_min" value="0"/> <string name="u_max" value="2*pi"/>
        <string name="v_min" value="0"/> <string name="v_max" value="2*pi"/>
        <float name="a" value="2"/>
        <integer name="max_depth" value="8"/>
        <transform name="to_world"><rotate x="1" angle="20"/></transform>
        <bsdf type="twosided"><bsdf type="roughplastic"><rgb name="diffuse_reflectance" value="0.2, 0.55, 0.3"/><float name="alpha" value="0.15"/></bsdf></bsdf>
    </shape>
</scene>
