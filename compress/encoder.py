"""Raw BTF → packed file: view subsets, PCA, quantization, tables, error report."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mi_btf import packed
from mi_btf.interp import GRID_SIZE, WALK_STEPS, triangulate
from mi_btf.raw import COLOUR_SPACE, CONVENTION, FormatError, RawBTF, open_raw

from .pca import passes, pca_exact, pca_randomized
from .quantize import QUANT_MODES, dequantize_layers, quantize_layers, seed_ranges, split_seed
from .report import prefix_sq_errors, summarize

METHODS = ("randomized", "exact")


def view_subsets(n_views: int, size: int) -> list[np.ndarray]:
    """Consecutive groups of `size` views in measurement order (neighbours on
    each ring of the built-in samplings); the last group may be smaller."""
    size = max(1, min(int(size), n_views))
    return [np.arange(i, min(i + size, n_views)) for i in range(0, n_views, size)]


def check_options(bits: int, quant: str, components: int):
    """Refuse bit depths, quantization modes and component counts a packed file cannot hold."""
    if bits not in (8, 16):
        raise ValueError(f"bits must be 8 or 16, not {bits}")
    if quant not in QUANT_MODES:
        raise ValueError(f"quant must be one of {QUANT_MODES}, not {quant!r}")
    if components < 0:
        raise ValueError("components must be >= 0")


class Subsets:
    """The tensors a packed file is filled with, subset by subset: L (C+1, S, H, W)
    quantized, L_range (C+1, S, 2), R (C+1, V, Lt, 3) float16, view_subset (V,), and the
    decoded layers of each subset, lhat[s] (H·W, C+1) float32, for the error report."""

    def __init__(self, components: int, n_sub: int, h: int, w: int, v_count: int, lt: int, bits: int,
                 quant: str):
        self.c1, self.lt, self.bits, self.quant = components + 1, lt, bits, quant
        self.L = np.zeros((self.c1, n_sub, h, w), dtype=np.uint8 if bits == 8 else np.uint16)
        self.L_range = np.zeros((self.c1, n_sub, 2), dtype=np.float32)
        self.R = np.zeros((self.c1, v_count, lt, 3), dtype=np.float16)
        self.view_subset = np.zeros(v_count, dtype=np.int32)
        self.lhat = []

    def store(self, s: int, views, mean, us, vt):
        """Quantize subset s (its views, texel mean (H·W,), U_kΣ_k (H·W, k), V_kᵀ (k, cols))
        into the tensors: L = [m | UΣ], R = [1; Vᵀ] (the thesis' split first for quant 'seed')."""
        c1, lt = self.c1, self.lt
        self.view_subset[views] = s
        k = us.shape[1]
        if self.quant == "seed":
            us, vt = split_seed(mean, us, vt)
        layers = np.zeros((c1, len(mean)))
        layers[0], layers[1:k + 1] = mean, us.T
        rmat = np.zeros((c1, len(views) * lt * 3))
        rmat[0], rmat[1:k + 1] = 1.0, vt
        q, rng = quantize_layers(layers, self.bits, seed_ranges(c1) if self.quant == "seed" else None)
        self.L[:, s] = q.reshape(self.L.shape[:1] + self.L.shape[2:])
        self.L_range[:, s] = rng
        self.R[:, views] = rmat.reshape(c1, len(views), lt, 3).astype(np.float16)
        self.lhat.append(dequantize_layers(q, rng, self.bits).T)        # (H·W, C+1) float32


def compress(raw: RawBTF, subset_size: int = 3, components: int = 8, bits: int = 8,
             method: str = "randomized", quant: str = "layer", power_iters: int = 2,
             oversample: int = 8, seed: int = 0, progress: bool = True):
    """Compress an opened raw BTF. Returns (tensors, metadata) for :func:`packed.write_packed`.

    subset_size: views per PCA (1 .. V; V = all views at once).
    components: C, principal components per subset (the mean is layer 0).
    bits: 8 or 16 bits per stored L value. method: 'randomized' (streamed) or
    'exact' (full SVD of the whole subset matrix, as the seed).
    quant: 'layer' (per-layer ranges) or 'seed' (the thesis' fixed ×10 scheme).
    """
    check_options(bits, quant, components)
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, not {method!r}")
    v_count, lt, h, w = raw.shape
    groups = view_subsets(v_count, subset_size)
    c1 = components + 1
    out = Subsets(components, len(groups), h, w, v_count, lt, bits, quant)

    reads = v_count * (passes(method, power_iters) + 1)
    bar = tqdm(total=reads, desc="compress", unit="view", disable=not progress, leave=False)
    t0 = time.perf_counter()
    for s, views in enumerate(groups):
        if method == "exact":
            blocks = [raw.view_block(int(v)) for v in views]
            bar.update(len(views))
            mean, us, vt = pca_exact(blocks, components)
            del blocks
        else:
            mean, us, vt = pca_randomized(lambda j: raw.view_block(int(views[j])), [lt * 3] * len(views),
                                          components, oversample=oversample, power_iters=power_iters,
                                          seed=seed + s, tick=lambda: bar.update(1))
        out.store(s, views, mean, us, vt)
    encode_s = time.perf_counter() - t0
    view_subset, R, lhat = out.view_subset, out.R, out.lhat

    # Error report: decode what the file holds (quantized L, float16 R) against the raw data.
    sq = np.zeros(c1)
    sum_sq, peak = 0.0, 0.0
    grams = [x.astype(np.float64).T @ x.astype(np.float64) for x in lhat]
    for v in range(v_count):
        a = raw.view_block(v)
        if not np.all(np.isfinite(a)):
            raise FormatError(raw.path / "values.npy" if raw.path else "raw BTF", f"view {v} has non-finite values")
        s = int(view_subset[v])
        r = np.asarray(R[:, v], dtype=np.float64).reshape(c1, lt * 3)
        sq += prefix_sq_errors(a, lhat[s], r, grams[s])
        sum_sq += float(np.sum(a.astype(np.float64) ** 2))
        peak = max(peak, float(a.max()))
        bar.update(1)
    bar.close()

    encoder = {"method": method, "power_iters": power_iters, "oversample": oversample, "seed": seed}
    source = {"raw": raw.path.name if raw.path else None, **raw.meta.get("source", {})}
    return assemble(out.L, out.L_range, R, view_subset, raw.view_dirs, raw.light_dirs, sq, sum_sq, peak,
                    dict(components=components, subset_size=int(len(groups[0])), bits=bits, quant=quant,
                         sampling=raw.meta.get("sampling", {}), encoder=encoder, source=source,
                         encode_seconds=encode_s))


def assemble(L, L_range, R, view_subset, view_dirs, light_dirs, sq, sum_sq, peak, info) -> tuple[dict, dict]:
    """(tensors, metadata) of a packed file from its quantized L, ranges, R, subset map and
    directions, the prefix squared errors ``sq``, the raw's Σ x² and peak, and ``info``
    (components, subset_size, bits, quant, sampling, encoder, source, encode_seconds)."""
    c1, n_sub, h, w = L.shape
    v_count, lt = R.shape[1:3]
    components = info["components"]
    view_tri, light_tri = triangulate(view_dirs), triangulate(light_dirs)
    tensors = {"L": L, "L_range": L_range, "R": R, "view_subset": view_subset,
               "view_dirs": np.asarray(view_dirs, np.float32), "light_dirs": np.asarray(light_dirs, np.float32),
               **packed.tables_of("view", view_tri), **packed.tables_of("light", light_tri)}
    nbytes = {"L": L.nbytes, "R": R.nbytes}
    nbytes["payload"] = sum(t.nbytes for t in tensors.values())
    nbytes["tables"] = nbytes["payload"] - nbytes["L"] - nbytes["R"]
    count = v_count * lt * h * w * 3
    prefix = summarize(sq, count, sum_sq, peak)
    report = {**prefix[-1], "prefix": prefix, "peak": peak, "values": count,
              "bytes": nbytes, "ratio_float32": count * 4 / nbytes["payload"],
              "ratio_uint8": count / nbytes["payload"], "encode_seconds": info["encode_seconds"]}
    del report["components"]
    meta = {
        "format": packed.FORMAT, "version": packed.VERSION,
        "height": h, "width": w, "views": v_count, "lights": lt,
        "components": components, "subsets": n_sub, "subset_size": info["subset_size"],
        "bits": info["bits"], "quantization": info["quant"],
        "convention": CONVENTION, "colour_space": COLOUR_SPACE,
        "sampling": info["sampling"],
        "interpolation": {"method": "hatka-haindl", "grid": "parabolic", "grid_size": GRID_SIZE,
                          "walk_steps": WALK_STEPS, "extension": "horizon-ring"},
        "encoder": info["encoder"],
        "source": info["source"],
        "error_report": report,
    }
    return tensors, meta


def compress_file(raw_path, out_path, **kw) -> dict:
    """Compress the raw BTF folder `raw_path` into the packed file `out_path`; returns the metadata."""
    raw = open_raw(raw_path)
    tensors, meta = compress(raw, **kw)
    packed.write_packed(Path(out_path), tensors, meta)
    return meta
