"""The reversible integer 5/3 wavelet of version-2 layer streams (docs/format.md §3.8).

A layer L[k] of a packed file is an integer image per subset. Stored plain, deflate codes
each value on its own; where the image is smooth (a stone's or a cloth's low components at
256² texels) the LeGall 5/3 lifting of JPEG 2000's reversible path leaves small detail
coefficients that code in fewer bytes, and the integers come back exactly. The lifting, for
a signal x of length n along one axis, even samples e = x[0::2], odd o = x[1::2]
(n = 1: nothing changes)::

    d[i] = o[i] − ⌊(e[i] + e[i+1]) / 2⌋               (predict; e[i+1] = e[i] past the end)
    s[i] = e[i] + ⌊(d[i−1] + d[i] + 2) / 4⌋           (update; d[−1] = d[0], d[i] = d[i−1] past the end)

stored as [s | d] in place (s first, ⌈n/2⌉ values). One level transforms the rows (last
axis) of the current low band, then its columns; the next level works on the
⌈h/2⌉ × ⌈w/2⌉ top-left corner. Coefficients are stored zigzagged, z = 2c for c ≥ 0 and
−2c − 1 for c < 0, one size wider than the layer's values (uint16 for 8-bit layers, uint32
for 16-bit), band by band (:func:`bands`), each band of every subset together, so that
deflate fits each band its own code.
"""
import numpy as np

MAX_LEVELS = 8                        #: most levels a file may name
GUARD_BITS = 4                        #: |coefficient| < 2^(bits + GUARD_BITS), or the writer stores the layer plain


def _right(e: np.ndarray, no: int) -> np.ndarray:
    """e[i+1] beside each of the `no` odd samples o[i], mirrored past the end."""
    return e[..., 1:no + 1] if e.shape[-1] > no else np.concatenate([e[..., 1:], e[..., -1:]], axis=-1)


def _update(d: np.ndarray, ne: int) -> np.ndarray:
    """⌊(d[i−1] + d[i] + 2) / 4⌋ for i = 0 … ne−1, mirrored at both ends."""
    left = np.concatenate([d[..., :1], d[..., :ne - 1]], axis=-1)
    right = d if d.shape[-1] == ne else np.concatenate([d, d[..., -1:]], axis=-1)
    return (left + right + 2) >> 2


def _forward_1d(x: np.ndarray) -> np.ndarray:
    n = x.shape[-1]
    if n < 2:
        return x
    e, o = x[..., 0::2], x[..., 1::2]
    d = o - ((e[..., :o.shape[-1]] + _right(e, o.shape[-1])) >> 1)
    s = e + _update(d, e.shape[-1])
    return np.concatenate([s, d], axis=-1)


def _inverse_1d(c: np.ndarray) -> np.ndarray:
    n = c.shape[-1]
    if n < 2:
        return c
    ne = (n + 1) // 2
    s, d = c[..., :ne], c[..., ne:]
    e = s - _update(d, ne)
    no = d.shape[-1]
    o = d + ((e[..., :no] + _right(e, no)) >> 1)
    x = np.empty(c.shape, c.dtype)
    x[..., 0::2], x[..., 1::2] = e, o
    return x


def _bands(h: int, w: int, levels: int):
    """The (h, w) of the low band each level works on."""
    out = []
    for _ in range(levels):
        out.append((h, w))
        h, w = (h + 1) // 2, (w + 1) // 2
    return out


def bands(h: int, w: int, levels: int) -> list[tuple[slice, slice]]:
    """The (rows, columns) of each band of an (h, w) image at `levels`, in stored order: the
    last level's low band, then per level from the last to the first its high-in-x
    (top right), high-in-y (bottom left) and high-in-both (bottom right) bands."""
    out = []
    for bh, bw in _bands(h, w, levels):
        h2, w2 = (bh + 1) // 2, (bw + 1) // 2
        out = [(slice(0, h2), slice(w2, bw)), (slice(h2, bh), slice(0, w2)), (slice(h2, bh), slice(w2, bw))] + out
        h, w = h2, w2
    return [(slice(0, h), slice(0, w))] + out


def pack(c: np.ndarray, levels: int) -> np.ndarray:
    """(S, H, W) coefficients as stored: flat, band by band (:func:`bands`), each band of
    every subset in C order."""
    return np.concatenate([c[:, r, q].ravel() for r, q in bands(*c.shape[-2:], levels)])


def unpack(flat: np.ndarray, shape: tuple[int, int, int], levels: int) -> np.ndarray:
    """Inverse of :func:`pack`: the (S, H, W) coefficients."""
    c = np.empty(shape, flat.dtype)
    at = 0
    for r, q in bands(*shape[-2:], levels):
        block = c[:, r, q]
        c[:, r, q] = flat[at:at + block.size].reshape(block.shape)
        at += block.size
    return c


def forward(x: np.ndarray, levels: int) -> np.ndarray:
    """Coefficients (int64, the shape of x) of `levels` 5/3 levels over the last two axes of
    the integer array x (..., H, W)."""
    c = np.array(x, np.int64)
    for h, w in _bands(*c.shape[-2:], levels):
        c[..., :h, :w] = _forward_1d(c[..., :h, :w])
        c[..., :h, :w] = np.swapaxes(_forward_1d(np.swapaxes(c[..., :h, :w], -1, -2)), -1, -2)
    return c


def inverse(c: np.ndarray, levels: int, dtype=np.int64) -> np.ndarray:
    """The integers whose :func:`forward` at `levels` is c (..., H, W), computed in the
    signed `dtype` (int32 suffices for |c| < 2^(16 + GUARD_BITS))."""
    x = np.array(c, dtype)
    for h, w in reversed(_bands(*x.shape[-2:], levels)):
        x[..., :h, :w] = np.swapaxes(_inverse_1d(np.swapaxes(x[..., :h, :w], -1, -2)), -1, -2)
        x[..., :h, :w] = _inverse_1d(x[..., :h, :w])
    return x


def zigzag(c: np.ndarray, dtype) -> np.ndarray:
    """Signed integers as unsigned `dtype`: 2c for c ≥ 0, −2c − 1 for c < 0."""
    c = np.asarray(c, np.int64)
    return np.where(c >= 0, 2 * c, -2 * c - 1).astype(dtype)


def unzigzag(z: np.ndarray, dtype=np.int64) -> np.ndarray:
    """Inverse of :func:`zigzag`, in the signed `dtype`."""
    z = np.asarray(z, dtype)
    return (z >> 1) ^ -(z & 1)


def within_guard(z: np.ndarray, bits: int) -> bool:
    """Whether the zigzagged coefficients z of a `bits`-bit layer all have |c| < 2^(bits + GUARD_BITS)."""
    return int(np.max(z, initial=0)) >> 1 < 1 << (bits + GUARD_BITS)


def coded_dtype(bits: int):
    """The stored dtype of a transformed layer of `bits`-bit values."""
    return np.uint16 if bits == 8 else np.uint32
