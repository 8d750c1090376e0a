<scene version="3.0.0">
    <!-- A torus with radii R and r. -->
    <default name="spp" value="16"/>
    <default name="resx" value="400"/>
    <default name="resy" value="300"/>
    <default name="dist" value="5.2"/>
    <default name="height" value="2.6"/>
    <default name="floor" value="-0.62"/>
    <include filename="stage.xml"/>
    <shape type="vectorsurface" id="torus">
        <string name="x" value="(R + r*cos(v)) * cos(u)"/>
        <string name="y" value="(R + r*cos(v)) * sin(u)"/>
        <string name="z" value="r*sin(v)"/>
        <string name="u_min" value="0"/> <string name="u_max" value="2*pi"/>
        <string name="v_min" value="0"/> <string name="v_max" value="2*pi"/>
        <float name="R" value="1"/>
        <float name="r" value="0.35"/>
        <transform name="to_world"><rotate x="1" angle="30"/><translate z="0.45"/></transform>
        <bsdf type="roughconductor"><string name="material" value="Au"/><float name="alpha" value="0.12"/></bsdf>
    </shape>
</scene>
