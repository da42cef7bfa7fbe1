<!-- Material preview: a BTF on a UV sphere, environment map plus a directional sun.
     mi-btf render scenes/preview_sphere.xml -D btf=materials/cloth.btfz -o renders/sphere.exr -->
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
    <default name="res" value="320"/>
    <!-- A raw BTF folder as $btf renders with the parallax height of this packed file. -->
    <default name="height_from" value=""/>
    <default name="tiles" value="6"/>
    <!-- The sun, a delta light, is reached by emitter samples only; the sky also by BSDF
         samples (MIS). Giving the sun 256 of 257 emitter samples (Mitsuba's default choice is
         uniform; 16 of 17 before) lowers the noise of every sample material with either sampler
         (benchmarks/sampling_bench.py). -->
    <default name="sun_weight" value="256"/>

    <integrator type="path"><integer name="max_depth" value="3"/></integrator>

    <sensor type="perspective">
        <float name="fov" value="28"/>
        <transform name="to_world"><lookat origin="0.2, -4.6, 1.9" target="0, 0, 0" up="0, 0, 1"/></transform>
        <sampler type="$sampler"><integer name="sample_count" value="$spp"/></sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res"/><integer name="height" value="$res"/>
            <rfilter type="gaussian"/>
        </film>
    </sensor>

    <emitter type="envmap">
        <string name="filename" value="sky.exr"/>
        <float name="scale" value="0.6"/>
        <transform name="to_world"><rotate x="1" angle="90"/></transform>
    </emitter>
    <emitter type="directional">
        <vector name="direction" value="0.55, 0.6, -0.6"/>
        <rgb name="irradiance" value="3.0"/>
        <float name="sampling_weight" value="$sun_weight"/>
    </emitter>

    <shape type="ply">
        <string name="filename" value="meshes/sphere.ply"/>
        <boolean name="face_normals" value="false"/>
        <bsdf type="btf">
            <string name="filename" value="$btf"/>
            <string name="sampling" value="$sampling"/>
            <string name="filter" value="$filter"/>
            <string name="height_from" value="$height_from"/>
            <transform name="to_uv"><scale x="2" y="1"/><scale value="$tiles"/></transform>
        </bsdf>
    </shape>
</scene>
