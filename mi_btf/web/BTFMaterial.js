// BTFMaterial: a measured material (a packed BTF from loadBTF) on any three.js mesh with UVs.
//
//   import { loadBTF, BTFMaterial } from "./BTFMaterial.js";
//   const btf = await loadBTF("cloth.btfz", { onProgress: (e) => bar(e.received / e.total) });
//   mesh.material = new BTFMaterial({ btf, tiling: [4, 4] });
//
// A ShaderMaterial on the decoder the viewer uses (btf_decode.glsl), lit by the scene's
// DirectionalLights (colour x intensity = irradiance at normal incidence) and AmbientLight
// (a uniform sky of that radiance / pi, exact from the BTF). The tangent frame comes from the
// geometry's `tangent` attribute when it has one (glTF tangents, BufferGeometry.computeTangents),
// otherwise from screen-space derivatives of position and uv. Components are summed as they
// arrive; the image sharpens while the file streams in.
//
// Options: btf (required), tiling [u, v] (texture repeats per unit uv), scale (a multiplier of
// the decoded value), components (at most this many; default: all that have arrived).

import * as THREE from "three";

export { loadBTF, BTF, fetchWithRetry } from "./BTFLoader.js";

const SKY_VERT = "void main() { gl_Position = vec4(position.xy, 0.0, 1.0); }";

function decodeUniforms(btf) {
    const t = btf.textures, m = btf.meta;
    return {
        uL: { value: t.L }, uRange: { value: t.range }, uR: { value: t.R }, uSubset: { value: t.subset },
        uVPlanes: { value: t.Vplanes }, uVIndex: { value: t.Vindex }, uVAdj: { value: t.Vadj }, uVGrid: { value: t.Vgrid },
        uLPlanes: { value: t.Lplanes }, uLIndex: { value: t.Lindex }, uLAdj: { value: t.Ladj }, uLGrid: { value: t.Lgrid },
        uLRcpZ: { value: t.LrcpZ }, uSky: { value: null },
        uHeight: { value: t.height }, uViewT: { value: t.viewT },
        uParallax: { value: btf.parallax.on ? 1 : 0 },
        uComponents: { value: -1 }, uSubsets: { value: m.subsets }, uViews: { value: m.views },
    };
}

// The uniform-sky table of a BTF (btf_sky.frag.glsl): V x (C+1) RGB, redrawn when components arrive.
class SkyTable {
    constructor(btf) {
        const m = btf.meta;
        this.target = new THREE.WebGLRenderTarget(m.views, m.components + 1, {
            type: THREE.FloatType, format: THREE.RGBAFormat, minFilter: THREE.NearestFilter,
            magFilter: THREE.NearestFilter, depthBuffer: false, generateMipmaps: false });
        this.material = new THREE.ShaderMaterial({
            glslVersion: THREE.GLSL3, vertexShader: SKY_VERT, fragmentShader: btf.shaders.sky,
            uniforms: decodeUniforms(btf), depthTest: false, depthWrite: false });
        this.scene = new THREE.Scene();
        const quad = new THREE.Mesh(new THREE.PlaneGeometry(2, 2), this.material);
        quad.frustumCulled = false;
        this.scene.add(quad);
        this.camera = new THREE.Camera();
    }

    render(renderer) {
        const prev = renderer.getRenderTarget();
        renderer.setRenderTarget(this.target);
        renderer.render(this.scene, this.camera);
        renderer.setRenderTarget(prev);
    }
}

const skies = new WeakMap();            // one sky table per BTF, shared by its materials

export class BTFMaterial extends THREE.ShaderMaterial {
    constructor({ btf, tiling = [1, 1], scale = 1, components = null, ...rest } = {}) {
        if (!btf) throw new Error("BTFMaterial needs { btf } from loadBTF");
        super({
            glslVersion: THREE.GLSL3,
            vertexShader: btf.shaders.vert,
            fragmentShader: btf.shaders.frag,
            lights: true,
            uniforms: THREE.UniformsUtils.merge([THREE.UniformsLib.lights, {
                uScale: { value: scale }, uTiling: { value: new THREE.Vector2(...tiling) },
                uProbe: { value: 0 }, uProbeDirs: { value: null },
            }]),
            ...rest,
        });
        Object.assign(this.uniforms, decodeUniforms(btf));     // textures are shared, not cloned
        this.isBTFMaterial = true;
        this.btf = btf;
        this.maxComponents = components;
        this.defines = { ...this.defines };
    }

    get tiling() { return this.uniforms.uTiling.value; }
    set scale(s) { if (this.uniforms) this.uniforms.uScale.value = s; }
    get scale() { return this.uniforms.uScale.value; }

    onBeforeRender(renderer, scene, camera, geometry) {
        const tangents = !!geometry.attributes.tangent;
        if (tangents !== ("BTF_TANGENTS" in this.defines)) {
            if (tangents) this.defines.BTF_TANGENTS = ""; else delete this.defines.BTF_TANGENTS;
            this.needsUpdate = true;
        }
        const btf = this.btf;
        if (!skies.has(btf)) skies.set(btf, new SkyTable(btf));
        const sky = skies.get(btf);
        if (btf.skyDirty) {
            sky.material.uniforms.uComponents.value = btf.drawn - 1;
            sky.render(renderer);
            btf.skyDirty = false;
        }
        this.uniforms.uSky.value = sky.target.texture;
        const have = btf.drawn - 1;
        this.uniforms.uComponents.value = this.maxComponents === null ? have : Math.min(have, this.maxComponents);
    }
}
