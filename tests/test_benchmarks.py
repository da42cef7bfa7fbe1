"""The timing benchmarks time the kernel a user's render runs: one scene loaded at a time.

Mitsuba's BSDF call traces every BSDF alive in the process, so a process that holds two
scenes traces both scenes' BSDFs into each kernel and dispatches between them (README,
"Rendering": 5 530 operations for either preview-sphere scene instead of 4 696 / 3 025).
"""
import gc
import json
import sys
import weakref
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))


def test_sampling_bench_times_one_scene_at_a_time(monkeypatch):
    """sampling_bench._timed renders each scene while it is the only one alive, a warm-up
    and a timed render per scene and round, in alternating order."""
    import sampling_bench as sb

    alive, seen = weakref.WeakSet(), []

    class Scene:
        def __init__(self, name):
            self.name = name

    def maker(name):
        def make():
            s = Scene(name)
            alive.add(s)
            return s
        return make

    def render(scene, spp, seed):
        gc.collect()
        seen.append((scene.name, len(alive), seed))

    monkeypatch.setattr(sb, "_render", render)
    times = sb._timed({"cosine": maker("cosine"), "data": maker("data")}, 4, rounds=3)
    assert {k: len(v) for k, v in times.items()} == {"cosine": 3, "data": 3}
    assert len(seen) == 12 and {n for _, n, _ in seen} == {1}
    timed = [(name, seed) for name, _, seed in seen if seed != 999]
    assert timed == [("cosine", 1000), ("data", 1000), ("data", 1001), ("cosine", 1001),
                     ("cosine", 1002), ("data", 1002)]
    cpu = {}
    wall = sb._timed({"cosine": maker("cosine"), "data": maker("data")}, 4, rounds=2, cpu=cpu)
    assert {k: len(v) for k, v in cpu.items()} == {k: len(v) for k, v in wall.items()} == {"cosine": 2, "data": 2}
    assert all(t >= 0 for v in cpu.values() for t in v)


def test_paired_bench_times_the_kernel_of_a_scene_alone(cloth_btfz, variant):
    """paired_bench's interpreter reports, for every timed btf render, the kernel that the
    same scene traces in a process of its own (one value over the rounds), not the kernel of
    both scenes' BSDFs."""
    import paired_bench as pb
    from _common import run_measured
    from render_bench import SCENES
    scene = str(SCENES["preview sphere"])
    out = run_measured(pb.CODE.format(btf=str(cloth_btfz), spp=1, res=16, rounds=2, scene=scene))
    alone = run_measured(f"""
import json
from mi_btf.env import set_variant
set_variant()
import drjit as dr, mitsuba as mi
import mi_btf
mi_btf.register()
dr.set_flag(dr.JitFlag.KernelHistory, True)
s = mi.load_file({scene!r}, parallel=False, btf={str(cloth_btfz)!r}, filter="bilinear", res="16", spp="1")
dr.eval(mi.render(s, spp=1, seed=1))
dr.kernel_history()
dr.eval(mi.render(s, spp=1, seed=1))            # warm, as the benchmark times it
big = max((k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT), key=lambda k: k["operation_count"])
print(json.dumps({{"ops": big["operation_count"], "hash": str(big["hash"])}}))
""")
    assert out["kernels_in_process"] == 1
    assert (out["ops"], out["hash"]) == (alone["ops"], alone["hash"]), json.dumps([out, alone])
    assert out["btf_s"] > 0 and out["principled_s"] > 0


def test_sampler_probe_alias_tables_sample_their_density(variant):
    """sampler_probe's alias tables: the effective probabilities of the stored (truncated)
    thresholds are those of the table within float precision, and the Dr.Jit pick over a fine
    uniform grid of u lands in each entry with its effective probability (within a grid step
    per entry that gives it mass), the remainders uniform within it."""
    import mitsuba as mi
    import numpy as np
    import sampler_probe as sp
    rng = np.random.default_rng(3)
    pmf = rng.random((40, 32)) ** 6                        # peaked tables, as a glossy lobe's
    pmf[:, rng.random(32) < 0.3] = 0.0                     # and cells of no mass
    pmf[0] = 0.0                                           # a table of no mass: uniform
    packed, eff = sp.alias_tables(pmf)
    want = np.where(pmf.sum(1, keepdims=True) > 0, pmf / np.maximum(pmf.sum(1, keepdims=True), 1e-300), 1 / 32)
    assert np.allclose(eff.sum(1), 1.0, atol=1e-12)
    assert np.abs(eff - want).max() < 1e-6
    assert np.all(eff[want == 0] == 0)                      # a cell of no mass is never chosen
    m = 1 << 14                                            # u on a grid finer than the thresholds' steps
    u = (np.arange(m) + 0.5) / m
    table = mi.UInt32(np.ascontiguousarray(packed.ravel()))
    t = np.repeat(np.arange(len(pmf)), m)
    idx, rem = sp._alias_pick(table, mi.UInt32(t * 32), 32, mi.Float(np.tile(u, len(pmf)).astype(np.float32)), True)
    idx, rem = np.asarray(idx.numpy()).reshape(len(pmf), m), np.asarray(rem.numpy()).reshape(len(pmf), m)
    freq = np.stack([np.bincount(row, minlength=32) for row in idx]) / m
    assert np.abs(freq - eff).max() < 2.0 / m * 32        # each of the 32 entries' slices: within a grid step
    assert 0.0 <= rem.min() and rem.max() < 1.0 and abs(rem.mean() - 0.5) < 0.01
