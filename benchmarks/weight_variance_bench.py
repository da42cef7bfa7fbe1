"""The btf BSDF's samplers by themselves: the relative variance of the sample weight.

For one texel and one view, ``sample`` returns wo ~ p and the weight w = f(wi, wo) cos θ_o / p(wo).
Its relative variance Var[w] / E[w]² (of the luminance) is the relative variance of a
one-sample estimate of the texel's directional albedo under a white sky: 0 for a sampler
whose density is exactly proportional to f · cos θ_o. What a render adds beyond it comes from
the lighting (an environment map's variation within the lobe, the choice between emitters,
delta lights that only light samples reach) and from the pixel footprint, which no BSDF
sampler reaches. Per sample material (32² files, as in sampling_bench.py), per view θ_v
at each azimuth of --phi (0: the views the texel clusters are fitted on): the median over
--texels random texels of n = --samples samples each, cosine against data-driven sampling. Results: benchmarks/results/weight_variance.{json,md}.

Usage: python benchmarks/weight_variance_bench.py [--materials cloth,stone,embossed,leather]
       [--texels 16] [--samples 65536] [--phi 0,45] [--update-readme]
"""
import argparse
import statistics
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from _common import parse_args, sample_btfz, save, table  # noqa: E402
from conftest import local_si  # noqa: E402

THETAS = (0, 30, 60, 75)


def rel_variance(bsdf, uv, theta_deg: float, n: int, seed: int, phi_deg: float = 0.0) -> float:
    """Var[w] / E[w]² of the luminance of n sample weights of `bsdf` at texture coordinate
    uv (2,) for the view at θ = theta_deg, φ = phi_deg (local frame = texture frame)."""
    import mitsuba as mi
    rng = np.random.default_rng(seed)
    t, f = np.radians(theta_deg), np.radians(phi_deg)
    si = local_si(np.tile([np.sin(t) * np.cos(f), np.sin(t) * np.sin(f), np.cos(t)], (n, 1)), np.tile(uv, (n, 1)))
    u = rng.random((3, n)).astype(np.float32)
    _, w = bsdf.sample(mi.BSDFContext(), si, mi.Float(u[0]), mi.Point2f(u[1], u[2]))
    y = np.asarray(mi.luminance(w).numpy(), np.float64)
    return float(y.var() / y.mean() ** 2) if y.mean() > 0 else float("nan")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--materials", default="cloth,stone,embossed,leather")
    ap.add_argument("--texels", type=int, default=16, help="random texels per material and view")
    ap.add_argument("--samples", type=int, default=65536, help="samples per texel and view")
    ap.add_argument("--material-res", type=int, default=32, help="texels per side of the sample files")
    ap.add_argument("--phi", default="0,45", help="view azimuths φ_v in degrees (the texel clusters are "
                    "fitted on views at φ = 0, mi_btf.importance.feature_views)")
    a = parse_args(ap)
    import mitsuba as mi
    from mi_btf.env import set_variant
    set_variant()
    import mi_btf
    mi_btf.register()
    rows = []
    for m in a.materials.split(","):
        btf = sample_btfz(m, a.material_res)
        bsdfs = {s: mi.load_dict({"type": "btf", "filename": str(btf), "sampling": s}) for s in ("cosine", "data")}
        texels = np.random.default_rng(7).integers(0, a.material_res, (a.texels, 2))
        uvs = (texels + 0.5) / a.material_res
        for phi in (float(x) for x in a.phi.split(",")):
            row = {"material": m, "phi": phi, "glossiness": bsdfs["data"].glossiness,
                   "tables": bsdfs["data"]._imp.clusters}
            for th in THETAS:
                for s, b in bsdfs.items():
                    row[f"{s}_{th}"] = statistics.median(rel_variance(b, uv, th, a.samples, 100 * i + th, phi)
                                                         for i, uv in enumerate(uvs))
                row[f"ratio_{th}"] = row[f"data_{th}"] / row[f"cosine_{th}"]
            rows.append(row)
            print(f"  {m}, φ {phi:g}°: " + ", ".join(f"{th}° {row[f'cosine_{th}']:.3f} -> {row[f'data_{th}']:.3f}"
                                                     for th in THETAS), file=sys.stderr)
    cols = [("material", "material", "s"), ("phi", "φ_v (°)", ".0f"), ("tables", "clusters", "d"),
            ("glossiness", "peak / cosine peak", ".1f")]
    for th in THETAS:
        cols += [(f"cosine_{th}", f"cosine {th}°", ".3f"), (f"data_{th}", f"data {th}°", ".3f")]
    text = (f"Relative variance Var[w] / E[w]² of the sample weight w = f cos θ_o / p (luminance) at one "
            f"texel and view (θ_v, φ_v), median over {a.texels} random texels of {a.samples} samples each, "
            f"{a.material_res}² sample files; 0 is a density exactly proportional to f cos θ_o. "
            "\"clusters\": the texel clusters of the data sampler's tables (1: the tile mean alone, "
            "mi_btf.importance.sampling_tables); they are fitted on views at φ = 0. "
            "\"peak / cosine peak\": the largest cell of the tile-mean tables over a cosine lobe's "
            "(the BSDF flags it glossy above 3):\n\n" + table(rows, cols))
    save("weight_variance", rows, text)


if __name__ == "__main__":
    main()
