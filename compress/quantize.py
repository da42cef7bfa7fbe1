r"""Quantization of the L layers.

A stored layer ``q`` (integers in [0, qmax], qmax = 2^bits − 1) decodes as
``x = offset + scale · q / qmax``; ``L_range[k, s] = (offset, scale)``.

- ``layer`` (default): every layer (component k, subset s) gets its own range
  [min, max], so all 2^bits levels cover the values that occur.
- ``seed``: the thesis' scheme, kept as the baseline: L = [m | U] with unit
  columns U scaled by 10 and clamped to [−1, 1], the mean clamped to [0, 1],
  and Σ folded into R = [1; Σ Vᵀ] (one global range for all layers).
"""
from __future__ import annotations

import numpy as np

QUANT_MODES = ("layer", "seed")


def quantize_layers(x: np.ndarray, bits: int, ranges: np.ndarray | None = None):
    """Quantize (K, N) float layers. Returns q (K, N) uint8/uint16 and ranges (K, 2) float32.

    ranges: optional fixed (K, 2) (offset, scale); default per-layer [min, max].
    Values outside a fixed range are clamped.
    """
    qmax = (1 << bits) - 1
    x = np.asarray(x, dtype=np.float64)
    if ranges is None:
        lo, hi = x.min(axis=1), x.max(axis=1)
        ranges = np.stack([lo, hi - lo], axis=1)
    ranges = np.asarray(ranges, dtype=np.float32)
    off, scale = ranges[:, :1].astype(np.float64), ranges[:, 1:].astype(np.float64)
    safe = np.where(scale > 0, scale, 1.0)
    q = np.rint((x - off) / safe * qmax)
    q = np.where(scale > 0, np.clip(q, 0, qmax), 0)
    return q.astype(np.uint8 if bits == 8 else np.uint16), ranges


def dequantize_layers(q: np.ndarray, ranges: np.ndarray, bits: int) -> np.ndarray:
    """(K, N) float32 values of quantized layers (the decoders' formula)."""
    qmax = np.float32((1 << bits) - 1)
    r = np.asarray(ranges, dtype=np.float32)
    return r[:, :1] + r[:, 1:] * (np.asarray(q, dtype=np.float32) / qmax)


def split_seed(mean: np.ndarray, us: np.ndarray, vt: np.ndarray):
    """Re-split L = [m | UΣ], R = [1; Vᵀ] as the seed stores it: L = [m | U], R = [1; ΣVᵀ]."""
    sigma = np.linalg.norm(us, axis=0)
    safe = np.where(sigma > 0, sigma, 1.0)
    return us / safe, vt * sigma[:, None]


def seed_ranges(n_layers: int) -> np.ndarray:
    """Fixed ranges of the seed: mean in [0, 1], components 10·U in [−1, 1]."""
    r = np.tile(np.array([[-0.1, 0.2]], dtype=np.float32), (n_layers, 1))
    r[0] = (0.0, 1.0)
    return r


def quantize_r(r: np.ndarray, levels: int = 255, step: np.ndarray | None = None):
    """Version 2 weights: (C+1, V, M) float rows → q (C+1, V, M) uint8 and ranges (C+1, V, 2)
    float32 (offset, scale) with R = offset + scale · q / 255 (:func:`mi_btf.packed.dequantize_r`).
    Each (component, view) slice gets `levels` + 1 evenly spaced values over its [min, max],
    or, with `step` ((C+1,) value units per component), that step where it needs at most
    255 levels (fewer levels, fewer bytes after deflate)."""
    r = np.asarray(r, dtype=np.float64)
    lo, hi = r.min(axis=2), r.max(axis=2)
    span = hi - lo
    if step is None:
        scale = span * (255.0 / levels)
    else:
        scale = 255.0 * np.maximum(np.asarray(step, np.float64)[:, None], span / 255.0)
    scale = np.where(span > 0, scale, 0.0)
    ranges = np.stack([lo, scale], axis=2).astype(np.float32)
    off, sc = ranges[..., :1].astype(np.float64), ranges[..., 1:].astype(np.float64)
    q = np.where(sc > 0, np.rint((r - off) / np.where(sc > 0, sc, 1.0) * 255.0), 0)
    return np.clip(q, 0, 255).astype(np.uint8), ranges


def quantize_step(layers: np.ndarray, step, bits: int):
    """Quantize (K, N) layers with a uniform `step` (value units; one, or (K,) one per layer): q (K, N) and ranges (K, 2)
    with x̂ = offset + scale · q / qmax as for :func:`quantize_layers` (scale = step · qmax).
    The offset is a multiple of the step, so that 0 decodes to 0 up to float32 rounding (the zero layers of a
    subset with fewer components, and the centre of every component's values). A layer
    whose span needs more than 2^bits levels of `step` gets the coarser step span / qmax
    from its min; a constant layer gets scale 0. (A dead zone around 0 was measured and
    gained nothing: ±0.02 dB at equal bytes on cloth and stone.)"""
    qmax = (1 << bits) - 1
    x = np.asarray(layers, dtype=np.float64)
    step = np.broadcast_to(np.asarray(step, np.float64), x.shape[:1])
    lo, hi = x.min(axis=1), x.max(axis=1)
    off = step * np.floor(lo / step)
    fits = (hi - off) / step <= qmax
    off = np.where(fits, off, lo)
    scale = np.where(hi > lo, np.where(fits, step * qmax, hi - lo), 0.0)
    return quantize_layers(x, bits, np.stack([off, scale], axis=1))
