"""The value at grazing light, before and after blending the apparent BRDF (docs/format.md §3.5).

Sweeps θ_light from 0 to 89.99° at view (20°, 50°), light azimuth 33°, and plots:
the Lambert sample against ρ/π · cos θ; the cloth's tile mean against its microgeometry
ground truth (rendered at the same directions). "before" blends the stored values
(the last ring's value held to the horizon); "after" is what the decoders do now.
Writes renders/horizon_sweep.png and benchmarks/results/horizon.{json,md}.

Usage: python benchmarks/horizon_plot.py [--res 32] [--spp 64]
"""
import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import CACHE, ROOT, parse_args, save, table  # noqa: E402


def value_blend(raw, vt, lt, uv, view, light):
    """(N, 3) tile-point values with the light side blending the values (the former rule)."""
    from mi_btf.decode import raw_fetch, texel_taps
    from mi_btf.interp import lookup
    vi, wv = lookup(vt, view)
    li, wl = lookup(lt, light)
    rows, cols, wts = texel_taps(uv, raw.shape[2], raw.shape[3])
    fetch = raw_fetch(raw)
    return sum((wv[:, a] * wl[:, b])[:, None] * fetch(vi[:, a], li[:, b], rows, cols, wts)
               for a in range(3) for b in range(3))


def tile_mean(raw, vt, lt, view, light, before: bool):
    """(N, 3) mean over every texel centre of the decoded value at each (view, light)."""
    from mi_btf.decode import decode_raw
    _, _, h, w = raw.shape
    y, x = np.mgrid[0:h, 0:w]
    uv = np.stack([(x.ravel() + 0.5) / w, (y.ravel() + 0.5) / h], 1)
    out = []
    for l in light:
        args = (uv, np.tile(view, (len(uv), 1)), np.tile(l, (len(uv), 1)))
        v = value_blend(raw, vt, lt, *args) if before else decode_raw(raw, vt, lt, *args)
        out.append(v.mean(0))
    return np.array(out)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--res", type=int, default=32, help="cloth texels per side")
    ap.add_argument("--spp", type=int, default=64, help="samples per texel of the cloth and its ground truth")
    a = parse_args(ap)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mi_btf import sampling
    from mi_btf.env import set_variant
    from mi_btf.interp import triangulate
    from mi_btf.raw import open_raw
    from mi_btf.synth.materials import LAMBERT_ALBEDO
    from mi_btf.synth.render import render_pairs, synth_raw
    set_variant()

    theta = np.concatenate([np.arange(0, 60, 5.0), np.arange(60, 89, 1.0), [89, 89.5, 89.9, 89.99]])
    view = sampling.angles_to_dirs(np.array([20.0]), np.array([50.0]))[0].astype(np.float64)
    light = sampling.angles_to_dirs(theta, np.full_like(theta, 33.0)).astype(np.float64)
    raws = {}
    for name, res, spp in (("lambert", 8, 1), ("cloth", a.res, a.spp)):
        path = CACHE / f"horizon_{name}{res}_{spp}.raw"
        if not (path / "btf.json").is_file():
            synth_raw(name, path, res=res, spp=spp, progress=True)
        raws[name] = open_raw(path)
    tri = {k: (triangulate(r.view_dirs), triangulate(r.light_dirs)) for k, r in raws.items()}
    curves = {k: {when: tile_mean(r, *tri[k], view, light, when == "before").mean(1) for when in ("before", "after")}
              for k, r in raws.items()}
    lam_ref = LAMBERT_ALBEDO / np.pi * light[:, 2]
    gt = render_pairs("cloth", np.tile(view, (len(light), 1)), light, res=a.res, spp=a.spp).mean((1, 2, 3))

    fig, axs = plt.subplots(1, 2, figsize=(11, 4))
    for ax, name, ref, lab in ((axs[0], "lambert", lam_ref, "ρ/π · cos θ (analytic)"),
                               (axs[1], "cloth", gt, "microgeometry ground truth")):
        ax.plot(theta, ref, "k-", lw=2, label=lab)
        ax.plot(theta, curves[name]["before"], "r--", label="before: values blended")
        ax.plot(theta, curves[name]["after"], "b:", lw=2, label="after: apparent BRDF blended")
        ax.axvline(75, color="grey", lw=0.5)
        ax.set_title(f"{name}: tile-mean value, view (20°, 50°)")
        ax.set_xlabel("θ_light (°), φ_light = 33°; last measured ring 75°")
        ax.legend(fontsize=8)
    fig.tight_layout()
    plot = ROOT / "renders" / "horizon_sweep.png"
    fig.savefig(plot, dpi=110)

    rows = []
    for t in (75, 80, 85, 88, 89, 89.9):
        i = int(np.argmin(np.abs(theta - t)))
        rows.append({"theta": t,
                     "lam_before": curves["lambert"]["before"][i] / lam_ref[i],
                     "lam_after": curves["lambert"]["after"][i] / lam_ref[i],
                     "cloth_before": curves["cloth"]["before"][i] / gt[i],
                     "cloth_after": curves["cloth"]["after"][i] / gt[i]})
    text = ("Decoded tile-mean value over its reference, view (20°, 50°), light azimuth 33° "
            f"(Lambert: ρ/π cos θ; cloth {a.res}², {a.spp} spp: its microgeometry ground truth).\n\n"
            + table(rows, [("theta", "θ_light (°)", "g"), ("lam_before", "Lambert, before", ".3f"),
                           ("lam_after", "Lambert, after", ".3f"), ("cloth_before", "cloth, before", ".2f"),
                           ("cloth_after", "cloth, after", ".2f")])
            + f"\n\nPlot: [renders/{plot.name}](renders/{plot.name})")
    save("horizon", rows, text)


if __name__ == "__main__":
    main()
