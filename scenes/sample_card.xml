<!-- A flat card of BTF, tiled, seen at 45 degrees under a directional light and a dim sky:
     the scene of `mi-btf compare` (which also renders the microgeometry itself here). -->
<scene version="3.0.0">
    <default name="btf" value="materials/cloth.btfz"/>
    <default name="spp" value="64"/>
    <!-- the pixel sampler: independent, or multijitter / stratified / ldsampler (stratified
         sample points, which the data-driven sampling keeps stratified: less noise) -->
    <default name="sampler" value="independent"/>
    <!-- the btf BSDF's light sampling: auto (from the measured data where that pays for
         its cost per sample, else the cosine lobe), data or cosine -->
    <default name="sampling" value="auto"/>
    <default name="filter" value="auto"/>  <!-- the btf spatial filter: auto (bicubic where the file's height map varies, else bilinear), bilinear, nearest, bicubic -->
    <default name="res" value="256"/>
    <default name="tiles" value="5"/>
    <default name="max_depth" value="2"/>
    <default name="components" value="-1"/>
    <default name="height_from" value=""/>

    <integrator type="path"><integer name="max_depth" value="$max_depth"/></integrator>

    <sensor type="perspective">
        <float name="fov" value="30"/>
        <transform name="to_world"><lookat origin="0, -2.9, 2.9" target="0, 0, 0" up="0, 0, 1"/></transform>
        <sampler type="$sampler"><integer name="sample_count" value="$spp"/></sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res"/><integer name="height" value="$res"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <emitter type="envmap">
        <string name="filename" value="sky.exr"/>
        <float name="scale" value="0.3"/>
        <transform name="to_world"><rotate x="1" angle="90"/></transform>
    </emitter>
    <emitter type="directional">
        <vector name="direction" value="-0.5, 0.35, -0.79"/>
        <rgb name="irradiance" value="3.0"/>
    </emitter>

    <shape type="rectangle" id="card">
        <bsdf type="btf">
            <string name="filename" value="$btf"/>
            <string name="sampling" value="$sampling"/>
            <string name="filter" value="$filter"/>
            <integer name="components" value="$components"/>
            <string name="height_from" value="$height_from"/>
            <transform name="to_uv"><scale value="$tiles"/></transform>
        </bsdf>
    </shape>
</scene>
