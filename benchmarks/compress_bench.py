"""Compression: the seed configuration against randomized configurations, same raw BTF, one run
(format version 1; version 2 and rate control: benchmarks/rate_bench.py).

Each configuration runs in its own interpreter, so the peak resident memory is its own.
Usage: python benchmarks/compress_bench.py [--material cloth] [--res 64]
"""
import argparse
import json
import sys

import numpy as np
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import parse_args, run_measured, sample_raw, save, table  # noqa: E402

CONFIGS = [
    ("seed: subsets of 3, full SVD, x10 quantization", dict(subset_size=3, method="exact", quant="seed")),
    ("subsets of 3, full SVD, per-layer ranges", dict(subset_size=3, method="exact", quant="layer")),
    ("subsets of 3, randomized SVD, per-layer ranges", dict(subset_size=3, method="randomized", quant="layer")),
    ("all 81 views, randomized SVD, C = 8", dict(subset_size=81, method="randomized", quant="layer")),
    ("all 81 views, randomized SVD, C = 32", dict(subset_size=81, method="randomized", quant="layer", components=32)),
]
#: quality-per-byte curves (one compression each; every prefix k <= C is a point)
CURVES = [(1, 12), (3, 16), (9, 24), (27, 32), (81, 48)]

CODE = """
import json, time, os, tempfile
from compress import compress_file

def prefix_bytes(meta):
    # bytes of a file holding only the first k components, k = 0..C
    b = meta["error_report"]["bytes"]
    c1 = meta["components"] + 1
    fixed = os.path.getsize(out) - b["L"] - b["R"]
    return [fixed + (b["L"] + b["R"]) * (k + 1) // c1 for k in range(c1)]
kw = json.loads({kw!r})
out = os.path.join(tempfile.mkdtemp(), "b.btfz")
t = time.perf_counter()
meta = compress_file({raw!r}, out, progress=False, **kw)
rep = meta["error_report"]
print(json.dumps({{"seconds": time.perf_counter() - t, "psnr_db": rep["prefix"][-1]["psnr_db"],
                   "rel_rmse_pct": rep["prefix"][-1]["rel_rmse_pct"], "bytes": os.path.getsize(out),
                   "components": meta["components"], "peak_rss_mb": _peak(),
                   "curve": [(b, r["psnr_db"]) for b, r in zip(prefix_bytes(meta), rep["prefix"])]}}))
"""


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--material", default="cloth")
    ap.add_argument("--res", type=int, default=64)
    a = parse_args(ap)
    raw = sample_raw(a.material, a.res)
    raw_bytes = sum(p.stat().st_size for p in raw.iterdir())
    rows = []
    for name, kw in CONFIGS:
        kw = {"components": 8, "bits": 8, "version": 1, **kw}          # the version-1 configurations
        r = run_measured(CODE.format(kw=json.dumps(kw), raw=str(raw)))
        r["config"] = name
        r["ratio"] = raw_bytes / r["bytes"]
        rows.append(r)
        print(f"  {name}: {r['seconds']:.1f} s, {r['psnr_db']:.2f} dB", file=sys.stderr)
    base = rows[0]
    for r in rows:
        r["time_vs_seed"] = r["seconds"] / base["seconds"]
        r["db_vs_seed"] = r["psnr_db"] - base["psnr_db"]
    text = (f"Compression of `{a.material}` at {a.res}² (81 × 81 directions, raw {raw_bytes / 1e6:.0f} MB float32), "
            f"8-bit L:\n\n" + table(rows, [("config", "configuration", "s"), ("components", "C", "d"),
                                          ("seconds", "time (s)", ".1f"), ("time_vs_seed", "time / seed", ".2f"),
                                          ("peak_rss_mb", "peak RSS (MB)", ".0f"), ("bytes", "file (bytes)", "d"),
                                          ("ratio", "ratio", ".0f"), ("psnr_db", "PSNR (dB)", ".2f"),
                                          ("db_vs_seed", "dB vs seed", "+.2f"), ("rel_rmse_pct", "rel. RMSE %", ".2f")]))
    curves = []
    for size, c in CURVES:
        kw = {"components": c, "bits": 8, "subset_size": size, "version": 1}
        r = run_measured(CODE.format(kw=json.dumps(kw), raw=str(raw)))
        curves.append((size, r["curve"]))
        print(f"  curve: subsets of {size}, C = {c}: {r['seconds']:.1f} s", file=sys.stderr)
    plot = plot_curves(curves, rows[0], raw_bytes, f"{a.material} {a.res}²")
    text += f"\n\nPSNR against file size for several subset sizes: [{plot.name}](renders/{plot.name})"
    save(f"compress_{a.material}{a.res}", rows, text)


def plot_curves(curves, seed_row, raw_bytes, title):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from _common import ROOT
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=110)
    for size, pts in curves:
        b, p = zip(*pts)
        ax.plot(np.asarray(b) / 1e6, p, marker=".", label=f"subsets of {size} view{'s' if size > 1 else ''}")
    ax.scatter([seed_row["bytes"] / 1e6], [seed_row["psnr_db"]], color="k", zorder=5, label="seed (3 views, C = 8)")
    ax.set_xscale("log")
    ax.set_xlabel("file size (MB)")
    ax.set_ylabel("PSNR over the whole BTF (dB)")
    ax.set_title(f"{title}: quality per byte (raw {raw_bytes / 1e6:.0f} MB)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    out = ROOT / "renders" / "compress_subsets_psnr_vs_bytes.png"
    fig.tight_layout()
    fig.savefig(out)
    return out


if __name__ == "__main__":
    main()
