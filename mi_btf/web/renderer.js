// WebGL2 renderer of packed BTFs: textures in the file's layout, btf.{vert,frag}.glsl.

import { loadGLSL } from "./glsl.js";
import { parallaxTables } from "./packed.js";

function compile(gl, type, src) {
    const s = gl.createShader(type);
    gl.shaderSource(s, src);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
    return s;
}

export class Renderer {
    static async create(canvas, base = "/web/") {
        const gl = canvas.getContext("webgl2", { antialias: false, preserveDrawingBuffer: true });
        if (!gl) throw new Error("WebGL2 is not available");
        const r = new Renderer(gl);
        const abs = new URL(base, location.href).href;
        const [vs, fs] = await Promise.all([loadGLSL(abs + "btf.vert.glsl"), loadGLSL(abs + "btf.frag.glsl")]);
        const p = gl.createProgram();
        gl.attachShader(p, compile(gl, gl.VERTEX_SHADER, vs));
        gl.attachShader(p, compile(gl, gl.FRAGMENT_SHADER, fs));
        gl.linkProgram(p);
        if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(p));
        r.program = p;
        r.floatTargets = !!gl.getExtension("EXT_color_buffer_float");
        r.floatLinear = !!gl.getExtension("OES_texture_float_linear");
        r.quad = r.mesh({ position: new Float32Array([-1, -1, 0, 1, -1, 0, 1, 1, 0, -1, 1, 0]),
                          normal: new Float32Array(12), uv: new Float32Array(8),
                          indices: new Uint32Array([0, 1, 2, 0, 2, 3]) });
        return r;
    }

    constructor(gl) { this.gl = gl; this.tex = {}; this.components = -1; this.btf = null; }

    mesh(m) {
        const gl = this.gl;
        const vao = gl.createVertexArray();
        gl.bindVertexArray(vao);
        [[m.position, 3], [m.normal, 3], [m.uv, 2]].forEach(([data, n], loc) => {
            const b = gl.createBuffer();
            gl.bindBuffer(gl.ARRAY_BUFFER, b);
            gl.bufferData(gl.ARRAY_BUFFER, data, gl.STATIC_DRAW);
            gl.enableVertexAttribArray(loc);
            gl.vertexAttribPointer(loc, n, gl.FLOAT, false, 0, 0);
        });
        const ib = gl.createBuffer();
        gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, ib);
        gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, m.indices, gl.STATIC_DRAW);
        gl.bindVertexArray(null);
        return { vao, count: m.indices.length };
    }

    _tex2d(name, internal, format, type, w, h, data) {
        const gl = this.gl;
        const t = this.tex[name] || gl.createTexture();
        gl.bindTexture(gl.TEXTURE_2D, t);
        gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
        gl.texImage2D(gl.TEXTURE_2D, 0, internal, w, h, 0, format, type, data);
        gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
        gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
        this.tex[name] = t;
    }

    // Upload the small tensors (everything but L) and allocate the layer array.
    setTables(meta, t, Ldtype = "u8") {
        const gl = this.gl;
        const C1 = meta.components + 1, S = meta.subsets, V = meta.views, Lt = meta.lights;
        this.btf = { meta, C1, S, V, Lt, Ldtype, qmax: meta.bits === 8 ? 255 : 65535 };
        this._tex2d("range", gl.RG32F, gl.RG, gl.FLOAT, S, C1, t.L_range);
        this._tex2d("R", gl.RGB16F, gl.RGB, gl.HALF_FLOAT, Lt, C1 * V, null);      // filled per component
        this._tex2d("subset", gl.R32I, gl.RED_INTEGER, gl.INT, V, 1, t.view_subset);
        const dirs = t.light_dirs, rcpZ = new Float32Array(Lt);
        for (let i = 0; i < Lt; ++i) rcpZ[i] = 1 / dirs[3 * i + 2];
        this._tex2d("LrcpZ", gl.R32F, gl.RED, gl.FLOAT, Lt, 1, rcpZ);
        const par = parallaxTables(meta, t);
        this._tex2d("height", gl.R32F, gl.RED, gl.FLOAT, par.width, par.heightRows, par.height);
        this._tex2d("viewT", gl.RG32F, gl.RG, gl.FLOAT, V, 1, par.viewT);
        this.btf.parallax = par;
        for (const pre of ["view", "light"]) {
            const T = t[`${pre}_planes`].shape[0], G = t[`${pre}_grid`].shape[0];
            const P = pre === "view" ? "V" : "L";
            this._tex2d(`${P}planes`, gl.RGB32F, gl.RGB, gl.FLOAT, 3, T, t[`${pre}_planes`]);
            this._tex2d(`${P}index`, gl.RGB32I, gl.RGB_INTEGER, gl.INT, 1, T, t[`${pre}_index`]);
            this._tex2d(`${P}adj`, gl.RGB32I, gl.RGB_INTEGER, gl.INT, 1, T, t[`${pre}_adj`]);
            this._tex2d(`${P}grid`, gl.R32I, gl.RED_INTEGER, gl.INT, G, G, t[`${pre}_grid`]);
        }
        if (this.tex.L) gl.deleteTexture(this.tex.L);    // texStorage3D is immutable: a new material needs a new texture
        const L = gl.createTexture();
        gl.bindTexture(gl.TEXTURE_2D_ARRAY, L);
        const W = meta.width, H = meta.height;
        const levels = 1 + Math.floor(Math.log2(Math.max(W, H)));
        if (meta.bits !== 8 && !this.floatLinear) throw new Error("16-bit files need OES_texture_float_linear");
        gl.texStorage3D(gl.TEXTURE_2D_ARRAY, levels, meta.bits === 8 ? gl.R8 : gl.R32F, W, H, C1 * S);
        gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_MIN_FILTER, gl.LINEAR_MIPMAP_LINEAR);
        gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_MAG_FILTER, gl.LINEAR);
        gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_WRAP_S, gl.REPEAT);
        gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_WRAP_T, gl.REPEAT);
        this.tex.L = L;
        this.components = -1;
        this.have = new Array(C1).fill(false);
    }

    // Component k: layer k of every subset (one contiguous piece of the file) with its
    // mipmaps, and R[k] (V rows of the R texture).
    setLayer(k, data, r) {
        const gl = this.gl, b = this.btf;
        gl.bindTexture(gl.TEXTURE_2D, this.tex.R);
        gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
        gl.texSubImage2D(gl.TEXTURE_2D, 0, 0, k * b.V, b.Lt, b.V, gl.RGB,
                       r instanceof Float32Array ? gl.FLOAT : gl.HALF_FLOAT, r);     // v2: float32, rounded to half
        gl.bindTexture(gl.TEXTURE_2D_ARRAY, this.tex.L);
        gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
        const W = b.meta.width, H = b.meta.height;
        if (b.meta.bits === 8) {
            gl.texSubImage3D(gl.TEXTURE_2D_ARRAY, 0, 0, 0, k * b.S, W, H, b.S, gl.RED, gl.UNSIGNED_BYTE, data);
        } else {
            const f = Float32Array.from(data, (q) => q / b.qmax);
            gl.texSubImage3D(gl.TEXTURE_2D_ARRAY, 0, 0, 0, k * b.S, W, H, b.S, gl.RED, gl.FLOAT, f);
        }
        gl.generateMipmap(gl.TEXTURE_2D_ARRAY);
        this.have[k] = true;
        while (this.components + 1 < b.C1 && this.have[this.components + 1]) this.components++;
    }

    _bind(u) {
        const gl = this.gl, p = this.program;
        gl.useProgram(p);
        const units = [["uL", "L", gl.TEXTURE_2D_ARRAY], ["uRange", "range"], ["uR", "R"], ["uSubset", "subset"],
                       ["uVPlanes", "Vplanes"], ["uVIndex", "Vindex"], ["uVAdj", "Vadj"], ["uVGrid", "Vgrid"],
                       ["uLPlanes", "Lplanes"], ["uLIndex", "Lindex"], ["uLAdj", "Ladj"], ["uLGrid", "Lgrid"],
                       ["uLRcpZ", "LrcpZ"], ["uProbeDirs", "probeDirs"], ["uHeight", "height"], ["uViewT", "viewT"]];
        if (u.probeDirs) {          // one (view, light) pair per pixel: view at (x, y), light at (x, y + h)
            const [w, h, dirs] = u.probeDirs;
            this._tex2d("probeDirs", gl.RGBA32F, gl.RGBA, gl.FLOAT, w, 2 * h, dirs);
        } else if (!this.tex.probeDirs) {
            this._tex2d("probeDirs", gl.RGBA32F, gl.RGBA, gl.FLOAT, 1, 2, new Float32Array(8));
        }
        units.forEach(([uname, tname, target], i) => {
            gl.activeTexture(gl.TEXTURE0 + i);
            gl.bindTexture(target || gl.TEXTURE_2D, this.tex[tname]);
            gl.uniform1i(gl.getUniformLocation(p, uname), i);
        });
        const b = this.btf;
        const k = u.components === undefined ? this.components : Math.min(u.components, this.components);
        gl.uniform1i(gl.getUniformLocation(p, "uComponents"), k);
        gl.uniform1i(gl.getUniformLocation(p, "uSubsets"), b.S);
        gl.uniform1i(gl.getUniformLocation(p, "uViews"), b.V);
        gl.uniform1i(gl.getUniformLocation(p, "uParallax"), b.parallax.on ? 1 : 0);
        gl.uniform1f(gl.getUniformLocation(p, "uScale"), u.scale ?? 1.0);
        gl.uniform2fv(gl.getUniformLocation(p, "uTiling"), u.tiling ?? [1, 1]);
        gl.uniform3fv(gl.getUniformLocation(p, "uEye"), u.eye ?? [0, 0, 3]);
        gl.uniform3fv(gl.getUniformLocation(p, "uLightDir"), u.lightDir ?? [0, 0, 1]);
        gl.uniform1f(gl.getUniformLocation(p, "uIrradiance"), u.irradiance ?? 1.0);
        gl.uniform1f(gl.getUniformLocation(p, "uExposure"), u.exposure ?? 0.0);
        gl.uniform1i(gl.getUniformLocation(p, "uProbe"), u.probeDirs ? 2 : u.probe ? 1 : 0);
        gl.uniform3fv(gl.getUniformLocation(p, "uProbeView"), u.probeView ?? [0, 0, 1]);
        gl.uniform3fv(gl.getUniformLocation(p, "uProbeLight"), u.probeLight ?? [0, 0, 1]);
        gl.uniform1i(gl.getUniformLocation(p, "uLinear"), u.linear ? 1 : 0);
        gl.uniformMatrix4fv(gl.getUniformLocation(p, "uViewProj"), false, u.viewProj ?? new Float32Array(16));
    }

    ready() { return this.btf !== null && this.components >= 0; }

    // Draw a mesh to the canvas (display, tonemapped).
    draw(mesh, u) {
        const gl = this.gl;
        gl.bindFramebuffer(gl.FRAMEBUFFER, null);
        gl.viewport(0, 0, gl.canvas.width, gl.canvas.height);
        gl.clearColor(0.08, 0.08, 0.09, 1);
        gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
        if (!this.ready()) return;
        gl.enable(gl.DEPTH_TEST);
        this._bind(u);
        gl.bindVertexArray(mesh.vao);
        gl.drawElements(gl.TRIANGLES, mesh.count, gl.UNSIGNED_INT, 0);
    }

    // Render to a W x H float target and read it back: RGBA float32, row 0 = bottom (v = 0).
    renderFloat(w, h, u, mesh = null) {
        const gl = this.gl;
        if (!this.floatTargets) throw new Error("EXT_color_buffer_float is not available");
        const fb = gl.createFramebuffer(), tex = gl.createTexture(), depth = gl.createRenderbuffer();
        gl.bindTexture(gl.TEXTURE_2D, tex);
        gl.texStorage2D(gl.TEXTURE_2D, 1, gl.RGBA32F, w, h);
        gl.bindRenderbuffer(gl.RENDERBUFFER, depth);
        gl.renderbufferStorage(gl.RENDERBUFFER, gl.DEPTH_COMPONENT24, w, h);
        gl.bindFramebuffer(gl.FRAMEBUFFER, fb);
        gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, tex, 0);
        gl.framebufferRenderbuffer(gl.FRAMEBUFFER, gl.DEPTH_ATTACHMENT, gl.RENDERBUFFER, depth);
        gl.viewport(0, 0, w, h);
        gl.clearColor(0, 0, 0, 0);
        gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
        gl.enable(gl.DEPTH_TEST);
        this._bind({ ...u, linear: true });
        const m = mesh || this.quad;
        gl.bindVertexArray(m.vao);
        gl.drawElements(gl.TRIANGLES, m.count, gl.UNSIGNED_INT, 0);
        const out = new Float32Array(w * h * 4);
        gl.readPixels(0, 0, w, h, gl.RGBA, gl.FLOAT, out);          // waits for the draw
        gl.bindFramebuffer(gl.FRAMEBUFFER, null);
        gl.deleteFramebuffer(fb); gl.deleteTexture(tex); gl.deleteRenderbuffer(depth);
        return out;
    }
}
