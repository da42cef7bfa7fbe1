r"""Probe, not in the BSDF: where the data-driven sampler's render time goes, and what a
cheaper table inversion would bring to the glossy samples at equal time.

The btf BSDF's data-driven sampler (:func:`mi_btf.importance.sample`) inverts each (cluster,
view) table's marginal and conditional CDFs (two packet loads per level), and its density
(:func:`mi_btf.importance.pdf`) reads three table cells; both run at every path vertex, the
density twice (emitter sample and BSDF sample). This probe times, on scenes/preview_sphere.xml
(environment map + directional sun, sampling_bench.py's "sun + sky" scene) with the glossy
sample files, these variants of the same kernel:

- ``cosine`` and ``data``: the BSDF's two samplers;
- ``data, no inversion`` (timing only, not a valid estimator): the data sampler with its
  table inversion replaced by the cosine warp, the density still the tables';
- ``data, no density`` (timing only): the table inversion kept, the density the cosine lobe's;
- ``alias``: Walker's alias method (built by pairing the smallest and the largest remaining
  entry) for the marginal and every conditional, one 32-bit gather per level (the threshold's
  float bits with the alias index in its 6 low mantissa bits), the density read from the
  alias tables' effective probabilities, so that it is exact; O(1), but not monotone in u, so
  stratified sample points (``multijitter``) no longer stay stratified over the lobe.

Cost = time per sample over the cosine sampler's: the median of the ratios of ``--rounds``
rounds of warm renders that alternate the variants, one scene loaded at a time, as process
CPU time (all threads; it leaves out the time the host takes from this machine) and as wall
time. RMSE: relative, against a ``--ref-spp`` reference (data sampler), mean of ``--seeds``
renders, with the ``independent`` (``--spp``) and ``multijitter`` (30 of 32) pixel samplers.
"At equal time" here is the continuous estimate ratio × √cost of the independent sampler
(RMSE ∝ spp^-½), so its value at cost 1, the ratio at equal spp, bounds what any speed-up of
a sampler reaches.

Measured, two runs: the data sampler costs 1.09–1.15 (CPU), the alias one 1.04–1.10, and the
incomplete samplers 1.01–1.12; the leather's ratio at equal spp is 0.493 (its bound), at
equal time 0.515–0.516 with the CDFs and 0.506–0.515 with the alias tables; under multijitter
the alias tables lose what stratification gave (leather 0.396 → 0.486, embossed 0.323 →
0.370 of the cosine sampler's RMSE at equal spp). Not kept.

Results: benchmarks/results/sampler_probe.{json,md} (and a second run of the same code,
sampler_probe_rerun: the costs move by a few per cent between runs on this host).

Usage: python benchmarks/sampler_probe.py [--materials leather,embossed] [--rounds 21] [--name sampler_probe]
"""
import argparse
import functools
import gc
import statistics
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import parse_args, sample_btfz, save, table  # noqa: E402
from sampling_bench import SPHERE, _exact_spp, _render, _timed  # noqa: E402

ALIAS_BITS = 6                 #: low mantissa bits of a packed alias entry that hold the alias index


def alias_tables(pmf) -> tuple[np.ndarray, np.ndarray]:
    """Alias tables of T distributions pmf (T, n), n ≤ 2^ALIAS_BITS: (packed (T, n) uint32,
    effective probabilities (T, n) float64 of the stored thresholds). Entry i of a table
    keeps cell i for a fraction t_i of its 1/n of the unit interval and gives the rest to
    alias a_i; packed = float32 bits of t_i with the low ALIAS_BITS bits set to a_i."""
    p = np.asarray(pmf, np.float64)
    t, n = p.shape
    tot = p.sum(1, keepdims=True)
    s = np.where(tot > 0, p / np.where(tot > 0, tot, 1.0) * n, 1.0)
    thr, ali, done, r = np.ones((t, n)), np.tile(np.arange(n), (t, 1)), np.zeros((t, n), bool), np.arange(t)
    for _ in range(n - 1):                        # Robin Hood: the poorest entry takes from the richest
        lo = np.where(done, np.inf, s).argmin(1)
        hi = np.where(done, -np.inf, s).argmax(1)
        ok = (s[r, lo] < 1.0) & (lo != hi)
        rr, a, b = r[ok], lo[ok], hi[ok]
        thr[rr, a], ali[rr, a] = s[rr, a], b
        s[rr, b] -= 1.0 - s[rr, a]
        done[rr, a] = True
    full = thr >= 1.0
    bits = np.clip(thr, 0.0, 1.0).astype(np.float32).view(np.uint32) & np.uint32(0xFFFFFFFF ^ ((1 << ALIAS_BITS) - 1))
    kept = np.where(full, 1.0, bits.view(np.float32).astype(np.float64))
    eff = kept.copy()
    np.add.at(eff, (np.repeat(r, n), ali.ravel()), (1.0 - kept).ravel())
    return np.where(full, np.uint32(0x3F800000), bits) | ali.astype(np.uint32), eff / n


def alias_device(dev):
    """(alias entries UInt32 (K·V·(n + 1)·n,), the effective cell probabilities Float) of
    the tables of an :class:`mi_btf.importance.Device`: per table the marginal over its n
    rows, then each row's conditional over its n columns."""
    import mitsuba as mi
    n = dev.n
    pmf = np.asarray(dev.pmf.numpy(), np.float64).reshape(-1, n, n)
    marg, eff_m = alias_tables(pmf.sum(2))
    cond, eff_c = alias_tables(pmf.reshape(-1, n))
    packed = np.concatenate([marg[:, None], cond.reshape(len(pmf), n, n)], 1)
    eff = eff_m[:, :, None] * eff_c.reshape(len(pmf), n, n)
    return mi.UInt32(np.ascontiguousarray(packed.ravel())), mi.Float(np.ascontiguousarray(eff.ravel(), np.float32))


def _alias_pick(table, base, n: int, u, active):
    """(UInt32 index, Float remainder in [0, 1)) of u in the n-entry alias table at base."""
    import drjit as dr
    import mitsuba as mi
    x = u * n
    i = dr.minimum(mi.UInt32(x), n - 1)
    f = x - mi.Float(i)
    e = dr.gather(mi.UInt32, table, base + i, active)
    t = dr.reinterpret_array(mi.Float, e & mi.UInt32(0xFFFFFFFF ^ ((1 << ALIAS_BITS) - 1)))
    keep = f < t
    rem = dr.select(keep, f / dr.maximum(t, 1e-30), (f - t) / dr.maximum(1.0 - t, 1e-30))
    return dr.select(keep, i, e & ((1 << ALIAS_BITS) - 1)), dr.clip(rem, 0.0, 1.0 - 1e-7)


def alias_sample(dev, table):
    """A replacement of :func:`mi_btf.importance.sample` that inverts by the alias `table`."""
    from mi_btf.importance import choose_table, square_to_direction

    def sample(_, kappa, vi, wv, u1, u2, active=True):
        import drjit as dr
        import mitsuba as mi
        v, k, use = choose_table(dev, kappa, vi, wv, u1, active)
        n = dev.n
        base = (k * dev.views + v) * ((n + 1) * n)
        row, fy = _alias_pick(table, base, n, u2.y, use)
        col, fx = _alias_pick(table, base + (row + 1) * n, n, u2.x, use)
        return square_to_direction(dr.select(use, mi.Point2f((mi.Float(col) + fx) / n, (mi.Float(row) + fy) / n), u2), use)
    return sample


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--materials", default="leather,embossed")
    ap.add_argument("--res", type=int, default=128, help="image side in pixels")
    ap.add_argument("--spp", type=int, default=32, help="spp of the RMSE renders (independent sampler)")
    ap.add_argument("--time-spp", type=int, default=64, help="spp of the timed renders")
    ap.add_argument("--rounds", type=int, default=21, help="timed rounds per variant")
    ap.add_argument("--ref-spp", type=int, default=4096)
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--material-res", type=int, default=32, help="texels per side of the sample files")
    ap.add_argument("--name", default="sampler_probe", help="results/NAME.{json,md} (a rerun should name its own)")
    a = parse_args(ap)
    import drjit as dr
    import mitsuba as mi

    from mi_btf import bsdf, importance
    from mi_btf.render import load_scene
    cdf_sample, cdf_pdf = importance.sample, importance.pdf

    def cos_pdf(dev, kappa, vi, wv, wo, active=True):
        return dr.select(active & (wo.z > 0), wo.z * dr.inv_pi, 0.0)

    def cos_warp(dev, kappa, vi, wv, u1, u2, active=True):
        return mi.warp.square_to_cosine_hemisphere(u2)

    rows = []
    for material in a.materials.split(","):
        btf = sample_btfz(material, a.material_res)
        load_scene(SPHERE, btf=btf, res=8)                       # uploads the file: its cached device tables
        dev = bsdf.load_packed(str(btf))[2][0]
        cdf_pmf = dev.pmf
        table_alias, alias_pmf = alias_device(dev)
        fns = {"cosine": ("cosine", cdf_sample, cdf_pdf, cdf_pmf), "data": ("data", cdf_sample, cdf_pdf, cdf_pmf),
               "data, no inversion": ("data", cos_warp, cdf_pdf, cdf_pmf),
               "data, no density": ("data", cdf_sample, cos_pdf, cdf_pmf),
               "alias": ("data", alias_sample(dev, table_alias), cdf_pdf, alias_pmf)}

        def make(k, sampler="independent"):
            s, importance.sample, importance.pdf, dev.pmf = fns[k]
            return load_scene(SPHERE, btf=btf, res=a.res, sampling=s, tiles=1, sampler=sampler)
        print(f"{material}: timing {len(fns)} variants, {a.rounds} rounds", file=sys.stderr, flush=True)
        cpu = {}
        wall = _timed({k: functools.partial(make, k) for k in fns}, a.time_spp, a.rounds, cpu)
        ratio = lambda t, k: [x / c for x, c in zip(t[k], t["cosine"])]
        scene = make("data")
        ref = sum(_render(scene, 64, 10_000 + i) for i in range(a.ref_spp // 64)) / (a.ref_spp // 64)
        del scene
        rel = lambda img: float(np.sqrt(np.mean((img - ref) ** 2)) / np.sqrt(np.mean(ref ** 2)))
        err = {}
        for sampler in ("independent", "multijitter"):
            for k in ("cosine", "data", "alias"):
                scene = make(k, sampler)
                spp = _exact_spp(scene, a.spp)
                err[k, sampler] = (spp, statistics.mean(rel(_render(scene, spp, 7 * i + 1)) for i in range(a.seeds)))
                del scene
                gc.collect()
        for k in fns:
            rc, rw = ratio(cpu, k), ratio(wall, k)
            row = {"material": material, "variant": k, "cost_cpu": statistics.median(rc),
                   "cost_cpu_lo": min(rc), "cost_cpu_hi": max(rc), "cost_wall": statistics.median(rw),
                   "cost_wall_lo": min(rw), "cost_wall_hi": max(rw),
                   "ms_per_spp_cpu": statistics.median(cpu[k]) / a.time_spp * 1e3}
            for sampler in ("independent", "multijitter"):
                if (k, sampler) in err:
                    spp, e = err[k, sampler]
                    row[f"spp_{sampler}"], row[f"rmse_{sampler}"] = spp, e
                    row[f"ratio_{sampler}"] = e / err["cosine", sampler][1]
            if "ratio_independent" in row:
                row["ratio_time"] = row["ratio_independent"] * np.sqrt(row["cost_cpu"])
            rows.append(row)
        importance.sample, importance.pdf, dev.pmf = cdf_sample, cdf_pdf, cdf_pmf
    for r in rows:
        r["cost_cpu_range"] = f"{r['cost_cpu_lo']:.3f}–{r['cost_cpu_hi']:.3f}"
        r["cost_wall_range"] = f"{r['cost_wall_lo']:.3f}–{r['cost_wall_hi']:.3f}"
    text = (f"scenes/preview_sphere.xml (sun + sky) at {a.res}², sample files {a.material_res}², "
            f"llvm_ad_rgb; cost = time per sample over the cosine sampler's, median (range) of {a.rounds} "
            f"rounds of warm {a.time_spp}-spp renders that alternate the variants, one scene loaded at a "
            "time, as process CPU time and as wall time; relative RMSE against a "
            f"{a.ref_spp}-spp reference, mean of {a.seeds} renders, independent ({a.spp} spp) and multijitter "
            "pixel samplers; \"at equal time\": ratio × √(CPU cost), independent sampler. The rows marked "
            "no inversion / no density are timings of incomplete samplers, not estimators. Alias: O(1) "
            "inversion, exact density, not monotone (the stratification of multijitter is lost over the "
            "lobe):\n\n"
            + table(rows, [("material", "material", "s"), ("variant", "variant", "s"),
                           ("cost_cpu", "cost (CPU)", ".3f"), ("cost_cpu_range", "range", "s"),
                           ("cost_wall", "cost (wall)", ".3f"), ("cost_wall_range", "range", "s"),
                           ("rmse_independent", "RMSE, independent", ".4f"),
                           ("ratio_independent", "/ cosine", ".3f"),
                           ("ratio_time", "/ cosine at equal time", ".3f"),
                           ("rmse_multijitter", "RMSE, multijitter", ".4f"),
                           ("ratio_multijitter", "/ cosine", ".3f")]))
    save(a.name, rows, text)
    print(text)


if __name__ == "__main__":
    main()
