<scene version="3.0.0">
    <!-- A seashell (a conch): a tube whose radius and centre grow exponentially along a spiral; u = 0 is a single point. -->
    <default name="spp" value="16"/>
    <default name="resx" value="400"/>
    <default name="resy" value="300"/>
    <default name="dist" value="7"/>
    <default name="height" value="2.4"/>
    <default name="floor" value="-1.64"/>
    <include filename="stage.xml"/>
    <shape type="vectorsurface" id="seashell">
        <string name="x" value="s*2*(1 - exp(u/(6*pi)))*cos(u)*cos(v/2)^2"/>
        <string name="y" value="s*2*(exp(u/(6*pi)) - 1)*sin(u)*cos(v/2)^2"/>
        <string name="z" value="s*(1 - exp(u/(3*pi)) - sin(v) + exp(u/(6*pi))*sin(v))"/>
        <string name="u_min" value="0"/> <string name="u_max" value="6*pi"/>
        <string name="v_min" value="0"/> <string name="v_max" value="2*pi"/>
        <float name="s" value="0.4"/>
        <transform name="to_world"><rotate x="1" angle="180"/><rotate z="1" angle="40"/><translate z="-2.52"/></transform>
        <bsdf type="twosided"><bsdf type="roughplastic"><rgb name="diffuse_reflectance" value="0.8, 0.6, 0.45"/><float name="alpha" value="0.25"/></bsdf></bsdf>
    </shape>
</scene>
