"""Rendering cost of the btf BSDF against principled + bitmap, paired within each process.

The cases of render_bench.py (scenes/preview_sphere.xml and scenes/cloth_drape.xml, the 64²
cloth and the 256² tiled file), with the principled stand-in of
``_common.principled_scene``. Each of ``--repeat`` fresh interpreters (empty kernel caches)
renders the two scenes in turn for ``--rounds`` rounds (btf first in even rounds, principled
first in odd ones). In each round a scene is loaded, rendered once (traced; compiled in the
first round, then found in the kernel cache), rendered again and timed (a warm render, as in
render_bench.py), and released before the other is loaded: Mitsuba's BSDF call traces every
BSDF alive in the process, so with both scenes loaded each scene's kernel would hold both
BSDFs and dispatch between them (5 530 operations instead of 4 696 and 3 025 on the preview
sphere), and neither would be the kernel a user's render runs. The btf kernel's operation
count and hash are recorded in every round (one value per process where the kernel repeats).
Its ratio is the median of the rounds' btf / principled times: both renders of a round run
within seconds, so machine load that drifts over minutes (other tenants of a shared host)
cancels, where render_bench.py, one BSDF per interpreter, compares interpreters minutes
apart. Reported per case: the median and range of the interpreters' ratios (the issue's
goal: median ≤ 1.3, slowest ≤ 1.5), the medians of their btf and principled times, and the
distinct kernels; and the same ratios of the renders' process CPU time (all threads), which
leaves out the time a shared host takes from this machine's CPUs (wall-time ratios include
it, and scatter more over the interpreters: benchmarks/results/paired_cpu.md).

Usage: python benchmarks/paired_bench.py [--spp 32] [--res 256] [--repeat 10] [--rounds 8] [--update-readme]
       python benchmarks/paired_bench.py --scene "preview sphere" --file 64² --repeat 3 --name paired_probe
"""
import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import parse_args, run_measured, sample_btfz, save, table  # noqa: E402
from render_bench import SCENES, case_arguments, chosen_cases, kernel_columns, tiled_btfz  # noqa: E402

CODE = """
import gc, json, statistics, time
from pathlib import Path
from mi_btf.env import set_variant
v = set_variant()
import drjit as dr, mitsuba as mi
import mi_btf
from benchmarks._common import principled_scene
mi_btf.register()
btf, spp, res, rounds, scene_path = {btf!r}, {spp}, {res}, {rounds}, Path({scene!r})
params = dict(res=str(res), spp=str(spp))
paths = {{"btf": scene_path, "principled": principled_scene(scene_path, btf)}}
dr.set_flag(dr.JitFlag.KernelHistory, True)

def render(scene, seed):
    t, c = time.perf_counter(), time.process_time()
    img = mi.render(scene, spp=spp, seed=seed); dr.eval(img); dr.sync_thread()
    return time.perf_counter() - t, time.process_time() - c

def timed(kind, seed):
    # the only scene alive while it renders: a symbolic call traces every registered BSDF, so
    # with both scenes loaded each kernel would hold both BSDFs and dispatch between them
    extra = dict(btf=btf, filter="bilinear") if kind == "btf" else {{}}
    scene = mi.load_file(str(paths[kind]), parallel=False, **params, **extra)
    render(scene, seed)                             # traced, and compiled or found in the kernel cache
    dr.kernel_history()
    t = render(scene, seed)                         # warm, as a user's next render of the scene: (wall, CPU)
    big = max((k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT),
              key=lambda k: k["operation_count"])
    del scene
    gc.collect()
    return t, (big["operation_count"], str(big["hash"]))

times, cpu, kernels = {{"btf": [], "principled": []}}, {{"btf": [], "principled": []}}, set()
for r in range(rounds):
    for k in (("btf", "principled") if r % 2 == 0 else ("principled", "btf")):
        (t, c), kern = timed(k, r + 1)
        times[k].append(t)
        cpu[k].append(c)
        if k == "btf":
            kernels.add(kern)
ratios = [b / p for b, p in zip(times["btf"], times["principled"])]
ratios_cpu = [b / p for b, p in zip(cpu["btf"], cpu["principled"])]
(ops, h), = kernels if len(kernels) == 1 else [(-1, "/".join(sorted(h for _, h in kernels)))]
print(json.dumps({{"ratio": statistics.median(ratios), "ratio_cpu": statistics.median(ratios_cpu), "btf_s": statistics.median(times["btf"]),
                   "principled_s": statistics.median(times["principled"]), "ops": ops,
                   "hash": h, "kernels_in_process": len(kernels), "variant": v}}))
"""


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    case_arguments(ap, "paired")
    ap.add_argument("--repeat", type=int, default=10, help="fresh interpreters per case")
    ap.add_argument("--rounds", type=int, default=8, help="paired renders per interpreter")
    a = parse_args(ap)
    b64 = sample_btfz("cloth", 64)
    files = {"64²": tiled_btfz(b64, 1), "256² (tiled)": tiled_btfz(b64, 4)}
    cases = chosen_cases(a, files)
    runs = {c: [] for c in cases}
    for rep in range(a.repeat):
        for case in cases:
            r = run_measured(CODE.format(btf=str(files[case[1]]), spp=a.spp, res=a.res, rounds=a.rounds,
                                         scene=str(SCENES[case[0]])), cold_kernels=True)
            runs[case].append(r)
            print(f"  {case[0]}, {case[1]} #{rep + 1}: btf / principled {r['ratio']:.3f} (CPU {r['ratio_cpu']:.3f}) "
                  f"({r['btf_s']:.3f} / {r['principled_s']:.3f} s), {r['ops']} ops", file=sys.stderr)
    rows = []
    for case in cases:
        rs = runs[case]
        q = np.array([r["ratio"] for r in rs])
        qc = np.array([r["ratio_cpu"] for r in rs])
        rows.append({"scene": case[0], "file": case[1], "processes": len(rs), "ratio": float(np.median(q)),
                     "range": f"{q.min():.2f}–{q.max():.2f}", "slowest": float(q.max()),
                     "ratio_cpu": float(np.median(qc)), "range_cpu": f"{qc.min():.2f}–{qc.max():.2f}",
                     "slowest_cpu": float(qc.max()),
                     "btf_s": float(np.median([r["btf_s"] for r in rs])),
                     "principled_s": float(np.median([r["principled_s"] for r in rs])),
                     **kernel_columns(rs), "variant": rs[0]["variant"]})
    text = (f"{a.res}², {a.spp} spp, {rows[0]['variant']}; each row: {a.repeat} fresh interpreters with empty "
            f"kernel caches, each rendering the btf and the principled scene in turn for {a.rounds} rounds, one "
            "scene loaded at a time (a warm render of each, timed, after one untimed); "
            "ratio = median over the interpreters of each one's median btf / principled time of a round "
            "(range and slowest: over the interpreters); render times: medians over the interpreters of "
            "their medians; kernels = distinct (operation count, hash) of the btf scene's largest kernel; "
            "CPU: the same ratios of the process CPU time of the renders (all threads), which leaves out the "
            "time a shared host takes from this machine.\n\n"
            + table(rows, [("scene", "scene", "s"), ("file", "file", "s"), ("processes", "processes", "d"),
                           ("ratio", "btf / principled", ".2f"), ("range", "range", "s"),
                           ("ratio_cpu", "CPU", ".2f"), ("range_cpu", "CPU range", "s"),
                           ("btf_s", "btf (s)", ".3f"), ("principled_s", "principled (s)", ".3f"),
                           ("kernels", "kernels", "d"), ("ops", "operations", "s")]))
    save(a.name, rows, text)


if __name__ == "__main__":
    main()
