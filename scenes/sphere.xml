<scene version="3.0.0">
    <!-- A sphere in latitude-longitude form: poles at u = 0 and u = pi, where F_u x F_v vanishes. -->
    <default name="spp" value="16"/>
    <default name="resx" value="400"/>
    <default name="resy" value="300"/>
    <default name="dist" value="5.5"/>
    <default name="height" value="2.2"/>
    <default name="floor" value="-1.0"/>
    <include filename="stage.xml"/>
    <shape type="vectorsurface" id="sphere">
        <string name="x" value="a*sin(u)*cos(v)"/>
        <string name="y" value="a*sin(u)*sin(v)"/>
        <string name="z" value="a*cos(u)"/>
        <string name="u_min" value="0"/> <string name="u_max" value="pi"/>
        <string name="v_min" value="0"/> <string name="v_max" value="2*pi"/>
        <float name="a" value="1"/>
        <bsdf type="roughplastic"><rgb name="diffuse_reflectance" value="0.1, 0.25, 0.6"/><float name="alpha" value="0.1"/></bsdf>
    </shape>
</scene>
