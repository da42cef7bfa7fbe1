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
a texel), on a grid of candidates refined by a parabola through the best three. One
height for the whole tile: on the cloth sample, a per-texel estimate (the same alignment
per texel, smoothed over 3 × 3) decoded no closer to the ground truth than the tile's
single height (``benchmarks/parallax_probe.py``); the file stores a per-texel map, so a
measured or better estimated height can be stored as it is.
"""
from __future__ import annotations

import numpy as np

from mi_btf.decode import parallax_t

MAX_THETA = 60.0          #: degrees; views beyond it change appearance more than position
MAX_HEIGHT = 0.25         #: tile widths searched either side of the reference plane
FREQUENCIES = 16          #: Fourier terms used per axis and sign (the alignment is coarse-scale)
ALIGN_SIDE = 64           #: texels per side the images are block-averaged down to (at least), bounding memory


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


def estimate_height(images: np.ndarray, view_dirs: np.ndarray, height: int, width: int) -> float:
    """Tile height h* (tile widths) that best aligns the views' images (V, H·W; any views, of
    which those of :func:`alignment_views` are used) with the nadir view's (module docstring);
    0 where no view besides the nadir is within MAX_THETA. Images are block-averaged to at
    least ALIGN_SIDE texels a side first (a power of two that divides both sides)."""
    d = np.asarray(view_dirs, np.float64)
    nadir = int(np.argmax(d[:, 2]))
    use = [int(v) for v in alignment_views(d) if v != nadir]
    if not use:
        return 0.0
    img = np.asarray(images, np.float64).reshape(len(d), height, width)
    block = 1                                          # block averages: the same phases, bounded memory
    while height % (2 * block) == 0 and width % (2 * block) == 0 and min(height, width) // (2 * block) >= ALIGN_SIDE:
        block *= 2
    img = img.reshape(len(d), height // block, block, width // block, block).mean(axis=(2, 4))
    height, width = height // block, width // block
    img = img / np.where(np.abs(img.mean(axis=(1, 2))) > 0, img.mean(axis=(1, 2)), 1.0)[:, None, None]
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
