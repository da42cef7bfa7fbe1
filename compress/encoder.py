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
from .quantize import QUANT_MODES, dequantize_layers, quantize_layers, quantize_r, quantize_step, seed_ranges, split_seed
from . import rate as rate_mod
from .rate import check_weighting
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
    quantized, L_range (C+1, S, 2), R (C+1, V, Lt, 3) float16 as the readers see it,
    view_subset (V,), and the decoded layers of each subset, lhat[s] (H·W, C+1) float32,
    for the error report. Version 2 also keeps R quantized (R_q uint8, R_range (C+1, V, 2));
    `step` (value units; one for all subsets, or (S,) one per subset) quantizes every layer
    with one step (:func:`compress.quantize.quantize_step`) instead of a range per layer, and
    R with the steps of :meth:`r_step`."""

    def __init__(self, components: int, n_sub: int, h: int, w: int, v_count: int, lt: int, bits: int,
                 quant: str, version: int = packed.VERSION, step: float | None = None):
        check_options(bits, quant, components)
        self.c1, self.lt, self.bits, self.quant = components + 1, lt, bits, quant
        self.version, self.step = version, step
        self.L = np.zeros((self.c1, n_sub, h, w), dtype=np.uint8 if bits == 8 else np.uint16)
        self.L_range = np.zeros((self.c1, n_sub, 2), dtype=np.float32)
        self.R = np.zeros((self.c1, v_count, lt, 3), dtype=np.float16)
        self.R_q = np.zeros((self.c1, v_count, lt, 3), dtype=np.uint8)
        self.R_range = np.zeros((self.c1, v_count, 2), dtype=np.float32)
        self.view_subset = np.zeros(v_count, dtype=np.int32)
        self.lhat = []
        self.coded = None          #: version 2: (coded tensors, the coding object), made once by assemble
        self.height = None         #: version 2 with parallax: (H, W) float32, estimated once by assemble

    def r_step(self, us, step):
        """(C+1,) R steps under rate control (:func:`compress.rate.r_steps`)."""
        from .rate import r_steps
        sigma2 = np.zeros(self.c1)
        sigma2[1:us.shape[1] + 1] = (np.asarray(us, np.float64) ** 2).sum(axis=0)
        return r_steps(sigma2, step)

    def store(self, s: int, views, mean, us, vt):
        """Quantize subset s (its views, texel mean (H·W,), U_kΣ_k (H·W, k), V_kᵀ (k, cols))
        into the tensors: L = [m | UΣ], R = [1; Vᵀ] (the thesis' split first for quant 'seed');
        layers beyond k are zero, in L and R."""
        c1, lt = self.c1, self.lt
        self.coded = self.height = None
        self.view_subset[views] = s
        k = us.shape[1]
        if self.quant == "seed":
            us, vt = split_seed(mean, us, vt)
        layers = np.zeros((c1, len(mean)))
        layers[0], layers[1:k + 1] = mean, us.T
        rmat = np.zeros((c1, len(views) * lt * 3))
        rmat[0], rmat[1:k + 1] = 1.0, vt
        step = None if self.step is None else float(np.broadcast_to(self.step, self.L.shape[1:2])[s])
        if step is not None:
            from .rate import layer_steps
            q, rng = quantize_step(layers, layer_steps(step, len(views) * lt * 3, c1), self.bits)
        else:
            q, rng = quantize_layers(layers, self.bits, seed_ranges(c1) if self.quant == "seed" else None)
        self.L[:, s] = q.reshape(self.L.shape[:1] + self.L.shape[2:])
        self.L_range[:, s] = rng
        if self.version >= 2:
            rstep = None if step is None else self.r_step(us, step)
            rq, rr = quantize_r(rmat.reshape(c1, len(views), lt * 3), step=rstep)
            self.R_q[:, views], self.R_range[:, views] = rq.reshape(c1, len(views), lt, 3), rr
            self.R[:, views] = packed.dequantize_r(self.R_q[:, views], rr)
        else:
            self.R[:, views] = rmat.reshape(c1, len(views), lt, 3).astype(np.float16)
        self.lhat.append(dequantize_layers(q, rng, self.bits).T)        # (H·W, C+1) float32


def report_kernel(a: np.ndarray, lhat: np.ndarray, gram: np.ndarray, v: int, r: np.ndarray, weight: float = 1.0):
    """Error-report share of view v's raw block a (H·W, Lt·3) against the decoded layers
    lhat (H·W, C+1) of its subset and its weights r (C+1, Lt·3): (prefix squared errors,
    Σ a², max a, v if a holds a non-finite value else a large number, (weight · the whole
    file's squared error, weight · Σ a²))."""
    x, a2 = np.zeros((len(r), len(r))), 0.0
    step = max(1, REPORT_BLOCK // (8 * a.shape[1]))                   # texels in float64 at once
    for t in range(0, len(a), step):
        a64 = a[t:t + step].astype(np.float64)
        a2 += float(np.vdot(a64, a64))
        x += lhat[t:t + step].astype(np.float64).T @ (a64 @ r.T)
    bad = v if not math.isfinite(a2) and not np.all(np.isfinite(a)) else 1 << 62     # Σ a² is finite unless…
    sq = prefix_sq_errors(None, None, r, gram, x=x, a2=a2)
    return sq, a2, float(a.max()), bad, np.array([weight * sq[-1], weight * a2])


def report_add(x, y):
    """Combine two :func:`report_kernel` results."""
    return x[0] + y[0], x[1] + y[1], max(x[2], y[2]), min(x[3], y[3]), x[4] + y[4]


def compress_job(raw: RawBTF, subset_size: int = 3, components: int | None = None, bits: int = 8,
                 method: str = "randomized", quant: str = "layer", power_iters: int = 2,
                 oversample: int = 8, seed: int = 0, version: int = packed.VERSION,
                 target_bytes: int | None = None, target_psnr: float | None = None, parallax=None,
                 deflate: str = "best", weighting: str = "values", expect=None, target_snr: float | None = None):
    """Job (:mod:`compress.passes`) of :func:`compress`: the PCA of every subset side by side,
    then the error report's pass; returns (tensors, metadata). expect(n): n more view reads
    to come than :func:`reads_of` counts (a rate control that raises its default cap)."""
    targets = {"target_bytes": target_bytes, "target_psnr": target_psnr, "target_snr": target_snr}
    rate = any(t is not None for t in targets.values())
    grow = rate and components is None
    if components is None:
        components = RATE_COMPONENTS if rate else 8
    check_options(bits, quant, components)
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, not {method!r}")
    if version not in packed.VERSIONS:
        raise ValueError(f"format version must be one of {packed.VERSIONS}, not {version}")
    if rate and (version < 2 or quant != "layer"):
        raise ValueError("--bytes, --psnr and --snr write version-2 files with quant 'layer'")
    if sum(t is not None for t in targets.values()) > 1:
        raise ValueError("give one of --bytes, --psnr and --snr")
    packed.check_deflate(deflate)
    check_weighting(weighting, target_bytes, target_snr)
    v_count, lt, h, w = raw.shape
    parallax = check_parallax(parallax, version, h, w)
    groups = view_subsets(v_count, subset_size)
    reader = ViewReader(raw)

    def pca_jobs(which, k):
        if method == "exact":
            return [exact_job(reader, groups[s], k, stats=rate) for s in which]
        return [randomized_job(reader, groups[s], h * w, lt * 3, k, oversample, power_iters, seed + s,
                               stats=rate) for s in which]

    def pcas_of(which, k):
        jobs, got = pca_jobs(which, k), []
        for wave in waves([len(groups[s]) for s in which], wave_views()):   # bounded state: a wave at a time
            got += yield from lockstep([jobs[j] for j in wave])
        return got

    pcas = yield from pcas_of(range(len(groups)), components)
    encoder = {"method": method, "power_iters": power_iters, "oversample": oversample, "seed": seed}
    source = {"raw": raw.path.name if raw.path else None, **raw.meta.get("source", {})}
    info = dict(subset_size=int(len(groups[0])), bits=bits, quant=quant, sampling=raw.meta.get("sampling", {}),
                encoder=encoder, source=source, version=version, parallax=parallax, deflate=deflate)
    if rate:
        most = min(RATE_COMPONENTS_MAX, RATE_FACTOR_BYTES // (8 * h * w * len(groups)))
        subs, first = _first_plan(raw, groups, pcas, bits, weighting, targets)
        while grow and components < most:
            full = _short_of_target(first, pcas, components, targets)
            if not full:
                break
            components = min(2 * components, most)
            if expect is not None:
                expect(sum(len(groups[s]) for s in full) * passes(method, power_iters))
            for s, pca in zip(full, (yield from pcas_of(full, components))):
                pcas[s] = pca
            subs, first = _first_plan(raw, groups, pcas, bits, weighting, targets)
        out = yield from _rate_controlled(raw, groups, pcas, info, targets, weighting, components, subs, first)
    else:
        out = Subsets(components, len(groups), h, w, v_count, lt, bits, quant, version)
        for s, (views, (mean, us, vt)) in enumerate(zip(groups, pcas)):
            out.store(s, views, mean, us, vt)
        info["components"] = components
    weights = rate_mod.subset_weights(weighting, raw.view_dirs, groups)
    sq, sum_sq, peak, (w_sq, w_sum_sq) = yield from report_job(raw, groups, out, weights)
    if target_snr is not None:          # what the file reached, measured as the target is set
        r = info["encoder"]["rate"]
        snr = rate_mod.subset_snr(subs[0], w_sq, w_sum_sq, subs[3]["noise"], r["subset_components"])
        r["snr_db"] = None if math.isinf(snr) else snr
    return assemble(out, raw.view_dirs, raw.light_dirs, sq, sum_sq, peak, info)


RATE_COMPONENTS = 48           #: components per subset the rate control chooses from at first (--components)
RATE_COMPONENTS_MAX = 192      #: the most the rate control raises that default to
RATE_FACTOR_BYTES = 4 << 30    #: and no higher than the subsets' factors U (float64, H·W × C each) fit in


def signal_noise(raw: RawBTF, groups, pcas, weights) -> tuple[float, np.ndarray]:
    """(Σ_s w_s ‖A_s‖², (S,) w_s Σ_{v ∈ s} noise_v): the raw's weighted signal energy, from
    each subset's centred energy E_s and texel means m_s (‖A_s‖² = E_s + n_s ‖m_s‖², n_s its
    columns), and each subset's weighted noise energy (:attr:`mi_btf.raw.RawBTF.noise`; 0
    where the raw does not know it)."""
    lt = raw.shape[1]
    noise = raw.noise
    signal = sum(wt * (energy + len(views) * lt * 3 * float(np.dot(m, m)))
                 for views, (m, _, _, (energy, _)), wt in zip(groups, pcas, weights))
    per = (np.zeros(len(groups)) if noise is None
           else np.array([wt * noise[views].sum() for views, wt in zip(groups, weights)]))
    return float(signal), per


def _first_plan(raw, groups, pcas, bits: int, weighting: str, targets: dict):
    """(([rate.Subset] of the PCAs `pcas` of the subsets `groups`, values in the BTF, peak,
    the other arguments of :func:`compress.rate.plan`), the plan of those subsets for the
    `targets` by the entropy estimate alone)."""
    from . import rate
    v_count, lt, h, w = raw.shape
    weights = rate.subset_weights(weighting, raw.view_dirs, groups)
    subs = [rate.Subset(views, m, us, vt, energy, lt, bits, wt, (h, w))
            for views, (m, us, vt, (energy, _)), wt in zip(groups, pcas, weights)]
    signal, noise = signal_noise(raw, groups, pcas, weights)
    subsets = (subs, v_count * lt * h * w * 3, max(p for *_, (_, p) in pcas),     # rate.plan's order
               {**targets, "signal": signal, "noise": noise})
    return subsets, _plan(subsets, 0)


def _plan(subsets, fixed: int) -> dict:
    """:func:`compress.rate.plan` of the `subsets` of :func:`_first_plan` with `fixed` bytes
    besides layers and weights."""
    from . import rate
    subs, count, peak, kw = subsets
    return rate.plan(subs, count, peak, fixed, **kw)


def _short_of_target(p: dict, pcas, cap: int, targets: dict) -> list[int]:
    """The subsets that hold all `cap` components their PCA could give in the plan `p`
    (:func:`_first_plan`) where it falls short of its target (predicts fewer than BYTES_FILL
    of the bytes, or a lower PSNR or SNR); [] where the plan meets it or no subset is at the cap."""
    from . import rate
    if targets["target_bytes"] is not None:
        met = p["bytes"] >= rate.BYTES_FILL * targets["target_bytes"]
    elif targets["target_psnr"] is not None:
        met = p["psnr"] >= targets["target_psnr"] + rate.PSNR_MARGIN
    else:
        met = p["snr"] >= targets["target_snr"] + rate.PSNR_MARGIN
    if met:
        return []
    return [s for s, (k, (_, us, _, _)) in enumerate(zip(p["ks"], pcas)) if k >= cap and us.shape[1] >= cap]


def report_job(raw: RawBTF, groups, out: Subsets, weights=None):
    """Job of the error report: decode what the file holds (quantized L, R as the readers see
    it) against the raw data; returns (prefix squared errors, Σ x², peak, (Σ w e², Σ w x²)
    of the whole file with each subset's values weighted by its entry of `weights`, 1 if
    None)."""
    v_count, lt = raw.shape[:2]
    c1, R, lhat = out.c1, out.R, out.lhat
    weights = np.ones(len(groups)) if weights is None else weights
    grams = [x.astype(np.float64).T @ x.astype(np.float64) for x in lhat]
    parts = yield [Pass(ViewReader(raw), [int(v) for v in views], report_kernel, shared=(lhat[s], grams[s]),
                        per=[(int(v), np.asarray(R[:, v], np.float64).reshape(c1, lt * 3), float(weights[s]))
                             for v in views],
                        reduce=report_add)
                   for s, views in enumerate(groups)]
    sq, sum_sq, peak, bad, weighted = functools.reduce(report_add, parts)
    if bad < v_count:
        raise FormatError(raw.path / "values" if raw.path else "raw BTF", f"view {bad} has non-finite values")
    return sq, sum_sq, max(peak, 0.0), tuple(weighted)


def _rate_controlled(raw, groups, pcas, info, targets: dict, weighting, cap: int, subsets, first):
    """Subsets filled as :func:`compress.rate.plan` chooses for the target, with the byte
    estimate corrected (up to six plans, the first `first` of `subsets`, both from
    :func:`_first_plan`) by the size the coded file actually has; the largest file within
    the target is kept. `cap`: the most components a subset could get. A job, so that it
    composes with the others, though it reads nothing."""
    from . import rate
    v_count, lt, h, w = raw.shape
    bits = info["bits"]
    target_bytes = targets["target_bytes"]
    fixed, best = 0, None
    for attempt in range(6):
        p = first if attempt == 0 else _plan(subsets, fixed)
        c = max(p["ks"])
        out = Subsets(c, len(groups), h, w, v_count, lt, bits, "layer", 2, step=np.array(p["steps"]))
        for s, (views, (mean, us, vt, _)) in enumerate(zip(groups, pcas)):
            k = p["ks"][s]
            out.store(s, views, mean, us[:, :k], vt[:k])
        chosen = {"components": c, "encoder": {**info["encoder"], "rate": {
            "step": p["step"], "lambda": p["lambda"], "target_bytes": target_bytes,
            "target_psnr": targets["target_psnr"], "r_scale": rate.R_SCALE,
            "subset_components": [int(k) for k in p["ks"]], "weighting": weighting, "cap": int(cap),
            **({"target_snr": targets["target_snr"], "noise": float(subsets[3]["noise"].sum())}
               if targets["target_snr"] is not None else {})}}}
        if target_bytes is None:
            best = (out, chosen)
            break
        size = file_size(out, raw.view_dirs, raw.light_dirs, info | chosen)
        if size <= target_bytes and (best is None or size > best[2]):
            best = (out, chosen, size)
        if rate.BYTES_FILL * target_bytes <= size <= target_bytes:
            break
        fixed += size - p["bytes"]                   # what the entropy estimate missed, either way
    if best is None:
        raise ValueError(f"no configuration of this raw BTF fits in {target_bytes} bytes")
    info.update(best[1])
    out = best[0]
    return out
    yield                                                             # a generator: a job without passes


def file_size(out: Subsets, view_dirs, light_dirs, info) -> int:
    """Bytes of the version-2 file these subsets make, at most: its error report is stood in
    for by one of the same shape whose every float has the longest JSON form a float can have."""
    tensors, meta = assemble(out, view_dirs, light_dirs, np.full(out.c1, 1 / 3), 1 / 3, 1 / 3, info)
    meta["error_report"] = _longest(meta["error_report"])
    return 8 + len(packed.v2_header(tensors, meta)) + sum(len(x) for x in tensors.values())


LONGEST_FLOAT = -1.2345678901234567e-100      #: 24 characters in JSON: no float is longer


def _longest(v):
    """`v` (JSON data) with every float replaced by LONGEST_FLOAT (and None, an exact PSNR,
    which is shorter, kept)."""
    if isinstance(v, dict):
        return {k: _longest(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_longest(x) for x in v]
    return LONGEST_FLOAT if isinstance(v, float) else v


def reads_of(raw: RawBTF, method: str = "randomized", power_iters: int = 2) -> int:
    """View reads :func:`compress_job` makes (its progress total)."""
    return raw.shape[0] * (passes(method, power_iters) + 1)


def compress(raw: RawBTF, subset_size: int = 3, components: int | None = None, bits: int = 8,
             method: str = "randomized", quant: str = "layer", power_iters: int = 2,
             oversample: int = 8, seed: int = 0, progress: bool = True, version: int = packed.VERSION,
             target_bytes: int | None = None, target_psnr: float | None = None, parallax=None,
             deflate: str = "best", weighting: str = "values", target_snr: float | None = None):
    """Compress an opened raw BTF. Returns (tensors, metadata) for :func:`packed.write_packed`.

    subset_size: views per PCA (1 .. V; V = all views at once).
    components: C, principal components per subset (the mean is layer 0); default 8, or
    with a target the most any subset may get (48).
    bits: 8 or 16 bits per stored L value. method: 'randomized' (streamed) or
    'exact' (full SVD of the whole subset matrix, as the seed).
    quant: 'layer' (per-layer ranges) or 'seed' (the thesis' fixed ×10 scheme).
    version: packed format version written (2: deflate-coded, 8-bit R; 1: as mi-btf 0.1).
    target_bytes / target_psnr / target_snr: rate control (:mod:`compress.rate`): the step
    and the component count of every subset chosen for at most this many file bytes, or at
    least this PSNR (dB), or at least this SNR (dB, :func:`compress.rate.snr_of`: against
    the raw's signal, its own noise, where ``btf.json`` records it, not counted as error).
    weighting: what a byte or SNR target weighs (:data:`compress.rate.WEIGHTINGS`):
    ``values``, the squared error of every measured value alike (the PSNR against the raw),
    or ``views``, each view's by cos θ_view, its share of a rendered surface.
    parallax: True to estimate every texel's height from the compressed factors
    (:func:`compress.parallax.estimate_height_map`), or an (H, W) height map (tile widths, e.g. a
    measured one) to store as it is, so that decoders correct the parallax between the views
    they blend (version 2, docs/format.md §3.9); False for none; None (default): True for
    version 2, False for version 1.
    deflate: version 2 stream coder, ``best`` (zopfli, the smallest file) or ``fast`` (zlib
    level 9) (:func:`mi_btf.packed.zlib_stream`); decoders read either.
    The passes run as Dask graphs on the active scheduler (:mod:`compress.passes`).
    """
    with Progress(reads_of(raw, method, power_iters), "compress", progress) as bar:
        job = compress_job(raw, subset_size, components, bits, method, quant, power_iters, oversample, seed,
                           version, target_bytes, target_psnr, parallax, deflate, weighting, expect=bar.expect,
                           target_snr=target_snr)
        return run(job, bar)


def assemble(out: Subsets, view_dirs, light_dirs, sq, sum_sq, peak, info) -> tuple[dict, dict]:
    """(tensors, metadata) of a packed file from the filled subsets `out`, the directions,
    the prefix squared errors ``sq``, the raw's Σ x² and peak, and ``info`` (components,
    subset_size, bits, quant, sampling, encoder, source, version). Version 2 tensors are
    coded (:func:`mi_btf.packed.code_tensors`); the report's byte counts are what the file
    holds."""
    L = out.L
    c1, n_sub, h, w = L.shape
    v_count, lt = out.R.shape[1:3]
    version = info.get("version", packed.VERSION)
    components = info["components"]
    view_tri, light_tri = triangulate(view_dirs), triangulate(light_dirs)
    tensors = {"L": L, "L_range": out.L_range, "R": out.R, "view_subset": out.view_subset,
               "view_dirs": np.asarray(view_dirs, np.float32), "light_dirs": np.asarray(light_dirs, np.float32),
               **packed.tables_of("view", view_tri), **packed.tables_of("light", light_tri)}
    extra = {}
    if version >= 2:
        factor = preview_factor(h, w)
        tensors.update(R=out.R_q, R_range=out.R_range, preview=preview_layer(L[0], factor))
        if info.get("parallax", False) is not False:           # True or a map (check_parallax)
            tensors["parallax_height"] = parallax_height(out, view_dirs, h, w, info["parallax"])
        if out.coded is None:               # rate control sized the file already: the same bytes
            from .rate import layer_levels
            out.coded = packed.code_tensors(tensors, info.get("deflate", "best"), layer_levels(L))
        coded, coding = out.coded
        chunks = coding["chunks"]
        nbytes = {"L": sum(chunks["layers"][0::2]), "R": sum(chunks["layers"][1::2])}
        nbytes["payload"] = sum(len(x) for x in coded.values())
        extra = {"r_bits": packed.R_BITS, "preview_factor": factor,
                 "triangles": {"view": len(view_tri.planes), "light": len(light_tri.planes)},
                 "coding": coding}
        tensors = coded
    else:
        nbytes = {"L": L.nbytes, "R": out.R.nbytes}
        nbytes["payload"] = sum(t.nbytes for t in tensors.values())
    nbytes["tables"] = nbytes["payload"] - nbytes["L"] - nbytes["R"]
    count = v_count * lt * h * w * 3
    prefix = summarize(sq, count, sum_sq, peak)
    report = {**prefix[-1], "prefix": prefix, "peak": peak, "values": count,
              "bytes": nbytes, "ratio_float32": count * 4 / nbytes["payload"],
              "ratio_uint8": count / nbytes["payload"]}
    del report["components"]
    meta = {
        "format": packed.FORMAT, "version": version,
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
        **extra,
    }
    return tensors, meta


def check_parallax(parallax, version: int, h: int, w: int):
    """The `parallax` option checked: False, True, or an (H, W) float32 height map (None: True
    for version 2, which can store a height, False for version 1)."""
    if parallax is None:
        parallax = version >= 2
    if parallax is False:
        return False
    if version < 2:
        raise ValueError("--parallax writes version-2 files (version 1 has no height)")
    if parallax is True:
        return True
    a = np.asarray(parallax, np.float32)
    if a.shape != (h, w) or not np.all(np.isfinite(a)) or np.abs(a).max() > packed.MAX_HEIGHT:
        raise ValueError(f"a height map must be ({h}, {w}) finite values within ±{packed.MAX_HEIGHT} tile widths")
    return a


def parallax_height(out: Subsets, view_dirs, h: int, w: int, given=True) -> np.ndarray:
    """(H, W) float32 parallax height: `given` (an (H, W) map) as it is, or for True the
    height of every texel estimated once from what the filled subsets `out` hold
    (:func:`compress.parallax.estimate_height_map`, around the tile's single height)."""
    from .parallax import alignment_views, estimate_height_map, view_images
    if given is not True:
        return np.asarray(given, np.float32)
    if out.height is None:
        views = alignment_views(view_dirs)
        out.height = estimate_height_map(view_images(out.lhat, out.R, out.view_subset, views),
                                         np.asarray(view_dirs)[views], h, w).astype(np.float32)
    return out.height


def preview_factor(h: int, w: int) -> int:
    """Version 2: the preview's downsampling factor, 4 (1/16 of the mean layer's texels),
    less for grids under 4 texels a side."""
    f = 4
    while f > 1 and min(h, w) < f:
        f //= 2
    return f


def preview_layer(q0: np.ndarray, f: int) -> np.ndarray:
    """(S, ⌈H/f⌉, ⌈W/f⌉) preview of the quantized mean layer q0 (S, H, W): the rounded mean
    of each f × f block (blocks cut by the edge average the texels they hold); it decodes
    with L_range[0] like L[0]."""
    s, h, w = q0.shape
    ph, pw = -(-h // f), -(-w // f)
    acc = np.zeros((s, ph, pw))
    cnt = np.zeros((ph, pw))
    rows, cols = np.arange(h) // f, np.arange(w) // f
    np.add.at(acc, (slice(None), rows[:, None], cols[None, :]), q0.astype(np.float64))
    np.add.at(cnt, (rows[:, None], cols[None, :]), 1.0)
    return np.rint(acc / cnt).astype(q0.dtype)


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


DFMF_OPTIONS = ("subset_size", "components", "bits", "quant", "version", "parallax", "deflate")     #: the options a DFMF conversion takes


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
    if kw.pop("snr_default", False) and kind == "dfmf":     # the default target: a DFMF file keeps its fixed C
        kw.update(target_snr=None, weighting="values")
    check_weighting(kw.get("weighting", "values"), kw.get("target_bytes"), kw.get("target_snr"))
    if kind == "dfmf":
        from mi_btf.formats.bonn_btf import read_header
        n_views = len(read_header(src)["views"])
        size = _subset_size(src, subset_size, n_views)
        if any(kw.get(t) is not None for t in ("target_bytes", "target_psnr", "target_snr")):
            raise ValueError(f"{src}: --bytes, --psnr and --snr need a raw BTF; a DFMF file converts from its "
                             "factors at a fixed --components (or import it with 'mi-btf import' first)")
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
        return (yield from compress_job(raw, size, expect=expect, **kw))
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
        def one(i):
            near = next(p for p in outputs[i].resolve().parents if p.is_dir())    # creates no folder
            tensors, meta = yield from file_job(sources[i], near, bar.expect, **kw)
            packed.write_packed(outputs[i], tensors, meta)
            metas[i] = meta
        run(lockstep([one(i) for i in range(len(sources))]), bar)
    return metas
