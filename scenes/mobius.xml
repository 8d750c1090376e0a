<scene version="3.0.0">
    <!-- A Moebius strip: one side, one edge; the two ends of u meet with v reversed. -->
    <default name="spp" value="16"/>
    <default name="resx" value="400"/>
    <default name="resy" value="300"/>
    <default name="dist" value="5"/>
    <default name="height" value="3"/>
    <default name="floor" value="-0.45"/>
    <include filename="stage.xml"/>
    <shape type="vectorsurface" id="mobius">
        <string name="x" value="(1 + 0.5*v*cos(u/2))*cos(u)"/>
        <string name="y" value="(1 + 0.5*v*cos(u/2))*sin(u)"/>
        <string name="z" value="0.5*v*sin(u/2)"/>
        <string name="u_min" value="0"/> <string name="u_max" value="2*pi"/>
        <string name="v_min" value="-0.6"/> <string name="v_max" value="0.6"/>
        <transform name="to_world"><rotate x="1" angle="15"/></transform>
        <bsdf type="twosided"><bsdf type="roughplastic"><rgb name="diffuse_reflectance" value="0.75, 0.55, 0.1"/><float name="alpha" value="0.2"/></bsdf></bsdf>
    </shape>
</scene>
