r"""Bonn DFMF ``.btf`` → packed file straight from the file's own factors.

A DFMF file (colour model 0) already stores each channel as a low-rank product,
:math:`D_c = U_c (SV)_c^\top` (angular rows × texels). The per-texel matrix of one
view subset (texels × (view, light, RGB) columns, the arrangement of
:mod:`compress.pca`) is then

.. math::  M_s = A\,B_s, \qquad A = [(SV)_0 \mid (SV)_1 \mid (SV)_2] \;(\text{texels} × K),

with :math:`B_s` (K × columns) holding the rows of :math:`U_c` of the subset's (view,
light) pairs in the block of channel c (times cos θ_light when the file's data lacks
it). With the column mean μ of :math:`B_s`, the texel mean is m = A μ, and with the
thin QR factorisations :math:`A = Q_a R_a` and :math:`(B_s - μ 1^\top)^\top = Q_b R_b`

.. math::  M_s - m 1^\top = Q_a\,(R_a R_b^\top)\,Q_b^\top = (Q_a U')\,Σ\,(Q_b V')^\top

from the SVD :math:`R_a R_b^\top = U' Σ V'^\top` of a K × K matrix: the exact PCA of
:func:`compress.pca.pca_exact`, at a cost that scales with the factor sizes
(texels · K², columns · K²), never with texels × directions. Quantization is the
encoder's. The error report is the factors' too: with G = AᵀA, ‖A b_v‖² = Σ b_v ∘ (G b_v),
and its cross terms are (L̂ᵀA) b_v Rᵀ; only the PSNR peak, the largest raw value, needs
the values themselves, decoded view by view in bounded float32 blocks, nothing written to disk.
Colour model 11 is not linear in its factors and is refused (import it first).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from mi_btf import packed
from mi_btf.formats.bonn_btf import BLOCK_BYTES, header_dirs, read_header
from mi_btf.raw import FormatError

from .encoder import Subsets, assemble, check_options, check_parallax, view_subsets
from .report import prefix_sq_errors


def _factors(path, hd):
    """[(U (rows × k), SV (texels × k))] float64 per channel, memory-mapped then copied."""
    mm = np.memmap(path, np.uint8, "r")
    out = []
    rows, cols = len(hd["views"]) * len(hd["lights"]), hd["width"] * hd["height"]
    for c, f in enumerate(hd["factors"]):
        dt = np.dtype(f["dtype"]).newbyteorder("<")
        u = np.frombuffer(mm, dt, count=rows * f["k"], offset=f["U"]).reshape(rows, f["k"])
        sv = np.frombuffer(mm, dt, count=cols * f["k"], offset=f["SV"]).reshape(cols, f["k"])
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(sv))):
            raise FormatError(path, f"channel {c}: non-finite factor values")
        out.append((u.astype(np.float64), sv.astype(np.float64)))
    return out


def compress_dfmf(path, subset_size: int = 3, components: int | None = 8, bits: int = 8, quant: str = "layer",
                  version: int = packed.VERSION,
                  progress: bool = True, parallax=None, deflate: str = "best"):
    """Compress a DFMF file (colour model 0) without a raw BTF. Returns (tensors, metadata)
    for :func:`mi_btf.packed.write_packed`; arguments as :func:`compress.compress`. BLAS runs
    on one thread (:func:`compress.passes.one_blas_thread`), so the bytes are the same
    wherever it runs."""
    from .passes import one_blas_thread
    with one_blas_thread():
        return _compress_dfmf(path, subset_size, 8 if components is None else components, bits, quant,
                              version, progress, parallax, deflate)


def _compress_dfmf(path, subset_size, components, bits, quant, version, progress, parallax=None, deflate="best"):
    path = Path(path)
    check_options(bits, quant, components)
    packed.check_deflate(deflate)
    hd = read_header(path)
    if hd["colour_model"] != 0:
        raise FormatError(path, f"colour model {hd['colour_model']} is not linear in its factors; convert it "
                                "with 'mi-btf import' and compress the raw BTF")
    vd, ld = header_dirs(path, hd)
    v_count, lt, h, w = len(vd), len(ld), hd["height"], hd["width"]
    parallax = check_parallax(parallax, version, h, w)
    fac = _factors(path, hd)
    cos_l = np.ones(lt) if hd["cosine_in_data"] else ld[:, 2].astype(np.float64)
    ks = [u.shape[1] for u, _ in fac]
    off = np.concatenate([[0], np.cumsum(ks)])
    kk = int(off[-1])
    A = np.concatenate([sv for _, sv in fac], axis=1)                       # (texels, K)
    qa, ra = np.linalg.qr(A)

    def b_of(views):
        """B for the given views: (K, len(views) · Lt · 3), columns (view, light, RGB)."""
        b = np.zeros((kk, len(views), lt, 3))
        for c, (u, _) in enumerate(fac):
            rows = (np.asarray(views)[:, None] * lt + np.arange(lt)).ravel()
            b[off[c]:off[c + 1], :, :, c] = (u[rows] * np.tile(cos_l, len(views))[:, None]).T.reshape(
                ks[c], len(views), lt)
        return b.reshape(kk, -1)

    groups = view_subsets(v_count, subset_size)
    n_sub, c1 = len(groups), components + 1
    out = Subsets(components, n_sub, h, w, v_count, lt, bits, quant, version)
    bar = tqdm(total=n_sub + v_count, desc=f"compress {path.name}", unit="step", disable=not progress, leave=False)
    for s, views in enumerate(groups):
        b = b_of(views)
        mu = b.mean(axis=1)
        mean = A @ mu
        qb, rb = np.linalg.qr((b - mu[:, None]).T)
        us_, sig, vst = np.linalg.svd(ra @ rb.T)
        k = min(components, len(sig))
        out.store(s, views, mean, (qa @ us_[:, :k]) * sig[:k], vst[:k] @ qb.T)
        bar.update(1)
    view_subset, R, lhat = out.view_subset, out.R, out.lhat

    # Error report from the factors: the raw block of view v is A b_v, so with G = AᵀA and
    # M_s = L̂_sᵀ A (both small) ‖A b_v‖² = Σ b_v ∘ (G b_v) and L̂ᵀ (A b_v) rᵀ = M_s b_v rᵀ; only
    # the PSNR peak, max A b_v, needs the values themselves (float32, in texel blocks).
    sq = np.zeros(c1)
    sum_sq, peak = 0.0, 0.0
    step = max(1, BLOCK_BYTES // (lt * 3 * 8))
    grams = [x.astype(np.float64).T @ x.astype(np.float64) for x in lhat]
    gram_a = A.T @ A
    ms = [x.astype(np.float64).T @ A for x in lhat]
    a32 = A.astype(np.float32)
    for v in range(v_count):
        s = int(view_subset[v])
        b = b_of([v])
        r = np.asarray(R[:, v], dtype=np.float64).reshape(c1, lt * 3)
        a2 = float(np.sum(b * (gram_a @ b)))
        x = (ms[s] @ b) @ r.T
        b32 = b.astype(np.float32)
        for t in range(0, h * w, step):
            peak = max(peak, float((a32[t:t + step] @ b32).max()))
        sq += prefix_sq_errors(None, None, r, grams[s], x=x, a2=a2)
        sum_sq += a2
        bar.update(1)
    bar.close()
    info = dict(components=components, subset_size=int(len(groups[0])), bits=bits, quant=quant, version=out.version,
                parallax=parallax, deflate=deflate,
                sampling={}, encoder={"method": "exact", "power_iters": 0, "oversample": 0, "seed": 0},
                source={"kind": "bonn-dfmf", "file": path.name, "conversion": "from the factors",
                        "colour_model": 0, "cosine_in_data": hd["cosine_in_data"],
                        "rgb_scale": hd["rgb_scale"].tolist(), "setup": hd["strings"][0]})
    return assemble(out, vd, ld, sq, sum_sq, peak, info)


def compress_dfmf_file(path, out_path, **kw) -> dict:
    """:func:`compress_dfmf` into the packed file `out_path`; returns the metadata."""
    tensors, meta = compress_dfmf(path, **kw)
    packed.write_packed(Path(out_path), tensors, meta)
    return meta
