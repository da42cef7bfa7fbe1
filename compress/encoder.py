"""Raw BTF → packed file: view subsets, PCA, quantization, tables, error report."""
from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np

from mi_btf import packed
from mi_btf.interp import GRID_SIZE, WALK_STEPS, triangulate
from mi_btf.raw import COLOUR_SPACE, CONVENTION, FormatError, RawBTF, open_raw

from .passes import Pass, Progress, ViewReader, lockstep, run, wave_views, waves
from .pca import exact_job, passes, randomized_job
from .quantize import QUANT_MODES, dequantize_layers, quantize_layers, seed_ranges, split_seed
from .report import prefix_sq_errors, summarize

METHODS = ("randomized", "exact")
REPORT_BLOCK = 64 << 20        #: bytes of float64 raw values the error report holds at once per task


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


def report_kernel(a: np.ndarray, lhat: np.ndarray, gram: np.ndarray, v: int, r: np.ndarray):
    """Error-report share of view v's raw block a (H·W, Lt·3) against the decoded layers
    lhat (H·W, C+1) of its subset and its weights r (C+1, Lt·3): (prefix squared errors,
    Σ a², max a, v if a holds a non-finite value else a large number)."""
    x, a2 = np.zeros((len(r), len(r))), 0.0
    step = max(1, REPORT_BLOCK // (8 * a.shape[1]))                   # texels in float64 at once
    for t in range(0, len(a), step):
        a64 = a[t:t + step].astype(np.float64)
        a2 += float(np.vdot(a64, a64))
        x += lhat[t:t + step].astype(np.float64).T @ (a64 @ r.T)
    bad = v if not math.isfinite(a2) and not np.all(np.isfinite(a)) else 1 << 62     # Σ a² is finite unless…
    return prefix_sq_errors(None, None, r, gram, x=x, a2=a2), a2, float(a.max()), bad


def report_add(x, y):
    """Combine two :func:`report_kernel` results."""
    return x[0] + y[0], x[1] + y[1], max(x[2], y[2]), min(x[3], y[3])


def compress_job(raw: RawBTF, subset_size: int = 3, components: int = 8, bits: int = 8,
                 method: str = "randomized", quant: str = "layer", power_iters: int = 2,
                 oversample: int = 8, seed: int = 0):
    """Job (:mod:`compress.passes`) of :func:`compress`: the PCA of every subset side by side,
    then the error report's pass; returns (tensors, metadata)."""
    check_options(bits, quant, components)
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, not {method!r}")
    v_count, lt, h, w = raw.shape
    groups = view_subsets(v_count, subset_size)
    c1 = components + 1
    out = Subsets(components, len(groups), h, w, v_count, lt, bits, quant)
    reader = ViewReader(raw)
    if method == "exact":
        jobs = [exact_job(reader, views, components) for views in groups]
    else:
        jobs = [randomized_job(reader, views, h * w, lt * 3, components, oversample, power_iters, seed + s)
                for s, views in enumerate(groups)]
    pcas = []
    for wave in waves([len(g) for g in groups], wave_views()):        # bounded state: a wave at a time
        pcas += yield from lockstep([jobs[s] for s in wave])
    for s, (views, (mean, us, vt)) in enumerate(zip(groups, pcas)):
        out.store(s, views, mean, us, vt)
    R, lhat = out.R, out.lhat

    # Error report: decode what the file holds (quantized L, float16 R) against the raw data.
    grams = [x.astype(np.float64).T @ x.astype(np.float64) for x in lhat]
    parts = yield [Pass(reader, [int(v) for v in views], report_kernel, shared=(lhat[s], grams[s]),
                        per=[(int(v), np.asarray(R[:, v], np.float64).reshape(c1, lt * 3)) for v in views],
                        reduce=report_add)
                   for s, views in enumerate(groups)]
    sq, sum_sq, peak, bad = functools.reduce(report_add, parts)
    if bad < v_count:
        raise FormatError(raw.path / "values" if raw.path else "raw BTF", f"view {bad} has non-finite values")

    encoder = {"method": method, "power_iters": power_iters, "oversample": oversample, "seed": seed}
    source = {"raw": raw.path.name if raw.path else None, **raw.meta.get("source", {})}
    return assemble(out.L, out.L_range, R, out.view_subset, raw.view_dirs, raw.light_dirs, sq, sum_sq,
                    max(peak, 0.0),
                    dict(components=components, subset_size=int(len(groups[0])), bits=bits, quant=quant,
                         sampling=raw.meta.get("sampling", {}), encoder=encoder, source=source))


def reads_of(raw: RawBTF, method: str = "randomized", power_iters: int = 2) -> int:
    """View reads :func:`compress_job` makes (its progress total)."""
    return raw.shape[0] * (passes(method, power_iters) + 1)


def compress(raw: RawBTF, subset_size: int = 3, components: int = 8, bits: int = 8,
             method: str = "randomized", quant: str = "layer", power_iters: int = 2,
             oversample: int = 8, seed: int = 0, progress: bool = True):
    """Compress an opened raw BTF. Returns (tensors, metadata) for :func:`packed.write_packed`.

    subset_size: views per PCA (1 .. V; V = all views at once).
    components: C, principal components per subset (the mean is layer 0).
    bits: 8 or 16 bits per stored L value. method: 'randomized' (streamed) or
    'exact' (full SVD of the whole subset matrix, as the seed).
    quant: 'layer' (per-layer ranges) or 'seed' (the thesis' fixed ×10 scheme).
    The passes run as Dask graphs on the active scheduler (:mod:`compress.passes`).
    """
    job = compress_job(raw, subset_size, components, bits, method, quant, power_iters, oversample, seed)
    with Progress(reads_of(raw, method, power_iters), "compress", progress) as bar:
        return run(job, bar)


def assemble(L, L_range, R, view_subset, view_dirs, light_dirs, sq, sum_sq, peak, info) -> tuple[dict, dict]:
    """(tensors, metadata) of a packed file from its quantized L, ranges, R, subset map and
    directions, the prefix squared errors ``sq``, the raw's Σ x² and peak, and ``info``
    (components, subset_size, bits, quant, sampling, encoder, source)."""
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
              "ratio_uint8": count / nbytes["payload"]}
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


def compress_file(raw_path, out_path, scheduler: str | None = None, **kw) -> dict:
    """Compress the raw BTF folder `raw_path` into the packed file `out_path`; returns the metadata.
    scheduler: address of a dask.distributed scheduler, or None for the local one."""
    from .passes import connect
    with connect(scheduler):
        raw = open_raw(raw_path)
        tensors, meta = compress(raw, **kw)
    packed.write_packed(Path(out_path), tensors, meta)
    return meta


def _dfmf_kernel(path, kw):
    from .dfmf import compress_dfmf
    return compress_dfmf(path, progress=False, **kw)


def _import_kernel(path, out):
    from mi_btf.formats import import_btf
    return str(import_btf(path, out, progress=False))


DFMF_OPTIONS = ("subset_size", "components", "bits", "quant")     #: the options a DFMF conversion takes


def input_kind(path) -> str:
    """'dfmf', 'zip' or 'raw' for an input of ``mi-btf compress``, by content."""
    path = Path(path)
    if path.is_file():
        with open(path, "rb") as f:
            head = f.read(5)
        if head == b"!DFMF":
            return "dfmf"
        if head.startswith(b"PK"):
            return "zip"
    return "raw"


def file_job(src, tmp_dir, expect, subset_size=3, **kw):
    """Job converting one input of ``mi-btf compress`` into (tensors, metadata): a raw folder
    by :func:`compress_job`; a DFMF .btf file straight from its factors (one task,
    :mod:`compress.dfmf`); a UBO2003 zip imported into a raw folder under `tmp_dir` (one
    task), then compressed. `subset_size` may be 'all'. expect(n): n more view reads to come.
    tmp_dir: an existing folder for the zip's temporary raw (on the output's disk)."""
    import shutil
    import tempfile
    kind = input_kind(src)
    if kind == "dfmf":
        from mi_btf.formats.bonn_btf import read_header
        n_views = len(read_header(src)["views"])
        size = _subset_size(src, subset_size, n_views)
        expect(n_views)
        opts = {k: v for k, v in kw.items() if k in DFMF_OPTIONS}
        [[out]] = yield [Pass(None, [0], _dfmf_kernel, shared=(str(src), {**opts, "subset_size": size}),
                            weight=n_views)]
        return out
    origin = src
    folder = Path(tempfile.mkdtemp(prefix=f".{Path(src).name}.import-", dir=tmp_dir)) if kind == "zip" else None
    try:
        if folder is not None:
            expect(1)
            [[src]] = yield [Pass(None, [0], _import_kernel, shared=(str(src), str(folder / "raw")))]
        raw = open_raw(src)
        size = _subset_size(origin, subset_size, raw.shape[0])
        expect(reads_of(raw, kw.get("method", "randomized"), kw.get("power_iters", 2)))
        return (yield from compress_job(raw, size, **kw))
    finally:
        if folder is not None:
            shutil.rmtree(folder, ignore_errors=True)


def _subset_size(src, size, n_views: int) -> int:
    size = n_views if size == "all" else int(size)
    if size > n_views:
        raise ValueError(f"--subset {size}: {src} has only {n_views} views (use 1..{n_views} or 'all')")
    return size


def compress_files(sources, outputs, scheduler: str | None = None, progress: bool = True, **kw) -> list[dict]:
    """Convert every input in `sources` (raw folders, DFMF .btf, UBO2003 .zip) into the packed
    file of the same index in `outputs`, all side by side on one scheduler (`scheduler`: a
    dask.distributed address, or None for the local one) with one progress bar. Each
    output is written as soon as its file is done; returns their metadata."""
    from .passes import connect
    outputs = [Path(o) for o in outputs]
    metas: list = [None] * len(sources)
    with connect(scheduler), Progress(0, "compress", progress) as bar:
        def expect(n):
            bar.bar.total += n
            bar.bar.refresh()

        def one(i):
            near = next(p for p in outputs[i].resolve().parents if p.is_dir())    # creates no folder
            tensors, meta = yield from file_job(sources[i], near, expect, **kw)
            packed.write_packed(outputs[i], tensors, meta)
            metas[i] = meta
        run(lockstep([one(i) for i in range(len(sources))]), bar)
    return metas
