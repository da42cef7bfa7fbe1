"""Quality per byte: the seed configuration (format version 1) against rate control (version 2)
at equal file bytes, per material, on low-noise raws, against the raw and the ground truth.

For every material a raw BTF is rendered at --spp samples per texel (cached under
out/bench/), plus, with --twin, a second one with another sampling seed: the noise floor of a
raw is σ = RMS(A − B) / √2, and the error of a decode c against the (noise-free) ground truth
follows from E‖c − B‖² = E‖c − GT‖² + σ² (c made from A, B independent of it).
Then: the seed configuration (subsets of 3, exact SVD, the thesis' ×10 quantization, C = 8,
version 1) gives the byte count N; ``compress --bytes N`` (version 2) the new file. The
quality-per-byte curve of each: the seed configuration's prefixes, and rate control at
N / 4 … 2 N (--scales). Results: benchmarks/results/rate{res}.{json,md} and
renders/compress_psnr_vs_bytes.png (64²; other sizes compress_psnr_vs_bytes_{res}.png).

Usage: python benchmarks/rate_bench.py [--materials cloth,stone,embossed,leather] [--res 64]
       [--spp 64] [--twin] [--scales 0.25,0.5,1,2] [--deflate best|fast] [--merge]
"""
import argparse
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import CACHE, RESULTS, ROOT, parse_args, save, table  # noqa: E402

SEED = dict(subset_size=3, components=8, method="exact", quant="seed", version=1)
SCALES = (0.25, 0.5, 1.0, 2.0)


def raw_of(material, res, spp, seed=0, sampling="ubo2003") -> Path:
    """The raw of sample `material` at res², spp, sampling seed and direction set, synthesised
    once and cached under out/bench/."""
    path = CACHE / (f"{material}{res}_{spp}spp{'' if seed == 0 else f'_s{seed}'}"
                    f"{'' if sampling == 'ubo2003' else '_' + sampling}.raw")
    if not (path / "btf.json").is_file():
        from mi_btf.env import set_variant
        from mi_btf.synth.render import synth_raw
        set_variant()
        synth_raw(material, path, res=res, spp=spp, seed=seed, sampling_name=sampling, progress=True)
    return path


def sq_error(p, ref) -> float:
    """Σ (decode − ref)² over every measured (view, light, texel, channel) of the file p
    (numpy, the reference decoder's formula: Σ_k L̂_k R_k)."""
    lay = p.layers().astype(np.float64)                                  # (k+1, S, H, W)
    r = np.asarray(p.R, np.float64)                                      # (k+1, V, Lt, 3)
    total = 0.0
    for v in range(r.shape[1]):
        dec = np.einsum("khw,klc->lhwc", lay[:, int(p.view_subset[v])], r[:, v])
        total += float(((dec - ref.view(v)) ** 2).sum())
    return total


def noise_sq(a, b) -> float:
    """Σ (A − B)² / 2 over all values: the noise energy of one raw."""
    return sum(float(((a.view(v).astype(np.float64) - b.view(v)) ** 2).sum()) for v in range(a.shape[0])) / 2


def db(peak, sse, n):
    return 20 * math.log10(peak / math.sqrt(sse / n)) if sse > 0 else math.inf


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--materials", default="cloth,stone,embossed,leather")
    ap.add_argument("--res", type=int, default=64)
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--twin", action="store_true", help="also render a second raw: noise floor and ground truth")
    ap.add_argument("--scales", default=",".join(map(str, SCALES)),
                    help="byte targets of the curve, in seed file sizes (1 is always run)")
    ap.add_argument("--deflate", choices=("best", "fast"), default="best", help="the version-2 files' stream coder (best: zopfli, fast: zlib)")
    ap.add_argument("--merge", action="store_true",
                    help="keep the rows and curves of the other materials from the last run at this size")
    a = parse_args(ap)
    from compress import compress_file
    from mi_btf.packed import read_packed
    from mi_btf.raw import open_raw
    rows, curves = [], {}
    tmp = Path(tempfile.mkdtemp())
    for m in a.materials.split(","):
        raw_path = raw_of(m, a.res, a.spp)
        raw = open_raw(raw_path)
        twin = open_raw(raw_of(m, a.res, a.spp, seed=1)) if a.twin else None
        seed_meta = compress_file(raw_path, tmp / "seed.btfz", progress=False, **SEED)
        n_seed = (tmp / "seed.btfz").stat().st_size
        rep = seed_meta["error_report"]
        peak, count = rep["peak"], rep["values"]
        row = {"material": m, "res": a.res, "spp": a.spp, "seed_bytes": n_seed, "seed_psnr": rep["psnr_db"]}
        pts_new = []
        for scale in sorted({1.0, *map(float, a.scales.split(","))}):
            meta = compress_file(raw_path, tmp / "new.btfz", progress=False, target_bytes=int(n_seed * scale),
                                 deflate=a.deflate)
            pts_new.append(((tmp / "new.btfz").stat().st_size, meta["error_report"]["psnr_db"]))
            if scale == 1.0:
                row.update(new_bytes=pts_new[-1][0], new_psnr=pts_new[-1][1],
                           new_components=max(meta["encoder"]["rate"]["subset_components"]))
                if twin is not None:
                    sig = noise_sq(raw, twin)
                    row["noise_rel_pct"] = 100 * math.sqrt(sig / _sum_sq(raw))
                    row["noise_psnr"] = db(peak, sig, count)
                    for key, path in (("seed", tmp / "seed.btfz"), ("new", tmp / "new.btfz")):
                        e_twin = sq_error(read_packed(path), twin)
                        row[f"{key}_gt_psnr"] = db(peak, max(e_twin - sig, 1e-30), count)
            print(f"  {m}: {scale:g} x seed bytes: {pts_new[-1][0]} bytes, {pts_new[-1][1]:.2f} dB", file=sys.stderr)
        row["db_gain"] = row["new_psnr"] - row["seed_psnr"]
        if twin is not None:
            row["gt_db_gain"] = row["new_gt_psnr"] - row["seed_gt_psnr"]
        prefix = seed_meta["error_report"]["prefix"]
        b = seed_meta["error_report"]["bytes"]
        fixed = n_seed - b["L"] - b["R"]
        pts_seed = [(fixed + (b["L"] + b["R"]) * (k + 1) // len(prefix), r["psnr_db"]) for k, r in enumerate(prefix)]
        curves[m] = (pts_seed, pts_new)
        rows.append(row)
    if a.merge:
        rows, curves = merged(a.res, rows, curves)
    report(rows, curves, a.res, a.spp, a.deflate)


def report(rows, curves, res, spp, deflate):
    """Write benchmarks/results/rate{res}.{json,md} and the plot of `rows` and `curves`; the
    ground-truth columns appear when any row has them (a row run without --twin leaves them empty)."""
    gt = any("noise_psnr" in r for r in rows)
    cols = [("material", "material", "s"), ("res", "texels", "d"), ("spp", "spp", "d"),
            ("seed_bytes", "seed file (bytes)", "d"), ("seed_psnr", "seed PSNR (dB)", ".2f"),
            ("new_bytes", "v2 file (bytes)", "d"), ("new_psnr", "v2 PSNR (dB)", ".2f"),
            ("db_gain", "dB at equal bytes", "+.2f"), ("new_components", "v2 max k_s", "d")]
    if gt:
        cols += [("noise_rel_pct", "noise floor (rel. %)", ".2f"), ("noise_psnr", "noise floor (dB)", ".2f"),
                 ("seed_gt_psnr", "seed vs GT (dB)", ".2f"), ("new_gt_psnr", "v2 vs GT (dB)", ".2f"),
                 ("gt_db_gain", "dB vs GT", "+.2f")]
    missing = [r["material"] for r in rows if gt and "noise_psnr" not in r]
    plot = plot_curves(curves, res)
    text = (f"Seed configuration (version 1: subsets of 3, exact SVD, ×10 quantization, C = 8) against "
            f"`compress --bytes N` (version 2{'' if deflate == 'best' else f', --deflate {deflate}'}) at the "
            f"seed file's size, {res}² raws at {spp} spp. PSNR over "
            "every measured value against the raw" + (", and against the ground truth (from a second raw "
                                                       "with another sampling seed)" if gt else "")
            + (f"; {', '.join(missing)} without a second raw" if missing else "")
            + f":\n\n{table(rows, cols)}\n\nCurves: [{plot.name}](renders/{plot.name})")
    save(f"rate{res}", rows + [{"curves": {m: {"seed": c[0], "v2": c[1]} for m, c in curves.items()}}], text)


def merged(res, rows, curves):
    """`rows` and `curves` of this run with those of the other materials of the last saved run at
    `res` (benchmarks/results/rate{res}.json) before them, in that run's order."""
    import json
    path = RESULTS / f"rate{res}.json"
    if not path.is_file():
        return rows, curves
    old = json.loads(path.read_text())
    done = {r["material"] for r in rows}
    kept = [r for r in old if "material" in r and r["material"] not in done]
    old_curves = next((r["curves"] for r in old if "curves" in r), {})
    return (kept + rows, {**{m: (c["seed"], c["v2"]) for m, c in old_curves.items() if m not in done}, **curves})


def _sum_sq(raw) -> float:
    return sum(float((raw.view(v).astype(np.float64) ** 2).sum()) for v in range(raw.shape[0]))


def plot_curves(curves, res):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker
    fig, axs = plt.subplots(1, len(curves), figsize=(3.6 * len(curves), 3.4), dpi=110, squeeze=False)
    for ax, (m, (seed, new)) in zip(axs[0], curves.items()):
        for pts, label, style in ((seed, "seed (prefixes of C = 8)", "o-"), (new, "v2 --bytes", "s-")):
            b, p = zip(*pts)
            ax.plot(np.asarray(b) / 1e6, p, style, ms=3, label=label)
        ax.set_xscale("log")
        ax.xaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_title(f"{m} {res}²")
        ax.set_xlabel("file size (MB)")
        ax.grid(True, which="both", alpha=0.3)
    axs[0][0].set_ylabel("PSNR vs raw (dB)")
    axs[0][0].legend(fontsize=7)
    out = ROOT / "renders" / ("compress_psnr_vs_bytes.png" if res == 64 else f"compress_psnr_vs_bytes_{res}.png")
    fig.tight_layout()
    fig.savefig(out)
    return out


if __name__ == "__main__":
    main()
