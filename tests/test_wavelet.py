"""The reversible 5/3 wavelet of version-2 layer streams (docs/format.md §3.8) against a
scalar transcription of the format's formulas, and rate control's choice of it."""
import numpy as np
import pytest

from mi_btf import wavelet


def lift_ref(x: list[int]) -> list[int]:
    """One 1-D step as docs/format.md §3.8 writes it, value by value: [s | d]."""
    n = len(x)
    if n < 2:
        return list(x)
    e, o = x[0::2], x[1::2]
    d = [o[i] - (e[i] + (e[i + 1] if i + 1 < len(e) else e[i])) // 2 for i in range(len(o))]

    def dd(i):
        return d[0] if i < 0 else d[min(i, len(d) - 1)]
    return [e[i] + (dd(i - 1) + dd(i) + 2) // 4 for i in range(len(e))] + d


def forward_ref(img: np.ndarray, levels: int) -> np.ndarray:
    """§3.8's levels on one (H, W) image: rows, then columns, of a shrinking top-left band."""
    c = img.astype(np.int64).copy()
    h, w = c.shape
    for _ in range(levels):
        for i in range(h):
            c[i, :w] = lift_ref(list(c[i, :w]))
        for j in range(w):
            c[:h, j] = lift_ref(list(c[:h, j]))
        h, w = (h + 1) // 2, (w + 1) // 2
    return c


def pack_ref(c: np.ndarray, levels: int) -> np.ndarray:
    """§3.8's stored order of (S, H, W) coefficients: the last low band, then per level from
    the last to the first the bands high in x, in y, in both; each band of all subsets."""
    h, w = c.shape[1:]
    regions = []
    for _ in range(levels):
        h2, w2 = (h + 1) // 2, (w + 1) // 2
        regions.insert(0, [(0, h2, w2, w), (h2, h, 0, w2), (h2, h, w2, w)])
        h, w = h2, w2
    order = [(0, h, 0, w)] + [r for level in regions for r in level]
    return np.array([c[s, y, x] for y0, y1, x0, x1 in order for s in range(len(c))
                     for y in range(y0, y1) for x in range(x0, x1)], c.dtype)


def zigzag_ref(c) -> np.ndarray:
    return np.array([2 * v if v >= 0 else -2 * v - 1 for v in np.ravel(c)], np.int64).reshape(np.shape(c))


@pytest.mark.parametrize("bits", [8, 16])
def test_forward_is_the_formula_and_inverse_undoes_it(bits):
    """Every size from 1 to 9 texels a side (odd and even, one-texel rows and columns), levels
    0 … 4, on random values, extremes and a checkerboard: the vectorized transform equals the
    scalar transcription, the inverse returns the values exactly, in int64 and in the readers'
    int32, and the zigzag and the band order round-trip."""
    rng = np.random.default_rng(bits)
    top = (1 << bits) - 1
    for h in range(1, 10):
        for w in range(1, 10):
            imgs = np.stack([rng.integers(0, top + 1, (h, w)), np.full((h, w), top),
                             (np.indices((h, w)).sum(0) % 2) * top])
            for levels in range(5):
                c = wavelet.forward(imgs, levels)
                for i in range(len(imgs)):
                    assert np.array_equal(c[i], forward_ref(imgs[i], levels)), (h, w, levels, i)
                assert np.array_equal(wavelet.inverse(c, levels), imgs)
                assert np.array_equal(wavelet.inverse(c, levels, np.int32), imgs)
                z = wavelet.zigzag(c, wavelet.coded_dtype(bits))
                assert np.array_equal(z, zigzag_ref(c)) and np.array_equal(wavelet.unzigzag(z), c)
                flat = wavelet.pack(c, levels)
                assert np.array_equal(flat, pack_ref(c, levels)) and np.array_equal(wavelet.unpack(flat, c.shape, levels), c)
                assert np.abs(c).max() < 1 << (bits + wavelet.GUARD_BITS)


def test_levels_chosen_by_entropy_and_smaller_streams():
    """A smooth layer (a gradient with a bump) is stored with 3 levels, in fewer bytes than
    plain; a layer of white noise stays plain, where its coefficients code in more."""
    from compress import rate
    from mi_btf import packed
    y, x = np.mgrid[0:64, 0:64]
    smooth = np.rint(60 + 1.5 * x + 0.7 * y + 40 * np.exp(-((x - 30) ** 2 + (y - 20) ** 2) / 200)).clip(0, 255)
    noise = np.random.default_rng(3).integers(0, 256, (64, 64))
    L = np.stack([np.stack([smooth, smooth.T]), np.stack([noise, noise[::-1]])]).astype(np.uint8)   # (2, S=2, 64, 64)
    assert rate.layer_levels(L) == [rate.WAVELET_LEVELS] * 2
    tensors = {name: np.zeros(2, np.float32) for name in packed.V2_ORDER} | {"L": L, "R": np.zeros((2, 3, 3, 3), np.uint8)}
    for effort in packed.DEFLATE:
        coded, coding = packed.code_tensors(tensors, effort, rate.layer_levels(L))
        plain, _ = packed.code_tensors(tensors, effort)
        assert coding["wavelet"] == [rate.WAVELET_LEVELS, 0], effort
        sizes, plain_sizes = coding["chunks"]["layers"], _["chunks"]["layers"]
        assert sizes[0] < 0.8 * plain_sizes[0] and sizes[2] == plain_sizes[2], (effort, sizes, plain_sizes)
        coded_w = packed.zlib_stream(packed.shuffle(packed.layer_stream(L[1], 3)), effort)
        assert len(coded_w) >= plain_sizes[2]
    bits = rate.layer_bits(L[:, 0].reshape(2, -1), (64, 64))
    assert bits[0, 1] < bits[0, 0] and bits[1, 1] > bits[1, 0], bits
    assert bits[1, 0] == pytest.approx(8.0, abs=0.05)          # uniform bytes: 8 bits each


def test_band_bits_corrects_the_plug_in_entropy():
    """Over 200 draws of 64 values from 40 equally likely ones, band_bits / 64 falls on average
    less than a third as far short of log2(40) as the plug-in entropy (measured: 0.15 and
    0.50 bit)."""
    from compress import rate
    rng = np.random.default_rng(4)
    draws = [rng.integers(0, 40, 64) for _ in range(200)]
    mm = np.mean([rate.band_bits(d) / 64 for d in draws])
    plug = np.mean([rate.entropy_bits(d) for d in draws])
    assert 0 < np.log2(40) - mm < (np.log2(40) - plug) / 3, (mm, plug)


@pytest.mark.parametrize("close", [0.0, 1.0])
def test_each_layer_keeps_the_smaller_stream_at_its_effort(monkeypatch, close):
    """Whether the zlib sizes pick a layer's form (CLOSE 0) or both forms are coded with
    zopfli (CLOSE 1), each layer's stream is the smaller zopfli stream of its two forms here
    (clearly smooth and clearly noisy layers), and the coding says which."""
    from compress import rate
    from mi_btf import packed
    monkeypatch.setattr(packed, "CLOSE", close)
    y, x = np.mgrid[0:32, 0:32]
    smooth = np.rint(60 + 3 * x + 1.4 * y).clip(0, 255)
    noise = np.random.default_rng(5).integers(0, 256, (32, 32))
    L = np.stack([np.stack([smooth, smooth.T]), np.stack([noise, noise.T])]).astype(np.uint8)
    tensors = {name: np.zeros(2, np.float32) for name in packed.V2_ORDER} | {"L": L, "R": np.zeros((2, 3, 3, 3), np.uint8)}
    _, coding = packed.code_tensors(tensors, "best", rate.layer_levels(L))
    lev = rate.WAVELET_LEVELS
    forms = [[len(packed.zlib_stream(packed.shuffle(a), "best")) for a in (L[k], packed.layer_stream(L[k], lev))]
             for k in range(2)]
    assert coding["chunks"]["layers"][0::2] == [min(f) for f in forms]
    assert coding.get("wavelet", [0, 0]) == [lev if f[1] < f[0] else 0 for f in forms] == [lev, 0]
