"""The value at grazing light, before and after blending the apparent BRDF (docs/format.md §3.5).

Sweeps θ_light from 0 to 89.99° at view (20°, 50°), light azimuth 33°, and plots:
the Lambert sample against ρ/π · cos θ; the cloth's tile mean against its microgeometry
ground truth (rendered at the same directions). "before" blends the stored values
(the last ring's value held to the horizon); "after" is what the decoders do now.
Then sweeps θ_view from 0 to 89.9° at light (30°, 33°), view azimuth 50°: beyond the last
view ring the decoders hold the ring's value (a value holds no view cosine, docs/format.md
§3.5), against the same references (the Lambert sample's does not depend on the view).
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

    # the view sweep: the decoded tile mean at light (30°, 33°) against the same references
    theta_v = np.concatenate([np.arange(0, 60, 5.0), np.arange(60, 89, 1.0), [89, 89.5, 89.9]])
    views = sampling.angles_to_dirs(theta_v, np.full_like(theta_v, 50.0)).astype(np.float64)
    light_v = sampling.angles_to_dirs(np.array([30.0]), np.array([33.0])).astype(np.float64)
    along_view = {k: np.array([tile_mean(r, *tri[k], v, light_v, False).mean() for v in views])
                  for k, r in raws.items()}
    lam_ref_v = np.full(len(views), LAMBERT_ALBEDO / np.pi * light_v[0, 2])
    gt_v = render_pairs("cloth", views, np.tile(light_v, (len(views), 1)), res=a.res, spp=a.spp).mean((1, 2, 3))

    fig, axs = plt.subplots(2, 2, figsize=(11, 8))
    for ax, name, ref, lab in ((axs[0, 0], "lambert", lam_ref, "ρ/π · cos θ (analytic)"),
                               (axs[0, 1], "cloth", gt, "microgeometry ground truth")):
        ax.plot(theta, ref, "k-", lw=2, label=lab)
        ax.plot(theta, curves[name]["before"], "r--", label="before: values blended")
        ax.plot(theta, curves[name]["after"], "b:", lw=2, label="after: apparent BRDF blended")
        ax.axvline(75, color="grey", lw=0.5)
        ax.set_title(f"{name}: tile-mean value, view (20°, 50°)")
        ax.set_xlabel("θ_light (°), φ_light = 33°; last measured ring 75°")
        ax.legend(fontsize=8)
    for ax, name, ref, lab in ((axs[1, 0], "lambert", lam_ref_v, "ρ/π · cos 30° (analytic)"),
                               (axs[1, 1], "cloth", gt_v, "microgeometry ground truth")):
        ax.plot(theta_v, ref, "k-", lw=2, label=lab)
        ax.plot(theta_v, along_view[name], "b:", lw=2, label="decoded: the last view ring's value held")
        ax.axvline(75, color="grey", lw=0.5)
        ax.set_ylim(0, 1.3 * max(ref.max(), along_view[name].max()))
        ax.set_title(f"{name}: tile-mean value, light (30°, 33°)")
        ax.set_xlabel("θ_view (°), φ_view = 50°; last measured ring 75°")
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
    view_rows = []
    for tv in (75, 80, 85, 88, 89, 89.9):
        i = int(np.argmin(np.abs(theta_v - tv)))
        view_rows.append({"theta_view": tv, "lam_view": along_view["lambert"][i] / lam_ref_v[i],
                          "cloth_view": along_view["cloth"][i] / gt_v[i]})
    text = ("Decoded tile-mean value over its reference, view (20°, 50°), light azimuth 33° "
            f"(Lambert: ρ/π cos θ; cloth {a.res}², {a.spp} spp: its microgeometry ground truth).\n\n"
            + table(rows, [("theta", "θ_light (°)", "g"), ("lam_before", "Lambert, before", ".3f"),
                           ("lam_after", "Lambert, after", ".3f"), ("cloth_before", "cloth, before", ".2f"),
                           ("cloth_after", "cloth, after", ".2f")])
            + "\n\nViews beyond the last view ring, light (30°, 33°), view azimuth 50°: the decoded tile mean "
            "(the ring's value held) over its reference:\n\n"
            + table(view_rows, [("theta_view", "θ_view (°)", "g"), ("lam_view", "Lambert", ".3f"),
                                ("cloth_view", "cloth", ".2f")])
            + f"\n\nPlot: [renders/{plot.name}](renders/{plot.name})")
    save("horizon", rows + view_rows, text)


if __name__ == "__main__":
    main()
