// loadBTF(url, { onProgress }): a packed BTF (.btfz, docs/format.md) over plain HTTP, as three.js
// textures that fill in component by component (docs/streaming.md, "HTTP").
//
// Where the host answers Range requests, the loader asks for the header, then the tables,
// then for each component k the slices R[k] and L[k] (each contiguous in the component-major
// file), so a preview draws after the tables and the first component, whatever the tensor
// order. Where it does not (python -m http.server), one streaming GET is parsed as it
// arrives: a component is ready once both its slices have crossed the wire.
//
// Resolves, once the tables and component 0 are in, to a BTF (a three.js EventDispatcher):
//   btf.textures        the uniforms BTFMaterial binds (L, range, R, subset, tables, LrcpZ)
//   btf.components      components ready so far (layers 0 .. components - 1)
//   btf.meta            the file's metadata (title, sizes, error report)
//   btf.done            a Promise of the whole file
//   events              'progress' { received, total, components }, 'component' { k }, 'done', 'error'

import * as THREE from "three";
import { loadGLSL } from "./glsl.js";

const TYPES = { U8: Uint8Array, U16: Uint16Array, I32: Int32Array, F16: Uint16Array, F32: Float32Array };
const SHADERS = ["btf_material.vert.glsl", "btf_material.frag.glsl", "btf_sky.frag.glsl"];

function typed(dtype, bytes) {
    const T = TYPES[dtype];
    if (!T) throw new Error(`unsupported dtype ${dtype}`);
    return new T(bytes.buffer.slice(bytes.byteOffset, bytes.byteOffset + bytes.byteLength));   // copy: aligned
}

function dataTexture(data, w, h, format, type, internal = null) {
    const t = new THREE.DataTexture(data, w, h, format, type);
    if (internal) t.internalFormat = internal;
    t.minFilter = t.magFilter = THREE.NearestFilter;
    t.generateMipmaps = false;
    t.unpackAlignment = 1;
    t.needsUpdate = true;
    return t;
}

function rgba(src, n, per, T) {                 // (n, per) rows -> (n, 4), the rest zero
    const out = new T(n * 4);
    for (let i = 0; i < n; ++i) for (let c = 0; c < per; ++c) out[4 * i + c] = src[per * i + c];
    return out;
}

export class BTF extends THREE.EventDispatcher {
    constructor(meta, entries, shaders) {
        super();
        this.meta = meta;
        this.entries = entries;
        this.shaders = shaders;
        this.components = 0;
        this.received = 0;
        this.total = 0;
        this.firstFrameBytes = null;
        this.have = [];
        const m = meta;
        this.C1 = m.components + 1;
        this.textures = {};
    }

    get title() {
        return this.meta.title || this.meta.material || this.meta.source?.material || this.meta.source?.file || "BTF";
    }

    // The small tensors: everything but L and R.
    setTables(t) {
        const m = this.meta, C1 = this.C1, S = m.subsets, V = m.views, Lt = m.lights, W = m.width, H = m.height;
        const tx = this.textures;
        tx.range = dataTexture(t.L_range, S, C1, THREE.RGFormat, THREE.FloatType);
        tx.subset = dataTexture(t.view_subset, V, 1, THREE.RedIntegerFormat, THREE.IntType, "R32I");
        const rcpZ = new Float32Array(Lt);
        for (let i = 0; i < Lt; ++i) rcpZ[i] = 1 / t.light_dirs[3 * i + 2];
        tx.LrcpZ = dataTexture(rcpZ, Lt, 1, THREE.RedFormat, THREE.FloatType);
        for (const [pre, P] of [["view", "V"], ["light", "L"]]) {
            const T = this.entries[`${pre}_planes`].shape[0], G = this.entries[`${pre}_grid`].shape[0];
            tx[`${P}planes`] = dataTexture(rgba(t[`${pre}_planes`], 3 * T, 3, Float32Array), 3, T, THREE.RGBAFormat,
                                           THREE.FloatType);
            tx[`${P}index`] = dataTexture(rgba(t[`${pre}_index`], T, 3, Int32Array), 1, T, THREE.RGBAIntegerFormat,
                                          THREE.IntType, "RGBA32I");
            tx[`${P}adj`] = dataTexture(rgba(t[`${pre}_adj`], T, 3, Int32Array), 1, T, THREE.RGBAIntegerFormat,
                                        THREE.IntType, "RGBA32I");
            tx[`${P}grid`] = dataTexture(t[`${pre}_grid`], G, G, THREE.RedIntegerFormat, THREE.IntType, "R32I");
        }
        // R: width Lt, height C1 * V, RGBA half floats (alpha unused), filled per component
        this._R = new Uint16Array(Lt * C1 * V * 4);
        tx.R = dataTexture(this._R, Lt, C1 * V, THREE.RGBAFormat, THREE.HalfFloatType);
        // L: C1 * S layers of W x H; 8-bit as R8 (q / 255 by the sampler), 16-bit as R32F (q / 65535)
        const eight = m.bits === 8;
        this._L = eight ? new Uint8Array(W * H * C1 * S) : new Float32Array(W * H * C1 * S);
        const L = new THREE.DataArrayTexture(this._L, W, H, C1 * S);
        L.format = THREE.RedFormat;
        L.type = eight ? THREE.UnsignedByteType : THREE.FloatType;
        L.wrapS = L.wrapT = THREE.RepeatWrapping;
        L.magFilter = THREE.LinearFilter;
        L.minFilter = eight ? THREE.LinearMipmapLinearFilter : THREE.LinearFilter;
        L.generateMipmaps = eight;
        L.unpackAlignment = 1;
        tx.L = L;
    }

    // Component k: L[k] of every subset (S x H x W, the file's dtype) and R[k] (V x Lt x 3 float16 bits).
    setComponent(k, Lk, Rk) {
        const m = this.meta, S = m.subsets, W = m.width, H = m.height, V = m.views, Lt = m.lights;
        const per = S * W * H;
        if (m.bits === 8) this._L.set(Lk, k * per);
        else for (let i = 0; i < per; ++i) this._L[k * per + i] = Lk[i] / 65535;
        const L = this.textures.L;
        for (let s = 0; s < S; ++s) L.addLayerUpdate(k * S + s);
        L.needsUpdate = true;
        const base = k * V * Lt * 4;
        for (let i = 0; i < V * Lt; ++i) {
            this._R[base + 4 * i] = Rk[3 * i];
            this._R[base + 4 * i + 1] = Rk[3 * i + 1];
            this._R[base + 4 * i + 2] = Rk[3 * i + 2];
        }
        this.textures.R.needsUpdate = true;
        this.have[k] = true;
        const before = this.components;
        while (this.components < this.C1 && this.have[this.components]) this.components++;
        if (this.components > before) {
            this.skyDirty = true;
            if (this.firstFrameBytes === null) this.firstFrameBytes = this.received;
            this.dispatchEvent({ type: "component", k, components: this.components });
        }
    }

    progress() {
        this.dispatchEvent({ type: "progress", received: this.received, total: this.total, components: this.components });
    }
}

// Byte ranges of the pieces, relative to the file: header, tables span, R[k], L[k].
function layout(entries, start) {
    const span = (name) => entries[name].data_offsets.map((o) => o + start);
    const tables = Object.keys(entries).filter((n) => n !== "L" && n !== "R");
    const lo = Math.min(...tables.map((n) => span(n)[0])), hi = Math.max(...tables.map((n) => span(n)[1]));
    const [l0, l1] = span("L"), [r0, r1] = span("R");
    const C1 = entries.L.shape[0];
    const piece = (a, b, k) => [a + ((b - a) / C1) * k, a + ((b - a) / C1) * (k + 1)];
    return { tables, lo, hi, L: (k) => piece(l0, l1, k), R: (k) => piece(r0, r1, k), C1 };
}

function parseHeader(bytes) {
    const n = Number(new DataView(bytes.buffer, bytes.byteOffset, 8).getBigUint64(0, true));
    if (bytes.byteLength < 8 + n) return null;
    const header = JSON.parse(new TextDecoder().decode(bytes.subarray(8, 8 + n)));
    const meta = JSON.parse(header.__metadata__.mi_btf);
    delete header.__metadata__;
    return { meta, entries: header, start: 8 + n };
}

function tablesOf(entries, names, get) {
    const t = {};
    for (const name of names) {
        const e = entries[name];
        t[name] = typed(e.dtype, get(e.data_offsets));
        t[name].shape = e.shape;
    }
    return t;
}

async function fetchOk(url, init) {
    const r = await fetch(url, init);
    if (!r.ok) throw new Error(`${url}: HTTP ${r.status}`);
    return r;
}

// Range transport: header, tables, then R[k] and L[k] for every k (two requests at a time).
async function viaRange(url, first, total, btfReady, signal) {
    let buf = new Uint8Array(await first.arrayBuffer());
    let head = parseHeader(buf);
    if (!head) {                                    // a header longer than the first answer
        const n = Number(new DataView(buf.buffer, 0, 8).getBigUint64(0, true));
        const r = await fetchOk(url, { headers: { Range: `bytes=0-${8 + n - 1}` }, signal });
        buf = new Uint8Array(await r.arrayBuffer());
        head = parseHeader(buf);
    }
    const btf = await btfReady(head, total);
    btf.received = buf.byteLength;
    const lay = layout(head.entries, head.start);
    const range = async (a, b) => {
        const r = await fetchOk(url, { headers: { Range: `bytes=${a}-${b - 1}` }, signal });
        const got = new Uint8Array(await r.arrayBuffer());
        if (got.byteLength !== b - a) throw new Error(`${url}: asked for ${b - a} bytes, got ${got.byteLength}`);
        btf.received += got.byteLength;
        btf.progress();
        return got;
    };
    const tb = await range(lay.lo, lay.hi);
    btf.setTables(tablesOf(head.entries, lay.tables, ([a, b]) => tb.subarray(a + head.start - lay.lo, b + head.start - lay.lo)));
    for (let k = 0; k < lay.C1; ++k) {
        const [[ra, rb], [la, lb]] = [lay.R(k), lay.L(k)];
        const [rk, lk] = await Promise.all([range(ra, rb), range(la, lb)]);
        btf.setComponent(k, typed(head.entries.L.dtype, lk), typed(head.entries.R.dtype, rk));
        btf.progress();
    }
    return btf;
}

// Streaming GET: the body in file order; each piece handed over once complete.
async function viaStream(response, total, btfReady) {
    const reader = response.body.getReader();
    let buf = new Uint8Array(total || 1 << 20), n = 0, head = null, btf = null, lay = null, tablesDone = false;
    let next = 0;                                   // next component to hand over
    for (;;) {
        const { done, value } = await reader.read();
        if (value) {
            if (n + value.byteLength > buf.byteLength) {
                const bigger = new Uint8Array(Math.max(2 * buf.byteLength, n + value.byteLength));
                bigger.set(buf.subarray(0, n));
                buf = bigger;
            }
            buf.set(value, n);
            n += value.byteLength;
        }
        if (!head && n >= 8) {
            head = parseHeader(buf.subarray(0, n));
            if (head) {
                btf = await btfReady(head, total);
                lay = layout(head.entries, head.start);
            }
        }
        if (btf) {
            btf.received = n;
            if (!tablesDone && n >= lay.hi) {
                btf.setTables(tablesOf(head.entries, lay.tables, ([a, b]) => buf.subarray(a + head.start, b + head.start)));
                tablesDone = true;
            }
            while (tablesDone && next < lay.C1 && n >= Math.max(lay.R(next)[1], lay.L(next)[1])) {
                const [la, lb] = lay.L(next), [ra, rb] = lay.R(next);
                btf.setComponent(next, typed(head.entries.L.dtype, buf.subarray(la, lb)),
                                 typed(head.entries.R.dtype, buf.subarray(ra, rb)));
                next++;
            }
            btf.progress();
        }
        if (done) break;
    }
    if (!btf || next < lay.C1) throw new Error(`${response.url}: the file ended after ${n} bytes`);
    return btf;
}

export async function loadBTF(url, { onProgress = null, signal = null } = {}) {
    url = new URL(url, location.href).href;
    const shaderBase = new URL(".", import.meta.url).href;
    const shaders = Promise.all(SHADERS.map((s) => loadGLSL(shaderBase + s)));
    let resolveFirst, rejectFirst;
    const first = new Promise((res, rej) => { resolveFirst = res; rejectFirst = rej; });
    let btf = null;
    let transport = null;
    const btfReady = async (head, total) => {
        const [vert, frag, sky] = await shaders;
        btf = new BTF(head.meta, head.entries, { vert, frag, sky });
        btf.total = total || 0;
        btf.url = url;
        btf.transport = transport;
        if (onProgress) btf.addEventListener("progress", onProgress);
        btf.addEventListener("component", () => resolveFirst(btf));
        return btf;
    };
    const done = (async () => {
        const r = await fetchOk(url, { headers: { Range: "bytes=0-65535" }, signal });
        const size = r.status === 206 ? Number((r.headers.get("Content-Range") || "").split("/")[1])
                                      : Number(r.headers.get("Content-Length"));
        transport = r.status === 206 ? "range" : "stream";
        btf = r.status === 206 ? await viaRange(url, r, size, btfReady, signal) : await viaStream(r, size, btfReady);
        btf.dispatchEvent({ type: "done" });
        return btf;
    })();
    done.catch((e) => { rejectFirst(e); if (btf) btf.dispatchEvent({ type: "error", error: e }); });
    const b = await first;
    b.done = done;
    return b;
}
