"""Cosine against data-driven sampling of the btf BSDF: RMSE at equal spp and at equal time.

scenes/preview_sphere.xml (sphere, environment map and a directional sun), the same with
the sun's former share of the emitter samples (16 of 17) and with Mitsuba's uniform
emitter choice, with the sky alone and with the sun alone, and scenes/studio.xml (sphere
under a softbox area light and a dim environment map), with the glossy sample materials
(embossed, leather; every sample material in the first two scenes), and the sun + sky
scene and the studio with Mitsuba's ``multijitter`` pixel sampler (stratified samples,
which the data-driven map keeps stratified), path tracer depth 3,
llvm or cuda; and the studio with the direct integrator on BSDF samples alone (no light
sampling), which shows the sampler by itself, as for glossy indirect reflections. The path
tracer samples one emitter per vertex; with sun and sky that choice is noise of its own,
which no BSDF sampler reaches: the text gives its share of the cosine sampler's squared error under a
uniform choice, that scene's minus the sun's and the sky's alone. The reference is a
4 096-spp render (data-driven sampling; both samplers are unbiased). Relative RMSE
||img − ref|| / ||ref|| is the mean over ``--seeds`` renders. Equal time: the cosine
sampler at ``--spp`` and the data-driven one at the spp that takes as long, from the
median of the ratios of ROUNDS (15) rounds of warm renders that alternate the two, one
scene loaded at a time (a process's kernels hold every BSDF alive in it). Writes
benchmarks/results/sampling.{json,md} and the equal-time renders side by side in
renders/sampling_SCENE_MATERIAL.png.

Usage: python benchmarks/sampling_bench.py [--res 128] [--spp 32] [--seeds 8] [--update-readme]
       python benchmarks/sampling_bench.py --scene preview_sphere --material leather --name sampling_probe
"""
import argparse
import functools
import gc
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, parse_args, sample_btfz, save, table  # noqa: E402

SPHERE, STUDIO = ROOT / "scenes" / "preview_sphere.xml", ROOT / "scenes" / "studio.xml"
ROUNDS = 15       #: warm timings per sampler for the equal-time spp
GLOSSY = ("embossed", "leather")
EVERY = ("cloth", "stone") + GLOSSY
#: (label, scene file, BSDF samples only, emitter class left out, name of the renders, scene parameters, materials)
SCENES = [("sun + sky", SPHERE, False, None, "preview_sphere", {}, EVERY),
          ("sun + sky, sun 16 of 17 emitter samples", SPHERE, False, None, "preview_sphere_16", {"sun_weight": 16},
           EVERY),
          ("sun + sky, uniform emitter choice", SPHERE, False, None, "preview_sphere_uniform", {"sun_weight": 1},
           GLOSSY),
          ("sky only", SPHERE, False, "DirectionalEmitter", "preview_sphere_sky", {}, GLOSSY),
          ("sun only", SPHERE, False, "EnvironmentMapEmitter", "preview_sphere_sun", {}, GLOSSY),
          ("sun + sky, multijitter pixel sampler", SPHERE, False, None, "preview_sphere_mj",
           {"sampler": "multijitter"}, EVERY),
          ("softbox + sky", STUDIO, False, None, "studio", {}, GLOSSY),
          ("softbox + sky, multijitter pixel sampler", STUDIO, False, None, "studio_mj", {"sampler": "multijitter"},
           GLOSSY),
          ("softbox + sky, BSDF samples only", STUDIO, True, None, "studio_bsdf_only", {}, GLOSSY)]


def _render(scene, spp, seed):
    import drjit as dr
    import mitsuba as mi
    img = mi.render(scene, spp=spp, seed=seed)
    dr.eval(img)
    dr.sync_thread()
    return np.asarray(img.numpy(), np.float64)[..., :3]


def _rebuilt(scene, bsdf_only: bool = False, drop: str | None = None):
    """`scene` again, without its emitters of class `drop` (e.g. ``DirectionalEmitter``),
    and with `bsdf_only` rendered by the direct integrator with BSDF samples only (no light
    sampling): what the sampler alone achieves, as for glossy indirect reflections."""
    import mitsuba as mi
    attached = [sh.emitter() for sh in scene.shapes() if sh.is_emitter()]
    d = {"type": "scene", "sensor": scene.sensors()[0],
         "integrator": ({"type": "direct", "emitter_samples": 0, "bsdf_samples": 1} if bsdf_only
                        else scene.integrator())}
    d.update({f"shape_{i}": sh for i, sh in enumerate(scene.shapes())})
    d.update({f"emitter_{i}": e for i, e in enumerate(scene.emitters())
              if not any(e is x for x in attached) and not (drop and str(e).startswith(drop + "["))})
    return mi.load_dict(d)


def _exact_spp(scene, spp: int) -> int:
    """The largest sample count ≤ spp that the scene's pixel sampler renders as given
    (``multijitter`` rounds 32 up to 35 = 5 × 7, keeps 30 = 5 × 6; ``independent`` keeps any)."""
    sampler = scene.sensors()[0].sampler()
    for n in range(spp, 0, -1):
        sampler.set_sample_count(n)
        if sampler.sample_count() == n:
            return n
    return 1


def _bracket(scene, spp: float) -> tuple[int, int]:
    """The sample counts the scene's pixel sampler keeps just below and above spp (equal
    where it keeps spp itself)."""
    lo = _exact_spp(scene, max(1, int(spp)))
    if lo == spp:
        return lo, lo
    sampler, hi = scene.sensors()[0].sampler(), int(spp) + 1
    sampler.set_sample_count(hi)
    return lo, sampler.sample_count()


def _timed(makers: dict, spp: int, rounds: int = ROUNDS, cpu: dict | None = None) -> dict:
    """Seconds of `rounds` warm renders of the scene each of `makers` builds (lists, round by
    round), in rounds that alternate the order, so that drifting machine load hits the
    renders of one round alike. `cpu`: a dict that also gets each render's process CPU
    seconds (all threads), per maker. Each round builds the scene, renders it once (traced; compiled
    in the first round, then found in the kernel cache), times a second render and releases
    the scene before the next is built: Mitsuba's BSDF call traces every BSDF alive in the
    process, so with both samplers' scenes alive each kernel would hold both BSDFs and
    dispatch between them, and neither would be the kernel a user's render runs."""
    times = {k: [] for k in makers}
    if cpu is not None:
        cpu.update({k: [] for k in makers})
    for r in range(rounds):
        for k in (list(makers) if r % 2 == 0 else list(makers)[::-1]):
            scene = makers[k]()
            _render(scene, spp, 999)
            t, c = time.perf_counter(), time.process_time()
            _render(scene, spp, 1000 + r)
            times[k].append(time.perf_counter() - t)
            if cpu is not None:
                cpu[k].append(time.process_time() - c)
            del scene
            gc.collect()
    return times


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--res", type=int, default=128, help="image side in pixels")
    ap.add_argument("--spp", type=int, default=32, help="spp of the cosine sampler at equal time")
    ap.add_argument("--ref-spp", type=int, default=4096, help="spp of the reference")
    ap.add_argument("--seeds", type=int, default=8,
                    help="renders averaged per RMSE (with 3, two sets of seeds gave the leather's cosine "
                         "RMSE at 32 spp as 0.0320 and 0.0311)")
    ap.add_argument("--tiles", type=int, default=1, help="texture tiles across the sphere (few: the sampler, not the pixel footprint, dominates the noise)")
    ap.add_argument("--material-res", type=int, default=32, help="texels per side of the sample files")
    ap.add_argument("--scene", action="append", choices=[sc[4] for sc in SCENES],
                    help="only this scene, by its render name (repeatable; default all)")
    ap.add_argument("--material", action="append", choices=EVERY, help="only this material (repeatable)")
    ap.add_argument("--name", default="sampling",
                    help="results/NAME.{json,md} (default sampling; a partial run should name its own)")
    ap.add_argument("--update-readme", action="store_true", help="also write the table into README.md")
    a = parse_args(ap)
    from mi_btf.imageio import srgb, write_png
    from mi_btf.render import load_scene

    rows = []
    chosen = [(sc, m) for sc in SCENES for m in sc[6]
              if (a.scene is None or sc[4] in a.scene) and (a.material is None or m in a.material)]
    for (label, path, only, drop, tag, params, _), material in chosen:
        btf = sample_btfz(material, a.material_res)

        def make(s):
            sc = load_scene(path, btf=btf, res=a.res, sampling=s, tiles=a.tiles, **params)
            return _rebuilt(sc, only, drop) if only or drop else sc
        makers = {s: functools.partial(make, s) for s in ("cosine", "data")}
        scene = makers["data"]()                   # one scene alive at a time (_timed)
        assert drop is None or len(scene.emitters()) == 1, "an emitter type to leave out that is not there"
        ref = sum(_render(scene, 64, 10_000 + i) for i in range(a.ref_spp // 64)) / (a.ref_spp // 64)
        rel = lambda img: float(np.sqrt(np.mean((img - ref) ** 2)) / np.sqrt(np.mean(ref ** 2)))
        spp = _exact_spp(scene, a.spp)             # the same pixel sampler in both scenes
        del scene
        gc.collect()
        times = _timed(makers, spp)
        per_spp = {s: statistics.median(t) / spp for s, t in times.items()}
        # the data sampler's cost per sample over the cosine sampler's: the median of the
        # rounds' ratios (two renders seconds apart), which drift over minutes does not move
        cost = statistics.median(d / c for d, c in zip(times["data"], times["cosine"]))
        # the data sampler's count that costs what the cosine sampler's does: an integer for
        # the independent sampler; between two kept counts of a stratified one, whose RMSEs
        # are then interpolated in log-log (RMSE ∝ spp^-β locally)
        spp_eq = {"cosine": float(spp), "data": spp / cost}
        shown = {}
        for s in ("cosine", "data"):
            scene = makers[s]()
            if s == "data" and _exact_spp(scene, max(1, round(spp_eq["data"]))) == round(spp_eq["data"]):
                spp_eq["data"] = float(max(1, round(spp_eq["data"])))
            eq_imgs = [_render(scene, spp, i) for i in range(a.seeds)]
            eq_spp = [rel(i) for i in eq_imgs]
            lo, hi = _bracket(scene, spp_eq[s])
            imgs = {n: [_render(scene, n, 100 + i) for i in range(a.seeds)] for n in sorted({lo, hi})}
            del scene
            gc.collect()
            err = {n: statistics.mean(rel(i) for i in v) for n, v in imgs.items()}
            shown[s] = imgs[lo][0]
            t = 0.0 if lo == hi else (np.log(spp_eq[s]) - np.log(lo)) / (np.log(hi) - np.log(lo))
            rows.append({"scene": label, "material": material, "sampling": s, "spp_equal": spp,
                         "rmse_equal_spp": statistics.mean(eq_spp), "spp_time": spp_eq[s],
                         "spp_rendered": sorted(err),
                         "mse_equal_spp": statistics.mean(float(np.mean((i - ref) ** 2)) for i in eq_imgs),
                         "ms_per_spp": per_spp[s] * 1e3, "cost": cost if s == "data" else 1.0,
                         "rmse_equal_time": float(np.exp((1 - t) * np.log(err[lo]) + t * np.log(err[hi])))})
        cos_row, data_row = rows[-2], rows[-1]
        for r in (cos_row, data_row):
            r["ratio_spp"] = r["rmse_equal_spp"] / cos_row["rmse_equal_spp"]
            r["ratio_time"] = r["rmse_equal_time"] / cos_row["rmse_equal_time"]
        strip = np.concatenate([shown["cosine"], np.ones((a.res, 4, 3)), shown["data"], np.ones((a.res, 4, 3)), ref], 1)
        write_png(ROOT / "renders" / f"{a.name}_{tag}_{material}.png", srgb(strip))
    split = []
    uniform = "sun + sky, uniform emitter choice"
    for m in GLOSSY:
        mse = {r["scene"]: r["mse_equal_spp"] for r in rows if r["material"] == m and r["sampling"] == "cosine"}
        if not {uniform, "sun only", "sky only"} <= set(mse):
            continue                                   # a partial run
        share = (mse[uniform] - mse["sun only"] - mse["sky only"]) / mse[uniform]
        split.append(f"{m} {100 * share:.0f} %")
        for r in rows:
            if r["material"] == m and r["scene"] == uniform:
                r["selection_share"] = share
    mj = [r["spp_equal"] for r in rows if "multijitter" in r["scene"]]
    text = (f"scenes/preview_sphere.xml (environment map + directional sun; also with a uniform emitter "
            f"choice, with the sky alone and with the sun alone) and scenes/studio.xml (softbox area "
            f"light + dim environment map) at {a.res}², texture tiles {a.tiles}, path tracer depth 3, sample files "
            f"{a.material_res}²; relative RMSE against a {a.ref_spp}-spp reference, mean of {a.seeds} renders; "
            "equal time: the data-driven sampler at the spp that costs what the cosine sampler's "
            f"{a.spp} spp cost; cost = its time per sample over the cosine sampler's, the median of the "
            f"ratios of {ROUNDS} rounds of warm renders that alternate the two, one scene loaded at a time "
            "(ms per spp: the medians). "
            + (f"The `multijitter` pixel sampler (`-D sampler=multijitter`) keeps only some counts ({mj[0]} "
               f"of {a.spp}: the cosine rows' count; the data rows' RMSE at equal time is interpolated in "
               "log-log between the two kept counts around their equal-time spp). " if mj else "")
            + "The path tracer samples one "
            "emitter per vertex; the scene gives the sun 256 of 257 emitter samples (`sun_weight`; 16 of 17 "
            "before), as the sky is also reached by BSDF samples. With Mitsuba's uniform choice "
            + (("(`-D sun_weight=1`), the choice itself "
                f"carries {' and '.join(split)} of the cosine sampler's squared error at {a.spp} spp (that "
                "scene's minus the sun's and the sky's alone), which no BSDF sampler reaches.") if split else
               "(`-D sun_weight=1`): not in this partial run.") + "\n\n"
            + table(rows, [("scene", "scene", "s"), ("material", "material", "s"), ("sampling", "sampling", "s"),
                           ("spp_equal", "spp", "d"), ("rmse_equal_spp", "RMSE at equal spp", ".4f"),
                           ("ratio_spp", "/ cosine", ".2f"),
                           ("ms_per_spp", "ms per spp", ".1f"), ("cost", "cost", ".3f"),
                           ("spp_time", "spp at equal time", ".1f"),
                           ("rmse_equal_time", "RMSE at equal time", ".4f"), ("ratio_time", "/ cosine", ".2f")])
            + "\n\nRenders at equal time (cosine | data-driven | reference): "
            + ", ".join(f"[{n}](renders/{n})" for n in
                        (f"{a.name}_{sc[4]}_{m}.png" for sc, m in chosen)))
    save(a.name, rows, text)


if __name__ == "__main__":
    main()
