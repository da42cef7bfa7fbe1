"""Rendering cost of the btf BSDF against Mitsuba's principled BSDF with a bitmap base colour.

The same scene (scenes/preview_sphere.xml: sphere, environment map, sun), the same
resolution and spp; each BSDF in fresh interpreters, interleaved, the median one reported:
its warm render time (best of three renders after the first, kernels cached), the first
render (with tracing and compilation, from an empty kernel cache), the kernel compile time
from Dr.Jit's kernel history, and the peak resident memory.
Usage: python benchmarks/render_bench.py [--spp 32] [--res 256] [--repeat 5]
"""
import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, run_measured, sample_btfz, save, table  # noqa: E402

CODE = """
import json, time
import numpy as np
from mi_btf.env import set_variant
v = set_variant()
import drjit as dr, mitsuba as mi
import mi_btf
mi_btf.register()
from mi_btf.packed import read_packed
kind, btf, spp, res = {kind!r}, {btf!r}, {spp}, {res}
params = dict(btf=btf, res=str(res), spp=str(spp))
scene = mi.load_file({scene!r}, **params)
if kind == "principled":
    # same scene, the sphere's BSDF swapped for principled with the BTF's mean colour as a bitmap
    p = read_packed(btf)
    from mi_btf.decode import decode_image
    albedo = np.clip(decode_image(p, 0, 0) * np.pi, 0, 1).astype(np.float32)   # head-on view and light
    tex = {{"type": "bitmap", "bitmap": mi.Bitmap(albedo, mi.Bitmap.PixelFormat.RGB),
           "raw": True, "to_uv": mi.ScalarTransform4f().scale([12, 6, 1])}}
    bsdf = mi.load_dict({{"type": "principled", "base_color": tex, "roughness": 0.6}})
    d = {{"type": "scene", "integrator": scene.integrator(), "sensor": scene.sensors()[0]}}
    d.update({{f"e{{i}}": e for i, e in enumerate(scene.emitters())}})
    d["sphere"] = {{"type": "ply", "filename": {mesh!r}, "face_normals": False, "bsdf": bsdf}}
    scene = mi.load_dict(d)
dr.set_flag(dr.JitFlag.KernelHistory, True)
t = time.perf_counter(); img = mi.render(scene, spp=spp, seed=0); dr.eval(img); dr.sync_thread()
first = time.perf_counter() - t
hist = dr.kernel_history()
compile_ms = sum(k.get("codegen_time", 0) + k.get("backend_time", 0) for k in hist)
warm = []
for seed in range(1, 4):
    t = time.perf_counter(); img = mi.render(scene, spp=spp, seed=seed); dr.eval(img); dr.sync_thread()
    warm.append(time.perf_counter() - t)
warm = min(warm)
print(json.dumps({{"first_s": first, "warm_s": warm, "compile_s": compile_ms / 1e3, "peak_rss_mb": _peak(),
                   "variant": v, "mean": float(np.asarray(img).mean())}}))
"""


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--spp", type=int, default=32)
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--repeat", type=int, default=5, help="fresh interpreters per BSDF, interleaved")
    a, _ = ap.parse_known_args()
    btf = sample_btfz("cloth", 64)
    kinds = ("principled", "btf")
    runs = {k: [] for k in kinds}
    for rep in range(a.repeat):      # interleaved, so that drifting machine load hits both alike
        for kind in kinds:
            r = run_measured(CODE.format(kind=kind, btf=str(btf), spp=a.spp, res=a.res,
                                         scene=str(ROOT / "scenes" / "preview_sphere.xml"),
                                         mesh=str(ROOT / "scenes" / "meshes" / "sphere.ply")), cold_kernels=True)
            runs[kind].append(r)
            print(f"  {kind} #{rep + 1}: warm {r['warm_s']:.2f} s, first {r['first_s']:.2f} s", file=sys.stderr)
    rows = []
    for kind in kinds:       # the median interpreter of each kind (its warm time; the rest from the same run)
        rs = sorted(runs[kind], key=lambda r: r["warm_s"])
        r = dict(rs[len(rs) // 2], bsdf=kind, warm_range=f"{rs[0]['warm_s']:.2f}–{rs[-1]['warm_s']:.2f}")
        rows.append(r)
    for r in rows:
        r["ratio"] = r["warm_s"] / rows[0]["warm_s"]
    text = (f"scenes/preview_sphere.xml at {a.res}², {a.spp} spp, path tracer depth 3, {rows[0]['variant']}; "
            f"median of {a.repeat} fresh interpreters per BSDF, run interleaved:\n\n"
            + table(rows, [("bsdf", "BSDF", "s"), ("warm_s", "render (s)", ".2f"), ("warm_range", "range (s)", "s"),
                           ("ratio", "time / principled", ".2f"), ("first_s", "first render (s)", ".2f"),
                           ("compile_s", "kernel compile (s)", ".2f"), ("peak_rss_mb", "peak RSS (MB)", ".0f")]))
    save("render", rows, text)


if __name__ == "__main__":
    main()
