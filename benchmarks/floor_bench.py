"""What limits a compressed file's render against its raw's: the raw's noise, or the model?

``mi-btf compare`` renders the comparison card from the packed file and from the raw it was
made from. Where the two differ by more than the raw's own sampling noise, the difference
is the compression's; this benchmark splits it. Per material (64² raws at --spp, and a twin
raw with another sampling seed), the comparison card (scenes/sample_card.xml, 45° views) and
the preview sphere (every view), 256², 32 spp, cosine sampling (every source traces the same
paths), each against the raw's render:

- the twin raw: the render noise floor, σ² = ‖raw − twin‖² / 2 per pixel;
- the default file of the Python API (``compress_file`` with no options: subsets of 3, C = 8,
  8 bits, its height; the command line now defaults to an SNR target);
- the per-texel PCA of the same subsets in float64, unquantized, at C = 8, 16 and 32: the
  model's own error at each size; and of subsets of one view at C = 16 and 32 (each view
  its own basis, 3× the layers at equal C);
- the same at C = 8 with every column (view, light, channel) divided by its RMS before the
  SVD and multiplied back in R (a relative error measure; R[0] = 1 kept);
- local PCA (after Müller et al. 2003): the texels of each subset in 4 k-means clusters of
  their first 16 principal coordinates, C = 8 per cluster (4× the R weights);
- the files of ``compress --weight views --bytes N`` with N = :data:`BYTES_FACTOR` times the
  default file's bytes, with subsets of one view (``--subset 1``) and with the default
  subsets of 3 and up to 96 components each (``-C 96``; without -C the rate control raises
  its cap of 48 while N needs more): what a file that renders close to the raw costs.

Every raw-like source is rendered with the default file's parallax height, so that all of
them interpolate as the file does. Reported: PSNR against the raw's render (peak = its
largest value) and against the noise-free raw, estimated as ‖c − raw‖² − σ². Results:
benchmarks/results/floor.{json,md}.

Usage: python benchmarks/floor_bench.py [--materials embossed,leather] [--spp 64]
"""
import argparse
import math
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import parse_args, save, table  # noqa: E402
from rate_bench import db, raw_of  # noqa: E402
from weighting_bench import RES, SPP, SCENES, renders  # noqa: E402

SUBSET = 3          #: views per PCA subset, as the default file
CLUSTERS = 4        #: texel clusters of the local PCA
FEATURES = 16       #: principal coordinates the clusters are fitted on
BYTES_FACTOR = 6    #: the byte target of the large files, in default files


def reconstruct(raw, model: str, k: int, subset: int = SUBSET):
    """Decode of `raw` by `model` with k components per subset of `subset` views: ``pca`` (A ≈ m 1ᵀ + U_k Σ_k
    V_kᵀ), ``relative`` (the SVD of (A − m 1ᵀ) D⁻¹, D the column RMS of A, then V_kᵀ D) or
    ``local`` (:data:`CLUSTERS` texel clusters, one PCA each). Returns the (V, Lt, H, W, 3)
    float32 decode, Σ (decode − A)² and max A, from the same single read of the data."""
    from scipy.cluster.vq import kmeans2

    from compress.encoder import view_subsets
    v_count, lt, h, w = raw.shape
    out = np.empty((v_count, lt, h, w, 3), np.float32)
    sse, peak = 0.0, -math.inf
    for views in view_subsets(v_count, subset):
        a = np.hstack([raw.view_block(v) for v in views]).astype(np.float64)       # (H·W, n·Lt·3)
        m = a.mean(axis=1, keepdims=True)
        b = a - m
        d = np.sqrt((a ** 2).mean(axis=0)) + 1e-30 if model == "relative" else np.ones(a.shape[1])
        u, s, vt = np.linalg.svd(b / d, full_matrices=False)
        if model == "local":
            _, labels = kmeans2(u[:, :FEATURES] * s[:FEATURES], CLUSTERS, iter=30, minit="++", seed=0)
            rec = np.empty_like(a)
            for c in np.unique(labels):
                rows = labels == c
                uc, sc, vc = np.linalg.svd(b[rows], full_matrices=False)
                rec[rows] = m[rows] + (uc[:, :k] * sc[:k]) @ vc[:k]
        elif model in ("pca", "relative"):
            rec = m + (u[:, :k] * s[:k]) @ (vt[:k] * d)
        else:
            raise ValueError(model)
        sse += float(((rec - a) ** 2).sum())
        peak = max(peak, float(a.max()))
        for j, v in enumerate(views):
            out[v] = rec[:, j * lt * 3:(j + 1) * lt * 3].reshape(h, w, lt, 3).transpose(2, 0, 1, 3)
    return out, sse, peak


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--materials", default="embossed,leather")
    ap.add_argument("--spp", type=int, default=64, help="samples per texel of the raws")
    a = parse_args(ap)
    from compress import compress_file
    from mi_btf.env import set_variant
    from mi_btf.raw import open_raw, write_raw
    set_variant()
    tmp = Path(tempfile.mkdtemp())
    models = [("PCA C = 8 (float)", "pca", 8, SUBSET), ("PCA C = 16 (float)", "pca", 16, SUBSET),
              ("PCA C = 32 (float)", "pca", 32, SUBSET),
              ("PCA C = 16, subsets of 1 view (float)", "pca", 16, 1),
              ("PCA C = 32, subsets of 1 view (float)", "pca", 32, 1),
              ("relative PCA C = 8 (float)", "relative", 8, SUBSET),
              (f"local PCA, {CLUSTERS} clusters, C = 8 (float)", "local", 8, SUBSET)]
    rows = []
    for mat in a.materials.split(","):
        raw_path, twin_path = raw_of(mat, 64, a.spp), raw_of(mat, 64, a.spp, seed=1)
        default = tmp / f"{mat}.btfz"
        meta = compress_file(raw_path, default, progress=False, deflate="fast")
        raw = open_raw(raw_path)
        ref = renders(raw_path, default)
        twin = renders(twin_path, default)
        peak = {s: float(ref[s].max()) for s in SCENES}
        noise = {s: float(np.mean((twin[s].astype(np.float64) - ref[s]) ** 2)) / 2 for s in SCENES}

        def row(label, img, nbytes=None, value_psnr=None):
            r = {"material": mat, "source": label, "bytes": nbytes, "value_psnr": value_psnr}
            for s in SCENES:
                sq = float(np.mean((img[s].astype(np.float64) - ref[s]) ** 2))
                r[f"{s}_psnr"] = db(peak[s], sq, 1)
                r[f"{s}_clean"] = db(peak[s], sq - noise[s], 1)     # the twin's own row: σ², the noise floor
            rows.append(r)
            print(f"  {mat}, {label}: card {r['card_psnr']:.2f} dB, sphere {r['sphere_psnr']:.2f} dB", file=sys.stderr)

        row("twin raw", twin)
        row("default file (C = 8, 8-bit)", renders(default), default.stat().st_size, meta["error_report"]["psnr_db"])
        for label, model, k, subset in models:
            rec, sse, vpeak = reconstruct(raw, model, k, subset)
            vpsnr = db(vpeak, sse, rec.size)
            folder = write_raw(tmp / f"{mat}_{model}{k}.raw", rec, raw.view_dirs, raw.light_dirs, store="npy")
            del rec
            row(label, renders(folder, default), None, vpsnr)
            shutil.rmtree(folder)
        for flags, kw in (("--subset 1", {"subset_size": 1}), ("-C 96", {"components": 96})):
            big = tmp / f"{mat}_big.btfz"
            meta = compress_file(raw_path, big, progress=False, deflate="fast", weighting="views",
                                 target_bytes=BYTES_FACTOR * default.stat().st_size, **kw)
            row(f"file: {flags} --weight views --bytes {BYTES_FACTOR}× default", renders(big), big.stat().st_size,
                meta["error_report"]["psnr_db"])
    cols = [("material", "material", "s"), ("source", "source", "s"), ("bytes", "file bytes", "d"),
            ("value_psnr", "PSNR over values (dB)", ".2f"),
            ("card_psnr", "card vs raw (dB)", ".2f"), ("card_clean", "card vs noise-free raw (dB)", ".2f"),
            ("sphere_psnr", "sphere vs raw (dB)", ".2f"), ("sphere_clean", "sphere vs noise-free raw (dB)", ".2f")]
    text = (f"What limits a file's render against its raw's (64² raws at {a.spp} spp; renders {RES}², {SPP} spp, "
            "cosine sampling, every source with the default file's parallax height). \"vs noise-free raw\": "
            "the squared error less the raw's render noise σ² = ‖raw − twin‖² / 2; on the twin raw's row it is "
            "the noise floor itself, PSNR at σ; inf: a difference within that noise estimate. Float rows: "
            f"the model without quantization or coding, subsets of {SUBSET} views unless named. The last two rows "
            "are packed files (version 2, --deflate fast) whose configuration the rate control chose for "
            f"{BYTES_FACTOR}× the default file's bytes:\n\n{table(rows, cols)}")
    save("floor", rows, text)


if __name__ == "__main__":
    main()
