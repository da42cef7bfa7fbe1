// What a reader rejects in a packed BTF (docs/format.md §3.3, §3.8, §3.9; the browser's half of
// mi_btf/packed.py's read_header, check_meta and read_packed): every check of the header
// and the metadata before a byte is allocated from them, the tensors' extents and streams
// against the file, and the tables' values once they are decoded. A bad file gets one
// BTFFormatError naming the file and the field.
//
// JSON gives JavaScript no integer type. Where JSON.parse shows a number's source text
// (browsers since 2023), a number written as 8.0 is not an integer here either, as in the
// Python reader; elsewhere (Node 20) it reads as the integer 8.

export class BTFFormatError extends Error {
    constructor(file, what) {
        super(`${file}: ${what}`);
        this.name = "BTFFormatError";
        this.file = String(file);
        this.permanent = true;          // not retried: the same bytes give the same answer
    }
}

export const VERSIONS = [1, 2];
export const MAX_HEADER = 16 << 20;        // bytes of JSON header a reader accepts
export const MAX_JSON_DEPTH = 32;          // nesting of arrays and objects
export const MAX_INFLATE = 1032;           // deflate expands at most 1032-fold
export const MAX_HEIGHT = 1.0;             // tile widths: the largest |height| (§3.9)
export const R_BITS = 8;
const MAX_LEVELS = 8;                      // mi_btf/wavelet.js
const SIZE = { U8: 1, U16: 2, I32: 4, F16: 2, F32: 4 };
const TABLES = ["planes", "index", "adj", "grid"];
export const V2_ORDER = ["L_range", "R_range", "view_subset", "view_dirs", "light_dirs",
    ...["view", "light"].flatMap((p) => TABLES.map((t) => `${p}_${t}`)), "parallax_height", "preview", "layers"];
const V2_OPTIONAL = ["parallax_height"];

const fail = (file, what) => { throw new BTFFormatError(file, what); };
// An integral number written with a fraction or an exponent (8.0, 1e3): a number, not an integer.
class WrittenAsFloat {
    constructor(value, source) { this.value = value; this.source = source; }
    valueOf() { return this.value; }
}
const isInt = (v) => typeof v === "number" && Number.isInteger(v);
const isNum = (v) => typeof v === "number" || v instanceof WrittenAsFloat;
const isObj = (v) => typeof v === "object" && v !== null && !Array.isArray(v) && !(v instanceof WrittenAsFloat);
const has = (o, k) => Object.prototype.hasOwnProperty.call(o, k);
const prod = (shape) => shape.reduce((a, b) => a * b, 1);

// A value as the Python reader's messages show it (strings in single quotes), cut at 60 characters.
export function short(v) {
    const text = v === undefined ? "missing" : typeof v === "string" ? `'${v}'` : v instanceof WrittenAsFloat ? v.source
        : JSON.stringify(v).replace(/"((?:[^"\\]|\\.)*)"/g, "'$1'").replace(/,/g, ", ");
    return text.length <= 60 ? text : text.slice(0, 57) + "...";
}

// Deepest nesting of arrays and objects in JSON text, outside strings (before parsing).
function jsonDepth(text) {
    let depth = 0, most = 0, inside = false;
    for (let i = 0; i < text.length; ++i) {
        const c = text.charCodeAt(i);
        if (inside) {
            if (c === 0x5c) ++i;
            else if (c === 0x22) inside = false;
        } else if (c === 0x22) inside = true;
        else if (c === 0x5b || c === 0x7b) most = Math.max(most, ++depth);
        else if (c === 0x5d || c === 0x7d) --depth;
    }
    return most;
}

const LONE_SURROGATE = /[\uD800-\uDBFF](?![\uDC00-\uDFFF])|(?<![\uD800-\uDBFF])[\uDC00-\uDFFF]/;

// JSON text (a string) -> value, or a BTFFormatError naming `what`.
export function parseJSON(text, file, what) {
    if (text.charCodeAt(0) === 0xfeff) fail(file, `${what} starts with a byte-order mark; it must be plain UTF-8`);
    if (LONE_SURROGATE.test(text)) fail(file, `${what} is not UTF-8 (a lone surrogate)`);
    if (jsonDepth(text) > MAX_JSON_DEPTH) fail(file, `${what} nests deeper than ${MAX_JSON_DEPTH} levels`);
    try {
        return JSON.parse(text, (k, v, context) => {
            if (typeof v !== "number") return v;
            if (!Number.isFinite(v)) throw new SyntaxError("a number overflows float64");
            const src = context?.source;
            return typeof src === "string" && /[.eE]/.test(src) && Number.isInteger(v) ? new WrittenAsFloat(v, src) : v;
        });
    } catch (e) {
        fail(file, `${what} is not valid JSON (${e.message})`);
    }
}

// ---- metadata (§3.3, §3.8) ---------------------------------------------------------------

const STR = [(v) => typeof v === "string", "a string"];
const NAT = [(v) => isInt(v) && v >= 0 && v < 2 ** 31, "an integer >= 0"];
const INT = [(v) => isInt(v) && Math.abs(v) < 2 ** 63, "an integer"];
const NUM = [isNum, "a number"];
const COUNT = [(v) => isInt(v) && v >= 0 && v < 2 ** 53, "an integer in 0 .. 2^53"];
const NUM_OR_NULL = [(v) => v === null || isNum(v), "a number or null"];
const OBJECT_FIELDS = {
    sampling: [{}, { views: STR, lights: STR }],
    interpolation: [{ method: STR, grid: STR, grid_size: NAT, walk_steps: NAT, extension: STR }, {}],
    encoder: [{ method: [(v) => v === "randomized" || v === "exact", "'randomized' or 'exact'"],
                power_iters: NAT, oversample: NAT, seed: INT },
              { rate: [isObj, "an object"] }],
    source: [{}, null],                    // free form
};
const REPORT_ROW = { components: NAT, rmse: NUM, rel_rmse_pct: NUM, psnr_db: NUM_OR_NULL };
const REPORT = { rmse: NUM, rel_rmse_pct: NUM, psnr_db: NUM_OR_NULL, peak: NUM, values: COUNT,
                 ratio_float32: NUM, ratio_uint8: NUM };
const REPORT_OPTIONAL = { encode_seconds: NUM };
const REPORT_BYTES = ["L", "R", "tables", "payload"];
const SIZES = [(v) => Array.isArray(v) && v.length >= 1 && v.length <= 8194 && v.every((x) => isInt(x) && x >= 1 && x < 2 ** 40),
               "a list of 1 to 8194 stream sizes >= 1"];
const TRI = [(v) => isInt(v) && v >= 1 && v <= 2 ** 20, "an integer in 1 .. 2^20"];
const RATE = {
    step: NUM, lambda: NUM_OR_NULL, target_bytes: [(v) => v === null || isInt(v), "an integer or null"],
    target_psnr: NUM_OR_NULL, r_scale: NUM,
    subset_components: [(v) => Array.isArray(v) && v.every((x) => isInt(x) && x >= 0), "a list of integers >= 0"],
    weighting: [(v) => v === "values" || v === "views", "'values' or 'views'"],
    cap: [(v) => isInt(v) && v >= 0 && v <= 4096, "an integer in 0 .. 4096"],
    target_snr: NUM_OR_NULL, snr_db: NUM_OR_NULL, noise: [(v) => isNum(v) && v >= 0, "a number >= 0"],
};

// `value` must be an object with the `required` members and (unless `optional` is null: free
// form) no others, each passing its check.
function checkObject(file, key, value, required, optional) {
    if (!isObj(value)) fail(file, `metadata field '${key}' is ${short(value)}; expected an object`);
    for (const m of Object.keys(required)) if (!has(value, m)) fail(file, `metadata field '${key}.${m}' is missing`);
    if (optional !== null) {
        const known = { ...required, ...optional };
        for (const [m, v] of Object.entries(value)) {
            if (!has(known, m)) fail(file, `metadata field '${key}' has an unknown member ${short(m)}`);
            const [ok, what] = known[m];
            if (!ok(v)) fail(file, `metadata field '${key}.${m}' is ${short(v)}; expected ${what}`);
        }
    }
    return value;
}

function intField(file, meta, key, lo, hi) {
    const v = meta[key];
    if (!isInt(v) || v < lo || v > hi) fail(file, `metadata field '${key}' is ${short(v)}; expected an integer in [${lo}, ${hi}]`);
    return v;
}

// The names of the version-2 tensors of a file whose optional tensors in `present` are there.
export function v2Names(present) {
    return V2_ORDER.filter((k) => !V2_OPTIONAL.includes(k) || has(present, k));
}

// Type- and range-check every metadata field; returns meta.
export function checkMeta(file, meta) {
    for (const [key, want] of [["format", "mi-btf"], ["convention", "brdf_cos_light"], ["colour_space", "linear_srgb"]])
        if (meta[key] !== want) fail(file, `metadata field '${key}' is ${short(meta[key])}, expected '${want}'`);
    if (!isInt(meta.version) || !VERSIONS.includes(meta.version))
        fail(file, `metadata field 'version' is ${short(meta.version)}; this reader reads versions ${VERSIONS.join(", ")}`);
    if (meta.bits !== 8 && meta.bits !== 16) fail(file, `metadata field 'bits' is ${short(meta.bits)}, expected the integer 8 or 16`);
    if (meta.quantization !== "layer" && meta.quantization !== "seed")
        fail(file, `metadata field 'quantization' is ${short(meta.quantization)}, expected 'layer' or 'seed'`);
    intField(file, meta, "height", 1, 1 << 15);
    intField(file, meta, "width", 1, 1 << 15);
    const v = intField(file, meta, "views", 3, 1 << 16);
    intField(file, meta, "lights", 3, 1 << 16);
    const c = intField(file, meta, "components", 0, 4096);
    intField(file, meta, "subsets", 1, v);
    intField(file, meta, "subset_size", 1, v);
    for (const [key, [required, optional]] of Object.entries(OBJECT_FIELDS))
        if (has(meta, key) || Object.keys(required).length) checkObject(file, key, meta[key], required, optional);
    if (has(meta, "error_report")) {
        const rep = checkObject(file, "error_report", meta.error_report,
                                { ...REPORT, prefix: [Array.isArray, "a list"], bytes: [isObj, "an object"] }, REPORT_OPTIONAL);
        if (rep.prefix.length !== c + 1) fail(file, `metadata field 'error_report.prefix' has ${rep.prefix.length} rows, expected ${c + 1}`);
        rep.prefix.forEach((row, k) => {
            checkObject(file, `error_report.prefix[${k}]`, row, REPORT_ROW, {});
            if (row.components !== k) fail(file, `metadata field 'error_report.prefix[${k}].components' is ${row.components}`);
        });
        checkObject(file, "error_report.bytes", rep.bytes, Object.fromEntries(REPORT_BYTES.map((b) => [b, COUNT])), {});
    }
    if (meta.version >= 2) checkV2(file, meta, c);
    else if (has(meta.encoder, "rate")) fail(file, "metadata field 'encoder.rate' is a version 2 field, in a version 1 file");
    return meta;
}

function checkV2(file, meta, c) {
    if (meta.r_bits !== R_BITS) fail(file, `metadata field 'r_bits' is ${short(meta.r_bits)}, expected the integer ${R_BITS}`);
    if (![1, 2, 4, 8, 16, 32, 64].includes(meta.preview_factor))
        fail(file, `metadata field 'preview_factor' is ${short(meta.preview_factor)}, expected a power of two 1 .. 64`);
    checkObject(file, "triangles", meta.triangles, { view: TRI, light: TRI }, {});
    const coding = checkObject(file, "coding", meta.coding,
        { codec: [(v) => v === "deflate", "'deflate'"], chunks: [isObj, "an object"] },
        { wavelet: [(v) => Array.isArray(v) && v.length === c + 1 && v.every((x) => isInt(x) && x >= 0 && x <= MAX_LEVELS),
                    `a list of ${c + 1} integers 0 .. ${MAX_LEVELS}`] });
    const chunks = coding.chunks;
    for (const key of v2Names(chunks)) if (!has(chunks, key)) fail(file, `metadata field 'coding.chunks.${key}' is missing`);
    for (const [key, sizes] of Object.entries(chunks)) {
        if (!V2_ORDER.includes(key)) fail(file, `metadata field 'coding.chunks' names an unknown tensor ${short(key)}`);
        if (!SIZES[0](sizes)) fail(file, `metadata field 'coding.chunks.${key}' is ${short(sizes)}; expected ${SIZES[1]}`);
        const want = key === "layers" ? 2 * (c + 1) : 1;
        if (sizes.length !== want) fail(file, `metadata field 'coding.chunks.${key}' has ${sizes.length} streams, expected ${want}`);
    }
    if (has(meta.encoder, "rate")) checkObject(file, "encoder.rate", meta.encoder.rate, {}, RATE);
    if (meta.interpolation.grid_size < 1 || meta.interpolation.grid_size > 4096)
        fail(file, `metadata field 'interpolation.grid_size' is ${meta.interpolation.grid_size}, expected 1 .. 4096`);
}

// ---- the header ------------------------------------------------------------------------------

// The safetensors header of a file of `size` bytes (null: not known yet, the extent checks are
// left out) from `bytes`, its first bytes: { meta, entries, start }, or null while `bytes`
// holds less than the whole header. Checks what read_header and check_meta check.
export function readHeader(bytes, size, file) {
    if (bytes.byteLength < 8) {
        if (size !== null && size < 8) fail(file, `truncated: ${size} bytes, not even a header length`);
        return null;
    }
    const n = Number(new DataView(bytes.buffer, bytes.byteOffset, 8).getBigUint64(0, true));
    if (n > MAX_HEADER || (size !== null && n > size - 8))
        fail(file, `header length ${n} exceeds the file (${size} bytes) or the limit ${MAX_HEADER}`);
    if (bytes.byteLength < 8 + n) return null;
    const raw = bytes.subarray(8, 8 + n);
    if (raw[0] !== 0x7b) fail(file, "header does not start with '{' (not a safetensors file, or not UTF-8)");
    let text;
    try { text = new TextDecoder("utf-8", { fatal: true, ignoreBOM: true }).decode(raw); }
    catch { fail(file, "header is not UTF-8"); }
    const header = parseJSON(text, file, "header");
    if (!isObj(header)) fail(file, "header is not a JSON object");
    const md = header.__metadata__;
    delete header.__metadata__;
    if (!isObj(md) || typeof md.mi_btf !== "string") fail(file, "no '__metadata__.mi_btf' entry: not a mi-btf packed file");
    if (!Object.values(md).every((v) => typeof v === "string")) fail(file, "'__metadata__' values must all be strings (safetensors)");
    const meta = parseJSON(md.mi_btf, file, "metadata 'mi_btf'");
    if (!isObj(meta)) fail(file, "metadata 'mi_btf' is not a JSON object");
    const start = 8 + n, data = size === null ? Infinity : size - start, spans = [];
    for (const [key, ent] of Object.entries(header)) {
        if (!isObj(ent) || Object.keys(ent).sort().join() !== "data_offsets,dtype,shape")
            fail(file, `tensor ${short(key)}: entry must have exactly dtype, shape and data_offsets`);
        const { dtype, shape, data_offsets: off } = ent;
        if (typeof dtype !== "string" || !has(SIZE, dtype)) fail(file, `tensor ${short(key)}: dtype ${short(dtype)} is not one of ${Object.keys(SIZE).sort()}`);
        if (!Array.isArray(shape) || shape.length < 1 || shape.length > 8 || !shape.every((s) => isInt(s) && s >= 0 && s < 2 ** 40))
            fail(file, `tensor ${short(key)}: shape ${short(shape)} is not a list of 1 to 8 sizes`);
        if (!Array.isArray(off) || off.length !== 2 || !off.every(isInt) || !(off[0] >= 0 && off[0] <= off[1] && off[1] <= data))
            fail(file, `tensor ${short(key)}: data_offsets ${short(off)} lie outside the ${data} data bytes of the file`);
        const need = prod(shape) * SIZE[dtype];
        if (off[1] - off[0] !== need) fail(file, `tensor ${short(key)}: shape ${short(shape)} of ${dtype} needs ${need} bytes, data_offsets give ${off[1] - off[0]}`);
        spans.push([off[0], off[1], key]);
    }
    spans.sort((a, b) => a[0] - b[0] || a[1] - b[1]);
    let end = 0;
    for (const [b, e, key] of spans) {
        if (b < end) fail(file, `tensor ${short(key)} overlaps the tensor before it (bytes ${b}..${e}, previous ends at ${end})`);
        if (b > end) fail(file, `gap of ${b - end} bytes before tensor ${short(key)} (safetensors tensors are contiguous)`);
        end = e;
    }
    if (size !== null && end !== data) fail(file, `${data - end} bytes after the last tensor`);
    checkMeta(file, meta);
    checkTensors(file, meta, header);
    return { meta: plain(meta), entries: header, start };
}

// `v` with every WrittenAsFloat (a valid number field) as its number.
function plain(v) {
    if (v instanceof WrittenAsFloat) return v.value;
    if (Array.isArray(v)) return v.map(plain);
    if (isObj(v)) return Object.fromEntries(Object.entries(v).map(([k, x]) => [k, plain(x)]));
    return v;
}

// The tensors the metadata calls for, as [dtype, shape] (version 2: their logical form,
// parallax_height whether or not the file has it; version 1: the tables' sizes from the
// header's entries, refused in `file`'s name where they are missing or out of range).
export function expected(file, meta, header = {}) {
    const { height: h, width: w, views: v, lights: lt, components: c, subsets: s } = meta;
    const ldt = meta.bits === 8 ? "U8" : "U16";
    const t = { L: [ldt, [c + 1, s, h, w]], L_range: ["F32", [c + 1, s, 2]], R: ["F16", [c + 1, v, lt, 3]],
                view_subset: ["I32", [v]], view_dirs: ["F32", [v, 3]], light_dirs: ["F32", [lt, 3]] };
    const tri = (pre, T, g) => Object.assign(t, { [`${pre}_planes`]: ["F32", [T, 3, 3]], [`${pre}_index`]: ["I32", [T, 3]],
                                                  [`${pre}_adj`]: ["I32", [T, 3]], [`${pre}_grid`]: ["I32", [g, g]] });
    if (meta.version >= 2) {
        const f = meta.preview_factor;
        Object.assign(t, { R: ["U8", [c + 1, v, lt, 3]], R_range: ["F32", [c + 1, v, 2]],
                           preview: [ldt, [s, Math.ceil(h / f), Math.ceil(w / f)]], parallax_height: ["F32", [h, w]] });
        for (const pre of ["view", "light"]) tri(pre, meta.triangles[pre], meta.interpolation.grid_size);
        return t;
    }
    for (const pre of ["view", "light"]) {
        const T = header[`${pre}_planes`]?.shape?.[0], g = header[`${pre}_grid`]?.shape?.[0];
        if (!isInt(T) || !isInt(g) || !(T >= 1 && T <= 2 ** 20 && g >= 1 && g <= 4096))
            fail(file, `tensors '${pre}_planes' / '${pre}_grid' missing or of bad shape`);
        tri(pre, T, g);
    }
    return t;
}

const sameShape = (a, b) => a.length === b.length && a.every((x, i) => x === b[i]);

// The tensors against the metadata (version 1) or their streams (version 2, before inflating).
function checkTensors(file, meta, header) {
    const expect = expected(file, meta, header);
    if (meta.version < 2) {
        for (const [key, [dt, shape]] of Object.entries(expect)) {
            const ent = header[key];
            if (!ent) fail(file, `tensor '${key}' is missing`);
            if (ent.dtype !== dt || !sameShape(ent.shape, shape))
                fail(file, `tensor '${key}' is ${ent.dtype}${short(ent.shape)}, expected ${dt}${short(shape)} from the metadata`);
        }
        const extra = Object.keys(header).filter((k) => !has(expect, k)).sort();
        if (extra.length) fail(file, `unknown tensors ${short(extra)}`);
        return;
    }
    const sizes = meta.coding.chunks, names = v2Names(sizes);
    const extra = Object.keys(header).filter((k) => !names.includes(k)).sort();
    if (extra.length) fail(file, extra.some((k) => !V2_ORDER.includes(k)) ? `unknown tensors ${short(extra)}`
                                                                          : `tensor ${short(extra[0])} is not in 'coding.chunks'`);
    for (const key of names) {
        const ent = header[key], total = sizes[key].reduce((a, b) => a + b, 0);
        if (!ent) fail(file, `tensor '${key}' is missing`);
        if (ent.dtype !== "U8" || !sameShape(ent.shape, [total]))
            fail(file, `tensor '${key}' is ${ent.dtype}${short(ent.shape)}, expected U8[${total}] (the sum of its streams in 'coding.chunks')`);
    }
    const want = streamBytes(meta);
    for (const key of names) want[key].forEach((bytes, i) => {          // nothing is allocated beyond this bound
        if (bytes > MAX_INFLATE * sizes[key][i] + 64)
            fail(file, `tensor '${key}' stream ${i}: ${sizes[key][i]} bytes cannot inflate to the ${bytes} bytes the metadata gives`);
    });
}

// Version 2: the inflated bytes of every stream, name -> [bytes, ...] (layers: L[0], R[0], L[1], ...).
export function streamBytes(meta) {
    const e = expected(null, meta), out = {};
    for (const [k, [dt, shape]] of Object.entries(e)) if (k !== "L" && k !== "R") out[k] = [prod(shape) * SIZE[dt]];
    const [dt, [c1, ...lshape]] = e.L, levels = meta.coding.wavelet || new Array(c1).fill(0);
    const wide = dt === "U8" ? 2 : 4;
    out.layers = [];
    for (let k = 0; k < c1; ++k) out.layers.push(prod(lshape) * (levels[k] ? wide : SIZE[dt]), prod(e.R[1].slice(1)));
    return out;
}

// ---- decoded values ------------------------------------------------------------------------

const f16Finite = (bits) => (bits & 0x7c00) !== 0x7c00;

// The tables' values (what read_packed checks once they are decoded): t maps names to typed
// arrays (F16 as raw bits).
export function checkTables(file, meta, t) {
    const finite = ["L_range", meta.version >= 2 ? "R_range" : null, "view_dirs", "light_dirs", "view_planes", "light_planes"];
    for (const key of finite.filter(Boolean))
        if (!t[key].every(Number.isFinite)) fail(file, `tensor '${key}' has non-finite values`);
    for (const key of ["L_range", "R_range"]) {
        const a = t[key];
        if (a) for (let i = 1; i < a.length; i += 2) if (a[i] < 0) fail(file, `tensor '${key}' has a negative scale`);
    }
    const ph = t.parallax_height;
    if (ph && !ph.every((h) => Number.isFinite(h) && Math.abs(h) <= MAX_HEIGHT))
        fail(file, `tensor 'parallax_height' must hold finite heights within ±${MAX_HEIGHT} tile widths`);
    const s = meta.subsets, sub = t.view_subset, seen = new Set(sub);
    if (sub.some((x) => x < 0 || x >= s) || seen.size !== s) fail(file, `tensor 'view_subset' must map views onto all of 0..${s - 1}`);
    for (const [key, n] of [["view", meta.views], ["light", meta.lights]]) {
        const d = t[`${key}_dirs`];
        for (let i = 0; i < d.length; i += 3)
            if (Math.abs(Math.hypot(d[i], d[i + 1], d[i + 2]) - 1) > 1e-3 || !(d[i + 2] > 0))
                fail(file, `tensor '${key}_dirs' must hold unit vectors above the horizon`);
        const T = t[`${key}_planes`].length / 9;
        if (t[`${key}_index`].some((x) => x < 0 || x >= n)) fail(file, `tensor '${key}_index' refers to directions outside 0..${n - 1}`);
        if (t[`${key}_adj`].some((x) => x < -1 || x >= T)) fail(file, `tensor '${key}_adj' refers to triangles outside -1..${T - 1}`);
        if (t[`${key}_grid`].some((x) => x < 0 || x >= T)) fail(file, `tensor '${key}_grid' refers to triangles outside 0..${T - 1}`);
    }
}

// Version 1: R[k] (float16 bits) must be finite.
export function checkR16(file, r) {
    if (!r.every(f16Finite)) fail(file, "tensor 'R' has non-finite values");
}

// Version 2: a dequantized weight beyond float16 (|R| >= 65520 rounds to infinity).
export function checkR(file, r) {
    if (!r.every((x) => Math.abs(x) < 65520)) fail(file, "tensor 'R_range' gives weights beyond float16");
}
