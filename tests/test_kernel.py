"""One kernel per scene: the traced BSDF kernel does not depend on where numpy put its tables."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent


def _packet_ir(arr_type, values):
    """IR of a kernel that reads 8-wide packets of `values` (a Dr.Jit array)."""
    import drjit as dr
    import mitsuba as mi
    from mi_btf.drdecode import _gather_packet
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()                                  # clear
    out = sum(_gather_packet(values, dr.arange(mi.UInt32, 16), 8, True))
    dr.eval(out)
    ir = [k["ir"].getvalue() for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
    dr.set_flag(dr.JitFlag.KernelHistory, False)
    return "\n".join(ir), np.asarray(out)


@pytest.mark.parametrize("offset", [0, 4, 16, 32, 48])
def test_aligned_tables_keep_packet_gathers(variant, offset):
    """A table that starts `offset` bytes past a 64-byte boundary (numpy guarantees only 16)
    still gives packet loads once it passes through drdecode.aligned, and the same values."""
    import mitsuba as mi
    from mi_btf.arrays import ALIGN, aligned
    base = np.empty(128 * 4 + 64 + offset, np.uint8)
    start = (-base.ctypes.data) % 64 + offset
    a = base[start:start + 128 * 4].view(np.float32)
    a[:] = np.arange(128, dtype=np.float32)
    assert a.ctypes.data % 64 == offset
    b = aligned(a)
    assert b.ctypes.data % ALIGN == 0 and np.array_equal(a, b)
    ir, got = _packet_ir(mi.Float, mi.Float(b))
    if variant.startswith("llvm"):
        assert "gather_8x" in ir                        # one packet load, not 8 gathers
    expected = np.arange(16)[:, None] * 8 + np.arange(8)
    assert np.array_equal(got, expected.sum(1))


CHILD = r"""
import json, sys
import numpy as np
junk = [np.empty(int(n)) for n in sys.argv[1].split(",")]     # a different heap in every child
import drjit as dr
from mi_btf.render import load_scene
scene = load_scene("scenes/preview_sphere.xml", variant=sys.argv[2], res=32)
import mitsuba as mi
dr.set_flag(dr.JitFlag.KernelHistory, True)
dr.eval(mi.render(scene, spp=1))
k = max((k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT), key=lambda k: k["operation_count"])
print(json.dumps({"ops": k["operation_count"], "hash": str(k["hash"])}))
"""


def test_same_kernel_in_fresh_processes(variant, tmp_path):
    """The preview sphere, loaded as `mi-btf render` loads it, traces to one kernel
    (operation count and hash) in fresh interpreters whose heaps differ (before: 3 variants
    in 14 processes from table alignment, and emitter ids numbered by loader threads)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "HOME": str(tmp_path)}
    seen = set()
    for junk in ("1", "3,5", "7,2,9", "33,1", "2", "100"):
        out = subprocess.run([sys.executable, "-c", CHILD, junk, variant], cwd=ROOT, env=env,
                             capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
        r = json.loads(out.stdout.strip().splitlines()[-1])
        seen.add((r["ops"], r["hash"]))
    assert len(seen) == 1, seen
