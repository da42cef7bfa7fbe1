// Minimal reader for the GLB meshes the server makes with trimesh:
// one mesh primitive with POSITION, NORMAL, TEXCOORD_0 and indices.
const COMPONENTS = { SCALAR: 1, VEC2: 2, VEC3: 3, VEC4: 4 };
const ARRAYS = { 5121: Uint8Array, 5123: Uint16Array, 5125: Uint32Array, 5126: Float32Array };

export async function loadGLB(url) {
    const buf = await (await fetch(url)).arrayBuffer();
    const dv = new DataView(buf);
    if (dv.getUint32(0, true) !== 0x46546c67) throw new Error(`${url}: not a GLB file`);
    const jsonLen = dv.getUint32(12, true);
    const gltf = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 20, jsonLen)));
    const binStart = 20 + jsonLen + 8;
    const read = (i) => {
        const acc = gltf.accessors[i];
        const bv = gltf.bufferViews[acc.bufferView];
        const T = ARRAYS[acc.componentType];
        const n = acc.count * COMPONENTS[acc.type];
        const off = binStart + (bv.byteOffset || 0) + (acc.byteOffset || 0);
        return new T(buf.slice(off, off + n * T.BYTES_PER_ELEMENT));
    };
    const prim = gltf.meshes[0].primitives[0];
    const a = prim.attributes;
    const uv = read(a.TEXCOORD_0);
    for (let i = 1; i < uv.length; i += 2) uv[i] = 1 - uv[i];    // glTF's v runs down, ours up
    return { position: read(a.POSITION), normal: read(a.NORMAL), uv, indices: Uint32Array.from(read(prim.indices)) };
}
