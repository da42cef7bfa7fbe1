r"""Parallax: the height of the material above the plane its views are rectified to.

A point at height h (in tile widths) above the reference plane appears in the rectified
image of view d at p − h·t(d), with t(d) = (d_x, d_y·W/H) / d_z in tile units (u, v), so
every view's image is the surface's, shifted. The decoders (docs/format.md §3.9) undo
that shift for each view vertex they blend: vertex a is fetched at uv + h·(t(q) − t(a)) for
a query view q.

The height is estimated from the BTF itself, from its compressed factors (no second pass
over the raw data): the light- and colour-averaged image M_v of every view with
θ ≤ :data:`MAX_THETA`, normalised by its mean, is shifted back by h·t(v) and compared
with the nadir view's,

.. math::

    h^\ast = \arg\max_h \sum_v \mathrm{Re} \sum_{k \ne 0} \hat M_v(k)\,
             e^{-2\pi i\, k \cdot h\, t(v)}\, \overline{\hat M_0(k)},

the cross-correlation of each view with the nadir at the shift its height predicts, over
the tile's Fourier series (the tile is periodic, so the shift is exact at any fraction of
a texel), on a grid of candidates refined by a parabola through the best three.

Then the height of every texel (:func:`estimate_height_map`), around h*: for candidates c
within ±:data:`MAP_SPREAD` of h*, the squared difference of each view's image shifted by
c·t(v) from the nadir's, summed over the views and smoothed by a periodic Gaussian G_σ of
:data:`MAP_SIGMA` tile widths (at least :data:`MAP_MIN_SIGMA` texels: the window each
texel's height is judged over), relative to its median at h*, plus a Gaussian prior of
width s = :data:`MAP_PRIOR` around h* (where the images barely prefer a height, as on small
or noisy tiles, it falls back towards h*),

.. math::

    E_x(c) = \frac{G_σ * \sum_v \big(M_v(x - c\,t(v)) - M_0(x)\big)^2}{\operatorname{median}_x E^{data}_x(h^\ast)}
             + \frac{(c - h^\ast)^2}{2 s^2}, \qquad h(x) = \arg\min_c E_x(c),

refined by a parabola. Its x is the point's position (the nadir sees x at x), so decoders
find the point a query sees by a few fixed-point steps (docs/format.md §3.9). Measured on
the 64² samples at 64 spp against their microgeometry, the map lowers the stone's error
per texel at θ_view 60–75° by about 2 points below the tile's single height (the map's
standard deviation: 0.014 tile widths) and moved the cloth's, the embossed's and the
leather's by at most 0.4 points (0.0006–0.003), while a varying map costs the renderer two
more height reads per interaction (one ``benchmarks/render_bench.py`` run: 1.02–1.14× the
render time per row, against the same file without a height).
So a map that varies by less than :data:`MAP_MIN_STD` is stored as h* at every texel,
where the decoders skip the steps.
"""
from __future__ import annotations

import numpy as np

from mi_btf.decode import parallax_t, texel_taps

MAX_THETA = 60.0          #: degrees; views beyond it change appearance more than position
MAX_HEIGHT = 0.25         #: tile widths searched either side of the reference plane
FREQUENCIES = 16          #: Fourier terms used per axis and sign (the alignment is coarse-scale)
ALIGN_SIDE = 64           #: texels per side the images are block-averaged down to (at least), bounding memory
MAP_SPREAD = 0.15         #: tile widths either side of h* searched per texel (the stone's relief spans 0.12)
MAP_STEP = 0.0025         #: tile widths between the per-texel candidates (then refined by a parabola)
MAP_SIGMA = 1.0 / 32      #: tile widths, the Gaussian window the per-texel cost is smoothed over (2 texels at 64²)
MAP_MIN_SIGMA = 2.0       #: texels, the least window (small or noisy tiles: a 16² cloth at 4 spp varied ±0.1 without it)
MAP_PRIOR = 0.05          #: tile widths, the spread of the Gaussian prior around h* that weak evidence falls back to
MAP_MIN_STD = 0.005       #: tile widths: a map that varies less is stored as h* at every texel (module docstring)
MAP_SIDE = 128            #: texels per side the images are block-averaged down to (at least) for the map, then upsampled


def alignment_views(view_dirs: np.ndarray) -> np.ndarray:
    """Indices of the views the estimate uses: the nadir (largest z) and every view within
    MAX_THETA of the normal."""
    d = np.asarray(view_dirs, np.float64)
    near = np.flatnonzero(d[:, 2] >= np.cos(np.radians(MAX_THETA)))
    return np.union1d(near, [int(np.argmax(d[:, 2]))])


def view_images(lhat: list, r: np.ndarray, view_subset: np.ndarray, views) -> np.ndarray:
    """(len(views), N) light- and colour-mean image of the given views from decoded layers
    lhat[s] (N, C+1) of each subset and weights r (C+1, V, Lt, 3):
    M_v = Σ_k L_k(s_v) · mean_{l,c} R_k,v."""
    rbar = np.asarray(r, np.float64)[:, views].mean(axis=(2, 3))           # (C+1, len(views))
    return np.stack([np.asarray(lhat[int(view_subset[v])], np.float64) @ rbar[:, i] for i, v in enumerate(views)])


def _aligned_images(images, d: np.ndarray, height: int, width: int, side: int):
    """(img (V, H/b, W/b), nadir, use): the views' images (V, H·W) block-averaged over b × b
    blocks, b the largest power of two that divides H and W and leaves at least `side`
    texels a side (the same phases at a coarser grid, bounded memory), each normalised by
    its mean; the nadir view (largest z of `d`) and the other views of
    :func:`alignment_views` (empty: nothing to align)."""
    nadir = int(np.argmax(d[:, 2]))
    use = [int(v) for v in alignment_views(d) if v != nadir]
    b = 1
    while height % (2 * b) == 0 and width % (2 * b) == 0 and min(height, width) // (2 * b) >= side:
        b *= 2
    img = np.asarray(images, np.float64).reshape(len(d), height // b, b, width // b, b).mean(axis=(2, 4))
    mean = img.mean(axis=(1, 2))
    return img / np.where(np.abs(mean) > 0, mean, 1.0)[:, None, None], nadir, use


def estimate_height(images: np.ndarray, view_dirs: np.ndarray, height: int, width: int) -> float:
    """Tile height h* (tile widths) that best aligns the views' images (V, H·W; any views, of
    which those of :func:`alignment_views` are used) with the nadir view's (module docstring);
    0 where no view besides the nadir is within MAX_THETA. Images are block-averaged to at
    least ALIGN_SIDE texels a side first (a power of two that divides both sides)."""
    d = np.asarray(view_dirs, np.float64)
    img, nadir, use = _aligned_images(images, d, height, width, ALIGN_SIDE)
    if not use:
        return 0.0
    height, width = img.shape[1:]
    f = np.fft.fft2(img)
    ky = np.fft.fftfreq(height, 1.0 / height)
    kx = np.fft.fftfreq(width, 1.0 / width)
    keep_y, keep_x = np.abs(ky) <= FREQUENCIES, np.abs(kx) <= FREQUENCIES
    f = f[:, keep_y][:, :, keep_x]
    ky, kx = np.meshgrid(ky[keep_y], kx[keep_x], indexing="ij")
    f[:, (ky == 0) & (kx == 0)] = 0.0
    cross = f[use] * np.conj(f[nadir])[None]                                 # (U, ky, kx)
    t = parallax_t(d[use], height, width)                                # (U, 2)
    phase = (kx[None] * t[:, 0, None, None] + ky[None] * t[:, 1, None, None]).reshape(len(use), -1)
    cross = cross.reshape(len(use), -1)
    cand = np.linspace(-MAX_HEIGHT, MAX_HEIGHT, 501)
    score = np.array([np.real(np.exp(-2j * np.pi * h * phase) * cross).sum() for h in cand])
    i = int(np.clip(np.argmax(score), 1, len(cand) - 2))
    y0, y1, y2 = score[i - 1:i + 2]
    den = y0 - 2 * y1 + y2
    off = 0.5 * (y0 - y2) / den if den < 0 else 0.0
    return float(cand[i] + np.clip(off, -1, 1) * (cand[1] - cand[0]))


def periodic_blur(a: np.ndarray, sigma: float) -> np.ndarray:
    """(..., H, W) arrays blurred by a periodic Gaussian of `sigma` texels (per axis, through
    the FFT: the tile repeats)."""
    h, w = a.shape[-2:]
    g = np.exp(-2 * (np.pi * sigma) ** 2 * (np.fft.fftfreq(h)[:, None] ** 2 + np.fft.fftfreq(w)[None, :] ** 2))
    return np.real(np.fft.ifft2(np.fft.fft2(a) * g))


def _parabola(cost: np.ndarray, cand: np.ndarray) -> np.ndarray:
    """(H, W) minimiser of cost (n, H, W) over the candidates: the best candidate moved to the
    vertex of the parabola through it and its neighbours (at most one step)."""
    i = np.clip(np.argmin(cost, axis=0), 1, len(cand) - 2)[None]
    y0, y1, y2 = (np.take_along_axis(cost, i + d, 0)[0] for d in (-1, 0, 1))
    den = y0 - 2 * y1 + y2
    off = np.where(den > 0, 0.5 * (y0 - y2) / np.where(den > 0, den, 1.0), 0.0)
    return cand[i[0]] + np.clip(off, -1, 1) * (cand[1] - cand[0])


def estimate_height_map(images: np.ndarray, view_dirs: np.ndarray, height: int, width: int,
                        h0: float | None = None) -> np.ndarray:
    """(H, W) float64 height of every texel (tile widths; module docstring) from the views'
    images (V, H·W) as for :func:`estimate_height`, searched within ±MAP_SPREAD of `h0`
    (default: :func:`estimate_height` of the same images). Images are block-averaged to at
    least MAP_SIDE texels a side first and the map upsampled bilinearly (periodic) to H × W.
    A map whose standard deviation is below MAP_MIN_STD, and a tile without views besides
    the nadir within MAX_THETA, give h0 at every texel."""
    d = np.asarray(view_dirs, np.float64)
    if h0 is None:
        h0 = estimate_height(images, d, height, width)
    full = (height, width)
    img, nadir, use = _aligned_images(images, d, height, width, MAP_SIDE)
    if not use:
        return np.full(full, h0)
    height, width = img.shape[1:]
    f = np.fft.fft2(img[use])                                           # (U, H, W)
    t = parallax_t(d[use], height, width)                                # (U, 2) tile units
    ky = np.fft.fftfreq(height, 1.0 / height)
    kx = np.fft.fftfreq(width, 1.0 / width)
    cand = h0 + np.arange(-MAP_SPREAD, MAP_SPREAD + MAP_STEP / 2, MAP_STEP)
    cost = np.empty((len(cand), height, width))
    for i, c in enumerate(cand):                                        # M_v(x − c t(v)): a phase per axis
        ey = np.exp(-2j * np.pi * c * ky[None, :] * t[:, 1, None])          # (U, H)
        ex = np.exp(-2j * np.pi * c * kx[None, :] * t[:, 0, None])          # (U, W)
        shifted = np.real(np.fft.ifft2(f * ey[:, :, None] * ex[:, None, :]))
        cost[i] = ((shifted - img[nadir]) ** 2).sum(axis=0)
    cost = periodic_blur(cost, max(MAP_SIGMA * width, MAP_MIN_SIGMA))
    i0 = int(np.argmin(np.abs(cand - h0)))
    scale = np.median(cost[i0])
    cost = cost / (scale if scale > 0 else 1.0) + ((cand - h0) ** 2 / (2 * MAP_PRIOR ** 2))[:, None, None]
    hmap = _upsample(_parabola(cost, cand), *full)
    return hmap if hmap.std() >= MAP_MIN_STD else np.full(full, h0)


def _upsample(a: np.ndarray, height: int, width: int) -> np.ndarray:
    """(height, width) periodic bilinear resampling of a (h, w) map at the finer grid's texel
    centres, with the decoders' taps (:func:`mi_btf.decode.texel_taps`; the identity where
    the shapes agree)."""
    if a.shape == (height, width):
        return a
    y, x = np.meshgrid((np.arange(height) + 0.5) / height, (np.arange(width) + 0.5) / width, indexing="ij")
    rows, cols, wts = texel_taps(np.stack([x.ravel(), y.ravel()], 1), *a.shape)
    return (a[rows, cols] * wts).sum(axis=1).reshape(height, width)
