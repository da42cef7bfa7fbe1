"""Rendering cost of the btf BSDF against Mitsuba's principled BSDF with a bitmap base colour.

The same scene, resolution and spp; the BTF material swapped for ``principled`` with the
BTF's head-on colour as a bitmap (same UV tiling), the btf BSDF on the same file without
its parallax height (docs/format.md §3.9), and, for the 64² file, the btf BSDF on the raw
folder the file was compressed from (float32 values, the same interpolation, no height: the
packed decode's own yardstick, to compare with "no height") and the file with the bicubic
filter (``-D filter=bicubic``: 16 texels per view vertex instead of 4). Cases: two scenes (scenes/preview_sphere.xml,
scenes/cloth_drape.xml) × two files (the 64² cloth and a 256² file, the 64² layers tiled
4 × 4, so that its memory traffic is that of a 256² file).
Each (case, BSDF) runs in ``--repeat`` fresh interpreters with empty kernel caches,
interleaved, so that drifting machine load hits both alike. Per interpreter: the median of
three warm renders, the first render (tracing + compilation), the kernel compile time, the
largest kernel's operation count and hash (Dr.Jit's kernel history) and the interpreter's
own peak RSS (VmHWM). Reported: median and range over the interpreters, and the btf /
principled ratio of the medians, of the slowest btf interpreter to principled's median, and
of the slowest to principled's slowest (which shows how much of the former is the machine).

Usage: python benchmarks/render_bench.py [--spp 32] [--res 256] [--repeat 10] [--update-readme]
       python benchmarks/render_bench.py --scene "preview sphere" --file 64² --repeat 3 --name render_probe
"""
import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, parse_args, run_measured, sample_btfz, sample_raw, save, table  # noqa: E402

CODE = """
import json, statistics, time
from pathlib import Path
import numpy as np
from mi_btf.env import set_variant
v = set_variant()
import drjit as dr, mitsuba as mi
import mi_btf
mi_btf.register()
kind, btf, spp, res, scene_path = {kind!r}, {btf!r}, {spp}, {res}, Path({scene!r})
params = dict(btf=btf, res=str(res), spp=str(spp), filter="bicubic" if kind == "btf, bicubic" else "bilinear")
if kind == "principled":
    from benchmarks._common import principled_scene
    scene_path = principled_scene(scene_path, btf)
    del params["btf"], params["filter"]
scene = mi.load_file(str(scene_path), parallel=False, **params)
dr.set_flag(dr.JitFlag.KernelHistory, True)
t = time.perf_counter(); img = mi.render(scene, spp=spp, seed=0); dr.eval(img); dr.sync_thread()
first = time.perf_counter() - t
hist = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
compile_s = sum(k.get("codegen_time", 0) + k.get("backend_time", 0) for k in hist) / 1e3
big = max(hist, key=lambda k: k["operation_count"])
warm = []
for seed in range(1, 4):
    t = time.perf_counter(); img = mi.render(scene, spp=spp, seed=seed); dr.eval(img); dr.sync_thread()
    warm.append(time.perf_counter() - t)
print(json.dumps({{"first_s": first, "warm_s": statistics.median(warm), "compile_s": compile_s,
                   "ops": big["operation_count"], "hash": str(big["hash"]), "peak_rss_mb": _peak(),
                   "variant": v, "mean": float(np.asarray(img).mean())}}))
"""


def tiled_btfz(btf: Path, times: int, parallax: bool = True) -> Path:
    """A version-2 file whose layers (and parallax height) are those of `btf` tiled
    times × times (same R, tables): the render-time memory traffic of a (times·H)² file,
    written in seconds; with ``parallax=False`` without the height."""
    from compress.encoder import preview_factor, preview_layer
    from mi_btf.packed import code_tensors, read_packed, tables_of, write_packed
    out = btf.with_name(f"{btf.stem}_tiled{times}{'' if parallax else '_flat'}.btfz")
    if out.is_file():
        return out
    p = read_packed(btf)
    h, w = p.meta["height"] * times, p.meta["width"] * times
    L = np.tile(np.asarray(p.L), (1, 1, times, times))
    rng = np.asarray(p.R_range, np.float64)
    sc = rng[:, :, None, None, 1]
    rq = np.where(sc > 0, np.rint((np.asarray(p.R, np.float64) - rng[:, :, None, None, 0]) / np.where(sc > 0, sc, 1)
                                  * 255), 0).clip(0, 255).astype(np.uint8)                  # the stored R, again
    f = preview_factor(h, w)
    tensors = {"L": L, "L_range": p.L_range, "R": rq, "R_range": p.R_range, "view_subset": p.view_subset,
               "view_dirs": p.view_dirs, "light_dirs": p.light_dirs, "preview": preview_layer(L[0], f),
               **tables_of("view", p.view_tri), **tables_of("light", p.light_tri)}
    if parallax and p.parallax_height is not None:
        tensors["parallax_height"] = np.tile(np.asarray(p.parallax_height), (times, times))
    coded, coding = code_tensors(tensors, "fast")            # timing only: the fast coder
    meta = dict(p.meta, height=h, width=w, preview_factor=f, coding=coding)
    meta.pop("error_report", None)
    meta["source"] = dict(meta.get("source", {}), note=f"{btf.name} layers tiled {times} x {times} (benchmark)")
    return write_packed(out, coded, meta)


SCENES = {"preview sphere": ROOT / "scenes" / "preview_sphere.xml", "cloth drape": ROOT / "scenes" / "cloth_drape.xml"}
FILES = ("64²", "256² (tiled)")     #: the 64² cloth and its layers tiled 4 × 4 (tiled_btfz)


def case_arguments(ap, name: str):
    """The options that choose the cases and the output, shared with paired_bench.py."""
    ap.add_argument("--spp", type=int, default=32, help="samples per pixel")
    ap.add_argument("--res", type=int, default=256, help="image side in pixels")
    ap.add_argument("--scene", choices=tuple(SCENES), action="append", help="only this scene (repeatable; default both)")
    ap.add_argument("--file", choices=FILES, action="append", help="only this file (repeatable; default both)")
    ap.add_argument("--name", default=name,
                    help=f"results/NAME.{{json,md}} (default {name}; a partial run should name its own)")
    ap.add_argument("--update-readme", action="store_true", help="also write the table into README.md")


def chosen_cases(a, files) -> list[tuple[str, str]]:
    """The (scene, file) cases, scenes × files, that the options of :func:`case_arguments`
    (parsed: a) choose."""
    return [(s, f) for s in SCENES for f in files if s in (a.scene or SCENES) and f in (a.file or files)]


def kernel_columns(rs) -> dict:
    """The kernel columns of the runs rs of one case: kernels, the distinct (operation count,
    hash) of the largest kernel; ops, their operation counts."""
    return {"kernels": len({(r["ops"], r["hash"]) for r in rs}), "ops": "/".join(sorted({str(r["ops"]) for r in rs}))}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    case_arguments(ap, "render")
    ap.add_argument("--repeat", type=int, default=10, help="fresh interpreters per case and BSDF, interleaved")
    a = parse_args(ap)
    b64 = sample_btfz("cloth", 64)
    files = {"64²": (tiled_btfz(b64, 1), tiled_btfz(b64, 1, parallax=False)),
             "256² (tiled)": (tiled_btfz(b64, 4), tiled_btfz(b64, 4, parallax=False))}
    raw = sample_raw("cloth", 64)                       # what b64 was compressed from
    kinds_of = lambda f: ("principled", "btf", "btf, no height") + (("btf, raw folder", "btf, bicubic") if f == "64²" else ())
    cases = chosen_cases(a, files)
    runs = {(c, k): [] for c in cases for k in kinds_of(c[1])}
    for rep in range(a.repeat):
        for case in cases:
            for kind in kinds_of(case[1]):
                btf = raw if kind == "btf, raw folder" else files[case[1]][kind == "btf, no height"]
                r = run_measured(CODE.format(kind=kind, btf=str(btf), spp=a.spp, res=a.res,
                                             scene=str(SCENES[case[0]])), cold_kernels=True)
                runs[case, kind].append(r)
                print(f"  {case[0]}, {case[1]}, {kind} #{rep + 1}: warm {r['warm_s']:.3f} s, "
                      f"{r['ops']} ops", file=sys.stderr)
    rows = []
    for case in cases:
        base = float(np.median([r["warm_s"] for r in runs[case, "principled"]]))
        base_max = float(max(r["warm_s"] for r in runs[case, "principled"]))
        for kind in kinds_of(case[1]):
            rs = runs[case, kind]
            w = np.array([r["warm_s"] for r in rs])
            rows.append({"scene": case[0], "file": case[1], "bsdf": kind, "processes": len(rs),
                         "warm_s": float(np.median(w)), "range": f"{w.min():.3f}–{w.max():.3f}",
                         "ratio": float(np.median(w)) / base, "ratio_slowest": float(w.max()) / base,
                         "ratio_slowest_both": float(w.max()) / base_max,
                         "first_s": float(np.median([r["first_s"] for r in rs])),
                         "compile_s": float(np.median([r["compile_s"] for r in rs])),
                         **kernel_columns(rs),
                         "peak_rss_mb": float(np.median([r["peak_rss_mb"] for r in rs])),
                         "variant": rs[0]["variant"]})
    text = (f"{a.res}², {a.spp} spp, {rows[0]['variant']}; each row: {a.repeat} fresh interpreters with empty "
            "kernel caches, all cases interleaved; render = median of 3 warm renders per interpreter; ratio = "
            "median / principled median, slowest = slowest interpreter / principled median (and / principled's "
            "slowest interpreter, as noisy as it); kernels = distinct "
            "(operation count, hash) of the largest kernel over the interpreters; peak RSS = the interpreter's "
            "own VmHWM (median).\n\n"
            + table(rows, [("scene", "scene", "s"), ("file", "file", "s"), ("bsdf", "BSDF", "s"),
                           ("warm_s", "render (s)", ".3f"), ("range", "range (s)", "s"),
                           ("ratio", "ratio", ".2f"), ("ratio_slowest", "slowest", ".2f"),
                           ("ratio_slowest_both", "slowest / principled's slowest", ".2f"),
                           ("first_s", "first render (s)", ".2f"), ("compile_s", "compile (s)", ".2f"),
                           ("kernels", "kernels", "d"), ("ops", "operations", "s"),
                           ("peak_rss_mb", "peak RSS (MB)", ".0f")]))
    save(a.name, rows, text)


if __name__ == "__main__":
    main()
