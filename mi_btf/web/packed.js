// Packed BTF data in the browser: the stream client and the one-piece file reader
// produce the same pieces: the tables (every tensor but L and R) and, per component k,
// L[k] of every subset with R[k]. Version 1 pieces are the file's bytes (R as float16
// bits); version 2 pieces are zlib streams (docs/format.md §3.8), inflated here with the
// browser's DecompressionStream, their bytes put back from byte planes, R dequantized to
// float32 (uploaded into a half-float texture, as the other decoders round it).

// safetensors dtype names (F16 stays as raw bits, uploaded as HALF_FLOAT)
import { BTFFormatError, checkR, checkR16, checkTables, expected, readHeader, v2Names } from "./check.js";
import { inverseLayer } from "./wavelet.js";

const TYPES = { U8: Uint8Array, U16: Uint16Array, U32: Uint32Array, I32: Int32Array, F16: Uint16Array, F32: Float32Array };
const SIZE = { U8: 1, U16: 2, U32: 4, I32: 4, F16: 2, F32: 4 };

function typed(dtype, buffer, offset, bytes) {
    const T = TYPES[dtype];
    if (!T) throw new Error(`unsupported dtype ${dtype}`);
    return new T(buffer.slice(offset, offset + bytes));          // copy: aligned
}

// One zlib stream (RFC 1950) -> its `expected` bytes; a stream that inflates to more (read
// chunk by chunk, so a hostile file cannot make it allocate more) or fewer, or does not
// inflate, is a BTFFormatError of `file` naming `what` (the tensor and stream).
export async function inflate(bytes, expected, file = "packed file", what = "a stream") {
    const out = new Uint8Array(expected);
    let n = 0;
    try {
        const reader = new Blob([bytes]).stream().pipeThrough(new DecompressionStream("deflate")).getReader();
        for (;;) {
            const { done, value } = await reader.read();
            if (done) break;
            if (n + value.byteLength > expected) {
                reader.cancel().catch(() => {});
                throw new BTFFormatError(file, `${what} inflates to more than the ${expected} bytes of its tensor`);
            }
            out.set(value, n);
            n += value.byteLength;
        }
    } catch (e) {
        if (e instanceof BTFFormatError) throw e;
        throw new BTFFormatError(file, `${what} does not inflate (${e.message})`);
    }
    if (n !== expected) throw new BTFFormatError(file, `${what} inflates to ${n} bytes, its tensor has ${expected}`);
    // RFC 1950 ends a stream with the Adler-32 of its bytes; a stream followed by other bytes
    // (which some DecompressionStreams pass over) does not end with it
    const b = bytes.byteLength, tail = b >= 4 ? ((bytes[b - 4] << 24) | (bytes[b - 3] << 16) | (bytes[b - 2] << 8) | bytes[b - 1]) >>> 0 : -1;
    if (tail !== adler32(out)) throw new BTFFormatError(file, `${what} holds bytes after its end`);
    return out;
}

// Adler-32 (RFC 1950) of bytes.
function adler32(bytes) {
    let a = 1, b = 0;
    for (let i = 0; i < bytes.length;) {
        for (const end = Math.min(bytes.length, i + 5552); i < end; ++i) { a += bytes[i]; b += a; }
        a %= 65521;
        b %= 65521;
    }
    return ((b << 16) | a) >>> 0;
}

// Await every promise; reject with the first rejection in their order (not the first in time),
// so that a file with several faults is named by the one a sequential reader meets first.
export async function inOrder(promises) {
    const done = await Promise.allSettled(promises);
    const bad = done.find((d) => d.status === "rejected");
    if (bad) throw bad.reason;
    return done.map((d) => d.value);
}

// Byte planes (every value's byte 0, then byte 1, ...) -> a typed array of dtype.
export function unshuffle(planes, dtype) {
    const size = SIZE[dtype], n = planes.byteLength / size, out = new Uint8Array(planes.byteLength);
    if (size === 1) out.set(planes);
    else for (let b = 0; b < size; ++b) for (let i = 0; i < n; ++i) out[i * size + b] = planes[b * n + i];
    return new TYPES[dtype](out.buffer);
}

// Version 2: logical dtype and shape of every tensor but the layers, from the metadata
// (check.js's table of them), in the file's order; parallax_height where the file lists it
// (format.md 3.9).
export function v2Tensors(meta) {
    const t = expected(null, meta);
    return Object.fromEntries(v2Names(meta.coding.chunks).filter((k) => k !== "layers").map((k) => [k, t[k]]));
}

// Version 2 byte ranges relative to `start` (the byte after the header): every table's
// stream, and per component k the streams of L[k] and R[k] (in file order: L[0], R[0], L[1], ...).
export function v2Layout(meta, entries, start) {
    const chunks = meta.coding.chunks, ranges = {};
    for (const [name, e] of Object.entries(entries)) {
        let a = e.data_offsets[0] + start;
        ranges[name] = chunks[name].map((n) => [a, (a += n)]);
    }
    const tables = Object.keys(v2Tensors(meta));
    return { tables, ranges, lo: Math.min(...tables.map((n) => ranges[n][0][0])),
             hi: Math.max(...tables.map((n) => ranges[n][0][1])),
             L: (k) => ranges.layers[2 * k], R: (k) => ranges.layers[2 * k + 1], C1: meta.components + 1 };
}

// Version 2 tables from their streams: get(name) -> the coded bytes; checked (check.js).
export async function v2Tables(meta, get, file = "packed file") {
    const out = {}, tensors = v2Tensors(meta);
    await inOrder(Object.entries(tensors).map(async ([name, [dtype, shape]]) => {
        const bytes = shape.reduce((a, b) => a * b, 1) * SIZE[dtype];
        out[name] = unshuffle(await inflate(get(name), bytes, file, `tensor '${name}' stream 0`), dtype);
        out[name].shape = shape;
    }));
    checkTables(file, meta, out);
    return out;
}

// Version 2 component k from its two streams: [L[k] (S·H·W, the file's dtype; stored plain or,
// where coding.wavelet[k] > 0, as zigzagged 5/3 coefficients one size wider), R[k] (V·Lt·3
// float32: R = offset + scale · q / 255 with R_range[k, v], docs/format.md §3.8)].
export async function v2Component(meta, k, lBytes, rBytes, rRange, file = "packed file") {
    const V = meta.views, per = meta.lights * 3, r = new Float32Array(V * per);
    const levels = (meta.coding.wavelet || [])[k] || 0, plain = meta.bits === 8 ? "U8" : "U16";
    const stored = levels ? (meta.bits === 8 ? "U16" : "U32") : plain;
    const texels = meta.subsets * meta.height * meta.width;
    const [lq, rq] = await inOrder([inflate(lBytes, texels * SIZE[stored], file, `tensor 'layers' stream ${2 * k}`),
                                    inflate(rBytes, V * per, file, `tensor 'layers' stream ${2 * k + 1}`)]);
    for (let v = 0; v < V; ++v) {
        const off = rRange[2 * (k * V + v)], scale = rRange[2 * (k * V + v) + 1];
        for (let i = 0; i < per; ++i) r[v * per + i] = Math.fround(off + Math.fround(scale * Math.fround(rq[v * per + i] / 255)));
    }
    checkR(file, r);
    const l = unshuffle(lq, stored);
    if (!levels) return [l, r];
    try {
        return [inverseLayer(l, meta.subsets, meta.height, meta.width, levels, meta.bits, TYPES[plain]), r];
    } catch (e) {
        throw new BTFFormatError(file, `layer ${k}: ${e.message}`);
    }
}

// Parse and check a whole .btfz (safetensors) file (check.js; `file` names it in errors): the
// same layout the stream sends in pieces. Resolves to { meta, tensors, layers: [[L[k], R[k]], ...], Ldtype }.
export async function parsePacked(buffer, file = "packed file") {
    const head = readHeader(new Uint8Array(buffer), buffer.byteLength, file);
    const { meta, entries: header, start } = head;
    if (meta.version >= 2) {
        const lay = v2Layout(meta, header, start);
        const bytes = ([a, b]) => new Uint8Array(buffer, a, b - a);
        const tensors = await v2Tables(meta, (name) => bytes(lay.ranges[name][0]), file);
        const layers = await inOrder(Array.from({ length: lay.C1 }, (_, k) =>
            v2Component(meta, k, bytes(lay.L(k)), bytes(lay.R(k)), tensors.R_range, file)));
        return { meta, tensors, layers, Ldtype: meta.bits === 8 ? "U8" : "U16" };
    }
    const tensors = {};
    let L = null;
    for (const [name, t] of Object.entries(header)) {
        const [b, e] = t.data_offsets;
        const arr = typed(t.dtype, buffer, start + b, e - b);
        arr.shape = t.shape;
        if (name === "L") L = arr; else tensors[name] = arr;
    }
    checkTables(file, meta, tensors);
    checkR16(file, tensors.R);
    const c1 = L.shape[0], per = L.length / c1, R = tensors.R, rper = R.length / c1;
    const layers = [];
    for (let k = 0; k < c1; k++) layers.push([L.subarray(k * per, (k + 1) * per), R.subarray(k * rper, (k + 1) * rper)]);
    return { meta, tensors, layers, Lshape: L.shape, Ldtype: header.L.dtype };
}

// The WebSocket stream client (protocol: docs/streaming.md).
export class BTFStream {
    constructor(url) {
        this.url = url;
        this.ws = null;
        this.handlers = {};
        this.received = 0;
    }
    on(event, fn) { this.handlers[event] = fn; return this; }
    emit(event, ...args) { if (this.handlers[event]) this.handlers[event](...args); }

    connect() {
        return new Promise((resolve, reject) => {
            const ws = new WebSocket(this.url);
            ws.binaryType = "arraybuffer";
            ws.onopen = () => resolve(this);
            ws.onerror = (e) => reject(new Error("WebSocket error"));
            ws.onclose = () => this.emit("close");
            ws.onmessage = (ev) => this._message(ev.data);
            this.ws = ws;
        });
    }

    // Ask for components from..to of a material (from = 0 also sends the tables).
    open(material, from = 0, to = null, tables = null) {
        const req = { op: "open", material, from };
        if (to !== null) req.to = to;
        if (tables !== null) req.tables = tables;
        return new Promise((resolve, reject) => {
            this._done = resolve;
            this._fail = reject;
            this.ws.send(JSON.stringify(req));
        });
    }

    _message(data) {
        this._chain = (this._chain || Promise.resolve()).then(() => this._handle(data))
            .catch((e) => this.emit("error", { message: String(e.message || e) }));
    }

    async _handle(data) {
        if (typeof data === "string") {
            const msg = JSON.parse(data);
            if (msg.op === "header") { this.header = msg; this.emit("header", msg); }
            else if (msg.op === "done") { this.emit("done", msg); if (this._done) this._done(msg); }
            else if (msg.op === "error") { this.emit("error", msg); if (this._fail) this._fail(new Error(msg.message)); }
            return;
        }
        const tag = new TextDecoder().decode(new Uint8Array(data, 0, 4));
        const index = new DataView(data).getUint32(4, true);
        this.received += data.byteLength - 8;
        const h = this.header, meta = h.meta;
        if (tag === "TABL") {
            const tensors = {};
            if (meta.version >= 2) {
                Object.assign(tensors, await v2Tables(meta, (name) => {
                    const t = h.tensors[name];
                    return new Uint8Array(data, 8 + t.offset, t.bytes);
                }));
            } else {
                for (const [name, t] of Object.entries(h.tensors)) {
                    if (name === "L" || name === "R") continue;
                    const arr = typed(t.dtype, data, 8 + t.offset, t.bytes);
                    arr.shape = t.shape;
                    tensors[name] = arr;
                }
            }
            this.tables = tensors;
            this.emit("tables", tensors);
        } else if (tag === "LAYR") {              // L[k] of every subset, then R[k]
            const lb = h.L_bytes[index];
            if (meta.version >= 2) {
                const [l, r] = await v2Component(meta, index, new Uint8Array(data, 8, lb),
                                                 new Uint8Array(data, 8 + lb), this.tables.R_range);
                this.emit("layer", index, l, r);
            } else {
                this.emit("layer", index, typed(h.tensors.L.dtype, data, 8, lb),
                          typed(h.tensors.R.dtype, data, 8 + lb, data.byteLength - 8 - lb));
            }
        }
    }
}

// The decoder's parallax inputs (docs/format.md 3.9) from the tables: the height map (W x H,
// or 1 x 1 zero without one) and t(v) = (x, y W / H) / max(z, Z_FLOOR) of each measured view (V x 2).
const Z_FLOOR = 0.01;             // docs/format.md 3.9: t grows as tan(theta) up to z = 0.01

export function parallaxTables(meta, t) {
    const V = meta.views, d = t.view_dirs, W = meta.width, H = meta.height;
    const viewT = new Float32Array(2 * V);
    for (let v = 0; v < V; ++v) {
        const z = Math.max(d[3 * v + 2], Z_FLOOR);
        viewT[2 * v] = d[3 * v] / z;
        viewT[2 * v + 1] = d[3 * v + 1] * W / H / z;
    }
    const on = !!t.parallax_height;
    return { on, height: on ? t.parallax_height : new Float32Array(1), width: on ? W : 1, heightRows: on ? H : 1, viewT };
}
