// The reversible integer 5/3 wavelet of version-2 layer streams (docs/format.md §3.8),
// inverse only: the browser's half of mi_btf/wavelet.py. For a signal of length n stored as
// [s | d] (s: ⌈n/2⌉ values), with mirrored ends (d[-1] = d[0], d[i] = d[i-1] past the end,
// e[i+1] = e[i] past the end):
//     e[i] = s[i] - ((d[i-1] + d[i] + 2) >> 2)
//     o[i] = d[i] + ((e[i] + e[i+1]) >> 1)
// A level undoes the columns of its low band, then the rows.

export const MAX_LEVELS = 8;
export const GUARD_BITS = 4;       // |coefficient| < 2^(bits + GUARD_BITS)

// Undo one 1-D step on n values of `a` at `off`, `stride` apart, through the scratch `t`.
function inverse1d(a, off, stride, n, t) {
    if (n < 2) return;
    const ne = (n + 1) >> 1, no = n >> 1;
    const d = (i) => a[off + (ne + Math.min(Math.max(i, 0), no - 1)) * stride];
    for (let i = 0; i < ne; ++i) t[2 * i] = a[off + i * stride] - ((d(i - 1) + d(i) + 2) >> 2);
    for (let i = 0; i < no; ++i) {
        const right = 2 * i + 2 < n ? t[2 * i + 2] : t[2 * i];
        t[2 * i + 1] = d(i) + ((t[2 * i] + right) >> 1);
    }
    for (let i = 0; i < n; ++i) a[off + i * stride] = t[i];
}

// The [row0, row1, col0, col1] of each band of an H x W image at `levels`, in stored order:
// the last level's low band, then per level from the last to the first its high-in-x,
// high-in-y and high-in-both bands (mi_btf/wavelet.py `bands`).
export function bands(H, W, levels) {
    let out = [], h = H, w = W;
    for (let l = 0; l < levels; ++l) {
        const h2 = (h + 1) >> 1, w2 = (w + 1) >> 1;
        out = [[0, h2, w2, w], [h2, h, 0, w2], [h2, h, w2, w]].concat(out);
        h = h2; w = w2;
    }
    return [[0, h, 0, w]].concat(out);
}

// Zigzagged coefficients z (S·H·W, Uint16Array or Uint32Array, band by band, each band of every
// subset together) of `levels` levels -> the layer values as `Out` (Uint8Array / Uint16Array)
// of `bits` bits, (S, H, W) in C order; throws on a coefficient beyond the guard or a value
// outside 0 .. 2^bits - 1 (what docs/format.md §3.8 says a reader rejects).
export function inverseLayer(z, S, H, W, levels, bits, Out) {
    const a = new Int32Array(z.length), limit = 2 ** (bits + GUARD_BITS);
    let at = 0;
    for (const [r0, r1, c0, c1] of bands(H, W, levels))
        for (let s = 0; s < S; ++s)
            for (let y = r0; y < r1; ++y)
                for (let x = c0; x < c1; ++x) {
                    const v = z[at++];
                    if (v / 2 >= limit) throw new Error(`a wavelet coefficient beyond ±2^${bits + GUARD_BITS}`);
                    a[(s * H + y) * W + x] = v % 2 ? -(v + 1) / 2 : v / 2;
                }
    const work = [];
    for (let l = 0, h = H, w = W; l < levels; ++l, h = (h + 1) >> 1, w = (w + 1) >> 1) work.push([h, w]);
    const t = new Int32Array(Math.max(H, W));
    for (let s = 0; s < S; ++s) {
        const base = s * H * W;
        for (let l = work.length - 1; l >= 0; --l) {
            const [h, w] = work[l];
            for (let x = 0; x < w; ++x) inverse1d(a, base + x, W, h, t);
            for (let y = 0; y < h; ++y) inverse1d(a, base + y * W, 1, w, t);
        }
    }
    const out = new Out(a.length), top = 2 ** bits;
    for (let i = 0; i < a.length; ++i) {
        if (a[i] < 0 || a[i] >= top) throw new Error(`the wavelet coefficients give values outside 0 .. ${top - 1}`);
        out[i] = a[i];
    }
    return out;
}
