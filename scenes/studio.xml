<!-- Product shot: a BTF on a UV sphere under a softbox (a square area light about 25° across,
     front left) and a dim environment map: glossy highlights that light sampling alone resolves
     poorly, the case for sampling the BTF's own lobes (-D sampling=cosine to compare).
     mi-btf render scenes/studio.xml -D btf=materials/cloth.btfz -o renders/studio.exr -->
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
    <default name="tiles" value="2"/>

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
        <float name="scale" value="0.25"/>
        <transform name="to_world"><rotate x="1" angle="90"/></transform>
    </emitter>
    <shape type="rectangle">
        <transform name="to_world">
            <scale value="0.9"/>
            <lookat origin="-2.2, -2.6, 2.4" target="0, 0, 0" up="0, 0, 1"/>
        </transform>
        <emitter type="area"><rgb name="radiance" value="6.0"/></emitter>
    </shape>

    <shape type="ply">
        <string name="filename" value="meshes/sphere.ply"/>
        <boolean name="face_normals" value="false"/>
        <bsdf type="btf">
            <string name="filename" value="$btf"/>
            <string name="sampling" value="$sampling"/>
            <string name="filter" value="$filter"/>
            <transform name="to_uv"><scale x="2" y="1"/><scale value="$tiles"/></transform>
        </bsdf>
    </shape>
</scene>
