<scene version="3.0.0">
    <!-- An ellipsoid with semi-axes a, b, c. -->
    <default name="spp" value="16"/>
    <default name="resx" value="400"/>
    <default name="resy" value="300"/>
    <default name="dist" value="6"/>
    <default name="height" value="2.8"/>
    <default name="floor" value="-0.6"/>
    <include filename="stage.xml"/>
    <shape type="vectorsurface" id="ellipsoid">
        <string name="x" value="a*sin(u)*cos(v)"/>
        <string name="y" value="b*sin(u)*sin(v)"/>
        <string name="z" value="c*cos(u)"/>
        <string name="u_min" value="0"/> <string name="u_max" value="pi"/>
        <string name="v_min" value="0"/> <string name="v_max" value="2*pi"/>
        <float name="a" value="1.4"/>
        <float name="b" value="0.9"/>
        <float name="c" value="0.6"/>
        <transform name="to_world"><rotate z="1" angle="25"/></transform>
        <bsdf type="roughplastic"><rgb name="diffuse_reflectance" value="0.6, 0.2, 0.1"/><float name="alpha" value="0.15"/></bsdf>
    </shape>
</scene>
