// loadBTF(url, { onProgress, onStatus, signal, name }): a packed BTF (.btfz, docs/format.md)
// over plain HTTP, as three.js textures that fill in component by component
// (docs/streaming.md, "HTTP").
//
// Where the host answers Range requests, the loader asks for the header, then the tables,
// then for each component k the slices R[k] and L[k] (each contiguous in the component-major
// file), so a preview draws after the tables and the first component, whatever the tensor
// order. Where it does not (python -m http.server), one streaming GET is parsed as it
// arrives: a component is ready once both its slices have crossed the wire.
//
// A request that fails (a drop, a stall ended by the network, a 5xx) is retried with
// exponential backoff and resumes at the piece it was fetching; pieces are kept in the Cache
// API, so a reload takes what it already has from there ('status' events tell each state).
//
// A file the format refuses (docs/format.md §3.7: check.js) rejects with one BTFFormatError
// naming the file (options.name, else the URL) and the field, and is not retried.
//
// Resolves, once the tables and component 0 are in, to a BTF (a three.js EventDispatcher):
//   btf.textures        the uniforms BTFMaterial binds (L, range, R, subset, tables, LrcpZ)
//   btf.components      components ready so far (layers 0 .. components - 1)
//   btf.received        bytes of the file in hand; btf.wire: bytes that crossed the network;
//   btf.firstFrameBytes bytes crossed when component 0 was ready
//   btf.meta            the file's metadata (title, sizes, error report)
//   btf.done            a Promise of the whole file
//   events              'progress' { received, total, components }, 'component' { k }, 'done', 'error',
//                       'status' { state: 'reconnecting' | 'resumed', attempt, delay }

import * as THREE from "three";
import { loadGLSL } from "./glsl.js";
import { checkR16, checkTables, readHeader } from "./check.js";
import { parallaxTables, v2Component, v2Layout, v2Tables } from "./packed.js";

const TYPES = { U8: Uint8Array, U16: Uint16Array, I32: Int32Array, F16: Uint16Array, F32: Float32Array };
const SHADERS = ["btf_material.vert.glsl", "btf_material.frag.glsl", "btf_sky.frag.glsl"];
export const PROBE = 16384;       // bytes of the first request: the header (a longer one is asked for again)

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
        this.received = 0;         // bytes of the file in hand (from the wire or the cache)
        this.wire = 0;             // bytes that crossed the network
        this.fromCache = 0;        // bytes taken from the Cache API
        this.reconnects = 0;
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
        this.parallax = parallaxTables(m, t);
        tx.height = dataTexture(this.parallax.height, this.parallax.width, this.parallax.heightRows, THREE.RedFormat,
                                THREE.FloatType);
        tx.viewT = dataTexture(this.parallax.viewT, V, 1, THREE.RGFormat, THREE.FloatType);
        for (const [pre, P] of [["view", "V"], ["light", "L"]]) {
            const T = t[`${pre}_planes`].shape[0], G = t[`${pre}_grid`].shape[0];
            tx[`${P}planes`] = dataTexture(rgba(t[`${pre}_planes`], 3 * T, 3, Float32Array), 3, T, THREE.RGBAFormat,
                                           THREE.FloatType);
            tx[`${P}index`] = dataTexture(rgba(t[`${pre}_index`], T, 3, Int32Array), 1, T, THREE.RGBAIntegerFormat,
                                          THREE.IntType, "RGBA32I");
            tx[`${P}adj`] = dataTexture(rgba(t[`${pre}_adj`], T, 3, Int32Array), 1, T, THREE.RGBAIntegerFormat,
                                        THREE.IntType, "RGBA32I");
            tx[`${P}grid`] = dataTexture(t[`${pre}_grid`], G, G, THREE.RedIntegerFormat, THREE.IntType, "R32I");
        }
        // R: width Lt, height C1 * V, RGBA half floats (alpha unused), filled per component;
        // version 2 weights arrive as float32 and are rounded to half by the upload
        const v2 = m.version >= 2;
        this._R = v2 ? new Float32Array(Lt * C1 * V * 4) : new Uint16Array(Lt * C1 * V * 4);
        tx.R = dataTexture(this._R, Lt, C1 * V, THREE.RGBAFormat, v2 ? THREE.FloatType : THREE.HalfFloatType,
                           v2 ? "RGBA16F" : null);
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
        if (t.preview) this.setPreview(t.preview);
    }

    // Version 2: the preview (the mean layer at 1/f resolution, S x ph x pw) bilinearly
    // upsampled (wrapping) into layer 0 with R[0] = 1, drawn until L[0] itself arrives.
    setPreview(p) {
        const m = this.meta, S = m.subsets, W = m.width, H = m.height, f = m.preview_factor, V = m.views, Lt = m.lights;
        const [, ph, pw] = p.shape, per = W * H, eight = m.bits === 8;
        for (let s = 0; s < S; ++s) {
            const src = p.subarray(s * ph * pw, (s + 1) * ph * pw);
            for (let y = 0; y < H; ++y) {
                const fy = (y + 0.5) / f - 0.5, y0 = Math.floor(fy), ty = fy - y0;
                const r0 = ((y0 % ph) + ph) % ph, r1 = (r0 + 1) % ph;
                for (let x = 0; x < W; ++x) {
                    const fx = (x + 0.5) / f - 0.5, x0 = Math.floor(fx), tx = fx - x0;
                    const c0 = ((x0 % pw) + pw) % pw, c1 = (c0 + 1) % pw;
                    const q = (1 - ty) * ((1 - tx) * src[r0 * pw + c0] + tx * src[r0 * pw + c1])
                            + ty * ((1 - tx) * src[r1 * pw + c0] + tx * src[r1 * pw + c1]);
                    this._L[s * per + y * W + x] = eight ? Math.round(q) : q / 65535;
                }
            }
            this.textures.L.addLayerUpdate(s);
        }
        this.textures.L.needsUpdate = true;
        const one = this._R instanceof Float32Array ? 1 : 0x3c00;                 // 1 (float16 bits in v1)
        for (let i = 0; i < V * Lt; ++i) this._R.fill(one, 4 * i, 4 * i + 3);
        this.textures.R.needsUpdate = true;
        this.preview = true;
        this.skyDirty = true;
        if (this.firstFrameBytes === null) this.firstFrameBytes = this.wire || this.received;
        this.dispatchEvent({ type: "component", k: 0, components: 0, preview: true });
    }

    // Components to draw: those ready, or the preview before component 0.
    get drawn() { return this.components || (this.preview ? 1 : 0); }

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
            if (this.firstFrameBytes === null) this.firstFrameBytes = this.wire || this.received;   // bytes crossed
            this.dispatchEvent({ type: "component", k, components: this.components });
        }
    }

    progress() {
        this.dispatchEvent({ type: "progress", received: this.received, total: this.total, components: this.components });
    }
}

// Byte ranges of the pieces, relative to the file: header, tables span, R[k], L[k].
function layout(meta, entries, start) {
    if (meta.version >= 2) return v2Layout(meta, entries, start);
    const span = (name) => entries[name].data_offsets.map((o) => o + start);
    const tables = Object.keys(entries).filter((n) => n !== "L" && n !== "R");
    const lo = Math.min(...tables.map((n) => span(n)[0])), hi = Math.max(...tables.map((n) => span(n)[1]));
    const [l0, l1] = span("L"), [r0, r1] = span("R");
    const C1 = entries.L.shape[0];
    const piece = (a, b, k) => [a + ((b - a) / C1) * k, a + ((b - a) / C1) * (k + 1)];
    return { tables, lo, hi, L: (k) => piece(l0, l1, k), R: (k) => piece(r0, r1, k), C1,
             ranges: Object.fromEntries(tables.map((n) => [n, [span(n)]])) };
}

// The tables from the file's bytes: at(a, b) -> bytes a..b of the file (absolute offsets),
// checked (check.js; errors name `file`).
async function decodeTables(meta, entries, lay, at, file) {
    if (meta.version >= 2) return v2Tables(meta, (name) => at(...lay.ranges[name][0]), file);
    const t = tablesOf(entries, lay.tables, (name) => at(...lay.ranges[name][0]));
    checkTables(file, meta, t);
    return t;
}

// Component k from the bytes of L[k] and R[k] (coded in version 2), checked.
async function decodeComponent(meta, entries, k, lk, rk, tables, file) {
    if (meta.version >= 2) return v2Component(meta, k, lk, rk, tables.R_range, file);
    const r = typed(entries.R.dtype, rk);
    checkR16(file, r);
    return [typed(entries.L.dtype, lk), r];
}

// The checked header (check.js) of a file of `total` bytes (null: unknown) from its first
// bytes, or null while they hold less than the whole header.
function parseHeader(bytes, total, file) {
    return readHeader(bytes, total || null, file);
}

function tablesOf(entries, names, get) {
    const t = {};
    for (const name of names) {
        const e = entries[name];
        t[name] = typed(e.dtype, get(name, e));
        t[name].shape = e.shape;
    }
    return t;
}

// ---- fetching: retries with backoff, and the Cache API ---------------------------------------

export const RETRY = { attempts: 8, baseMs: 400, maxMs: 8000 };    // backoff 0.4, 0.8, ... 8 s

class HTTPError extends Error {
    constructor(url, status) {
        super(`${url}: HTTP ${status}`);
        this.permanent = status >= 400 && status < 500 && status !== 408 && status !== 429;
    }
}

async function fetchOk(url, init) {
    const r = await fetch(url, init);
    if (!r.ok) throw new HTTPError(url, r.status);
    return r;
}

const sleep = (ms) => new Promise((res) => setTimeout(res, ms));

// fn() until it succeeds: network errors, short reads and 5xx answers are retried with
// exponential backoff, reported to btf (a 'status' event each time, once it exists); 4xx
// answers and aborts are not retried.
async function withRetry(fn, getBTF, signal) {
    for (let attempt = 0; ; ++attempt) {
        try {
            const out = await fn();
            if (attempt > 0) getBTF()?.dispatchEvent({ type: "status", state: "resumed", attempt });
            return out;
        } catch (e) {
            if (e.permanent || e.name === "AbortError" || signal?.aborted || attempt + 1 >= RETRY.attempts) throw e;
            const delay = Math.min(RETRY.maxMs, RETRY.baseMs * 2 ** attempt);
            const btf = getBTF();
            if (btf) {
                btf.reconnects++;
                btf.dispatchEvent({ type: "status", state: "reconnecting", attempt: attempt + 1, delay,
                                    error: String(e.message || e) });
            }
            await sleep(delay);
        }
    }
}

// fetch(url) with the loader's retries (backoff on network errors and 5xx): for the files a
// page needs besides the BTF (a material list, a model). onRetry(attempt, delay, error).
export async function fetchWithRetry(url, init = {}, onRetry = null) {
    const reporter = onRetry ? { reconnects: 0, dispatchEvent: (e) => e.state === "reconnecting" && onRetry(e.attempt, e.delay, e.error) }
                             : null;
    return withRetry(() => fetchOk(url, init), () => reporter, init.signal);
}

// Received pieces, kept across reloads in the Cache API under the file's identity (ETag or
// Last-Modified, and size), so a reload or a resume asks the network only for what is missing.
class PieceCache {
    static async open(url, response, size) {
        const id = response.headers.get("ETag") || response.headers.get("Last-Modified") || "";
        let cache = null;                          // only for http(s): not blob: or file: URLs
        try {
            cache = globalThis.caches && /^https?:/.test(url) ? await caches.open("mi-btf-pieces-v1") : null;
        } catch { cache = null; }
        return new PieceCache(cache, url, `${encodeURIComponent(id)}-${size}`);
    }

    constructor(cache, url, id) { this.cache = cache; this.url = url; this.id = id; }

    key(a, b) { return `${this.url}?mi-btf-piece=${a}-${b}&id=${this.id}`; }

    async get(a, b) {
        if (!this.cache) return null;
        const r = await this.cache.match(this.key(a, b));
        if (!r) return null;
        const got = new Uint8Array(await r.arrayBuffer());
        return got.byteLength === b - a ? got : null;
    }

    async put(a, b, bytes) {
        if (this.cache) await this.cache.put(this.key(a, b), new Response(bytes.slice())).catch(() => {});
    }
}

// Range transport: header, tables, then R[k] and L[k] for every k (two requests at a time),
// each piece from the cache when it is there, else fetched (and retried) and cached.
async function viaRange(url, first, total, btfReady, signal, file = url) {
    let buf = new Uint8Array(await first.arrayBuffer());
    const firstBytes = buf.byteLength;
    const cache = await PieceCache.open(url, first, total);
    let head = parseHeader(buf, total, file);
    let extra = 0;
    if (!head) {                                    // a header longer than the first answer
        const n = Number(new DataView(buf.buffer, 0, 8).getBigUint64(0, true));
        buf = await withRetry(async () => {
            const r = await fetchOk(url, { headers: { Range: `bytes=0-${8 + n - 1}` }, signal });
            return new Uint8Array(await r.arrayBuffer());
        }, () => null, signal);
        head = parseHeader(buf, total, file);
        extra = buf.byteLength;
    }
    const btf = await btfReady(head, total);
    btf.wire = firstBytes + extra;
    btf.received = head.start;                     // the header; the pieces add the rest of the file
    const lay = layout(head.meta, head.entries, head.start);
    const piece = async (a, b) => {
        let got = await cache.get(a, b);
        if (got) {
            btf.fromCache += got.byteLength;
        } else {
            got = await withRetry(async () => {
                // with the Cache API keeping the pieces, the HTTP cache need not keep a second copy
                const r = await fetchOk(url, { headers: { Range: `bytes=${a}-${b - 1}` }, signal,
                                               cache: cache.cache ? "no-store" : "default" });
                const bytes = new Uint8Array(await r.arrayBuffer());
                btf.wire += bytes.byteLength;
                if (r.status !== 206 || bytes.byteLength !== b - a) {
                    throw new Error(`${url}: asked for bytes ${a}-${b - 1}, got ${bytes.byteLength} (HTTP ${r.status})`);
                }
                return bytes;
            }, () => btf, signal);
            await cache.put(a, b, got);
        }
        btf.received += got.byteLength;
        btf.progress();
        return got;
    };
    const tb = await piece(lay.lo, lay.hi);
    const tables = await decodeTables(head.meta, head.entries, lay, (a, b) => tb.subarray(a - lay.lo, b - lay.lo), file);
    btf.setTables(tables);
    btf.progress();
    for (let k = 0; k < lay.C1; ++k) {
        const [[ra, rb], [la, lb]] = [lay.R(k), lay.L(k)];
        const [rk, lk] = await Promise.all([piece(ra, rb), piece(la, lb)]);
        btf.setComponent(k, ...(await decodeComponent(head.meta, head.entries, k, lk, rk, tables, file)));
        btf.progress();
    }
    return btf;
}

// Streaming GET: the body in file order; each piece handed over once complete. After a drop
// the GET starts again (a host without Range cannot resume mid-file); components already
// handed over are skipped, not uploaded twice.
async function viaStream(url, response, total, btfReady, signal, file = url) {
    let btf = null, head = null, lay = null, tablesDone = false, next = 0, tables = null;
    const once = async (resp) => {
        const reader = resp.body.getReader();
        let buf = new Uint8Array(total || 1 << 20), n = 0;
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
                if (btf) btf.wire += value.byteLength;
            }
            if (!head && n >= 8) {
                head = parseHeader(buf.subarray(0, n), total, file);
                if (head) {
                    btf = await btfReady(head, total);
                    btf.wire = n;
                    lay = layout(head.meta, head.entries, head.start);
                }
            }
            if (btf) {
                btf.received = Math.max(btf.received, n);
                if (!tablesDone && n >= lay.hi) {
                    tables = await decodeTables(head.meta, head.entries, lay, (a, b) => buf.subarray(a, b), file);
                    btf.setTables(tables);
                    tablesDone = true;
                }
                while (tablesDone && next < lay.C1 && n >= Math.max(lay.R(next)[1], lay.L(next)[1])) {
                    const [la, lb] = lay.L(next), [ra, rb] = lay.R(next);
                    btf.setComponent(next, ...(await decodeComponent(head.meta, head.entries, next, buf.subarray(la, lb),
                                                                     buf.subarray(ra, rb), tables, file)));
                    next++;
                }
                btf.progress();
            }
            if (done) break;
        }
        if (!btf || next < lay.C1) throw new Error(`${url}: the file ended after ${n} bytes`);
    };
    let first = true;
    await withRetry(async () => {
        const resp = first ? response : await fetchOk(url, { signal });
        first = false;
        await once(resp);
    }, () => btf, signal);
    return btf;
}

// WebSocket transport (docs/streaming.md: the server of `mi-btf serve`): header, TABL, then
// LAYR k per component; after a drop it reconnects with backoff and asks for the components
// it lacks (from = components in hand, no tables).
async function viaWebSocket(url, material, btfReady, signal) {
    let btf = null, next = 0, tablesDone = false, tables = null;
    const once = () => new Promise((resolve, reject) => {
        const ws = new WebSocket(url);
        ws.binaryType = "arraybuffer";
        let header = null, finished = false;
        signal?.addEventListener("abort", () => ws.close());
        ws.onopen = () => ws.send(JSON.stringify({ op: "open", material, from: next, tables: !tablesDone }));
        ws.onerror = () => {};
        let chain = Promise.resolve();            // one message after another (btfReady awaits)
        ws.onmessage = (ev) => { chain = chain.then(() => handle(ev)); };
        // The close waits for the messages before it: the retry asks from the components in
        // hand only once every piece this connection delivered is handled, so no piece is asked
        // for twice and no two connections decode at once.
        ws.onclose = () => {
            chain = chain.then(() => { if (!finished) reject(new Error(`${url}: the stream closed after ${next} components`)); });
        };
        const handle = async (ev) => {
            if (finished) return;
            try {
                if (typeof ev.data === "string") {
                    const msg = JSON.parse(ev.data);
                    if (msg.op === "header") {
                        header = msg;
                        if (!btf) {             // received counts the file's bytes: its header, then the pieces
                            btf = await btfReady({ meta: msg.meta, entries: msg.tensors }, msg.file_bytes);
                            btf.reconnects += early.reconnects;
                            btf.received = msg.file_bytes - msg.tables_bytes - msg.layer_bytes.reduce((a, b) => a + b, 0);
                        }
                        btf.wire += ev.data.length;
                    } else if (msg.op === "done") {
                        finished = true;
                        ws.close();
                        resolve();
                    } else if (msg.op === "error") {
                        finished = true;
                        const e = new Error(`${url}: ${msg.message}`);
                        e.permanent = true;
                        reject(e);
                    }
                    return;
                }
                const data = new Uint8Array(ev.data);
                const tag = new TextDecoder().decode(data.subarray(0, 4));
                const k = new DataView(ev.data).getUint32(4, true);
                btf.wire += data.byteLength;
                if (tag === "TABL" && !tablesDone) {
                    btf.received += data.byteLength - 8;   // the file's bytes: each piece once
                    const names = Object.keys(header.tensors).filter((n) => n !== "L" && n !== "R");
                    const at = (e) => data.subarray(8 + e.offset, 8 + e.offset + e.bytes);
                    tables = header.meta.version >= 2 ? await v2Tables(header.meta, (name) => at(header.tensors[name]), url)
                                                      : tablesOf(header.tensors, names, (_, e) => at(e));
                    btf.setTables(tables);
                    tablesDone = true;
                } else if (tag === "LAYR" && k === next) {
                    btf.received += data.byteLength - 8;
                    const lb = header.L_bytes[k];
                    btf.setComponent(k, ...(await decodeComponent(header.meta, header.tensors, k, data.subarray(8, 8 + lb),
                                                                  data.subarray(8 + lb), tables, url)));
                    next++;
                }
                btf.progress();
            } catch (e) { finished = true; reject(e); ws.close(); }
        };
    });
    // A drop before the header was handled (messages are handled in order, after the shaders
    // load) still counts: `early` holds those retries until the BTF exists.
    const early = { reconnects: 0, dispatchEvent: () => {} };
    await withRetry(once, () => btf || early, signal);
    return btf;
}

export async function loadBTF(url, { onProgress = null, onStatus = null, signal = null, material = null, name = null } = {}) {
    url = new URL(url, location.href).href;
    const file = name || url;           // what a format error names
    const shaderBase = new URL(".", import.meta.url).href;
    const shaders = Promise.all(SHADERS.map((s) => loadGLSL(shaderBase + s)));
    let resolveFirst, rejectFirst;
    const first = new Promise((res, rej) => { resolveFirst = res; rejectFirst = rej; });
    let btf = null, transport = null;
    const btfReady = async (head, total) => {
        const [vert, frag, sky] = await shaders;
        btf = new BTF(head.meta, head.entries, { vert, frag, sky });
        btf.total = total || 0;
        btf.url = url;
        btf.transport = transport;
        if (onProgress) btf.addEventListener("progress", onProgress);
        if (onStatus) btf.addEventListener("status", onStatus);
        btf.addEventListener("component", () => resolveFirst(btf));
        return btf;
    };
    const done = (async () => {
        if (/^wss?:/.test(url)) {
            transport = "websocket";
            btf = await viaWebSocket(url, material, btfReady, signal);
            btf.dispatchEvent({ type: "done" });
            return btf;
        }
        const r = await withRetry(() => fetchOk(url, { headers: { Range: `bytes=0-${PROBE - 1}` }, signal }), () => null,
                                  signal);
        const size = r.status === 206 ? Number((r.headers.get("Content-Range") || "").split("/")[1])
                                      : Number(r.headers.get("Content-Length"));
        transport = r.status === 206 ? "range" : "stream";
        btf = r.status === 206 ? await viaRange(url, r, size, btfReady, signal, file)
                               : await viaStream(url, r, size, btfReady, signal, file);
        btf.dispatchEvent({ type: "done" });
        return btf;
    })();
    done.catch((e) => { rejectFirst(e); if (btf) btf.dispatchEvent({ type: "error", error: e }); });
    const b = await first;
    b.done = done;
    return b;
}
