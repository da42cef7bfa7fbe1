// Packed BTF data in the browser: the stream client and the one-piece file reader
// produce the same pieces: the tables (every tensor but L and R) and, per component k,
// L[k] of every subset with R[k] (both contiguous in the component-major file).

// safetensors dtype names (F16 stays as raw bits, uploaded as HALF_FLOAT)
const TYPES = { U8: Uint8Array, U16: Uint16Array, I32: Int32Array, F16: Uint16Array, F32: Float32Array };

function typed(dtype, buffer, offset, bytes) {
    const T = TYPES[dtype];
    if (!T) throw new Error(`unsupported dtype ${dtype}`);
    return new T(buffer.slice(offset, offset + bytes));          // copy: aligned
}

// Parse a whole .btfz (safetensors) file: the same layout the stream sends in pieces.
export function parsePacked(buffer) {
    const view = new DataView(buffer);
    const n = Number(view.getBigUint64(0, true));
    if (n > buffer.byteLength - 8) throw new Error("truncated packed file");
    const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buffer, 8, n)));
    const meta = JSON.parse(header.__metadata__.mi_btf);
    const start = 8 + n;
    const tensors = {};
    let L = null;
    for (const [name, t] of Object.entries(header)) {
        if (name === "__metadata__") continue;
        const [b, e] = t.data_offsets;
        const arr = typed(t.dtype, buffer, start + b, e - b);
        arr.shape = t.shape;
        if (name === "L") L = arr; else tensors[name] = arr;
    }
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
        if (tag === "TABL") {
            const tensors = {};
            for (const [name, t] of Object.entries(this.header.tensors)) {
                if (name === "L") continue;
                const arr = typed(t.dtype, data, 8 + t.offset, t.bytes);
                arr.shape = t.shape;
                tensors[name] = arr;
            }
            this.emit("tables", tensors);
        } else if (tag === "LAYR") {              // L[k] of every subset, then R[k]
            const h = this.header, lb = h.L_layer_bytes;
            this.emit("layer", index, typed(h.tensors.L.dtype, data, 8, lb),
                      typed(h.tensors.R.dtype, data, 8 + lb, data.byteLength - 8 - lb));
        }
    }
}
