"""DFMF .btf → packed file straight from the factors (compress.dfmf), against import + compress."""
import json
import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from compress import compress_file
from compress.dfmf import compress_dfmf_file
from mi_btf import sampling
from mi_btf.decode import decode_image
from mi_btf.formats import read_bonn_btf, write_bonn_btf
from mi_btf.packed import read_packed
from mi_btf.raw import FormatError

ROOT = Path(__file__).resolve().parent.parent


def dfmf_bytes(dirs, w, h, factors, model=0, cosine=True) -> bytes:
    """A DFMF file (``!DFMF08FCR``, version 2, float32 factors) with views = lights =
    `dirs` and per channel (U (rows × k), SV (texels × k)), laid out as btflib reads it."""
    P = struct.pack
    th, ph = np.radians(np.stack(sampling.dirs_to_angles(dirs), -1)).T
    head = (P("<I", 2) + b"test".ljust(80, b"\0") * 3 + P("<f", 0) + P("<3f", 1, 1, 1) + P("<I", int(cosine)))
    head = P("<I", len(head) + 4) + head
    lights = b"".join(P("<2f", a, b) for a, b in zip(th, ph))
    out = [b"!DFMF08FCR", head, P("<I", len(dirs))]
    out += [P("<2f", a, b) + P("<I", len(dirs)) + lights for a, b in zip(th, ph)]
    out += [P("<III", w, h, 0), P("<Ii", factors[0][0].shape[1], model), P("<3f", 0, 0, 0),
            P("<9f", *np.eye(3).ravel())]
    for u, sv in factors:
        k = u.shape[1]
        out += [P("<BIII", 4, k, len(u), len(sv)), np.ones(k, "<f4").tobytes(), np.asarray(u, "<f4").tobytes(),
                np.asarray(sv, "<f4").tobytes()]
    return b"".join(out)


@pytest.mark.parametrize("cosine", [True, False])
def test_direct_equals_import_then_compress(tmp_path, cloth_raw, cosine):
    """The same file two ways (exact PCA both): decoded values agree to 1e-3 relative RMSE
    at measured pairs, and so do the error reports; with the cosine in the data or not."""
    btf = write_bonn_btf(cloth_raw, tmp_path / "c.btf", components=20, scalar_size=4, progress=False)
    if not cosine:                                              # the flag after signature, size, version,
        data = bytearray(btf.read_bytes())                      # 3 x 80 strings, ppmm, RGB scale
        data[10 + 4 + 4 + 240 + 4 + 12:][:4] = b"\0\0\0\0"
        btf.write_bytes(bytes(data))
    m_direct = compress_dfmf_file(btf, tmp_path / "direct.btfz", components=6, progress=False)
    m_via = compress_file(read_bonn_btf(btf, tmp_path / "c.raw", progress=False), tmp_path / "via.btfz",
                          components=6, method="exact", progress=False)
    a, b = read_packed(tmp_path / "direct.btfz"), read_packed(tmp_path / "via.btfz")
    pairs = [(v, l) for v in range(0, 81, 5) for l in range(0, 81, 7)]
    da = np.stack([decode_image(a, v, l) for v, l in pairs]).astype(np.float64)
    db = np.stack([decode_image(b, v, l) for v, l in pairs]).astype(np.float64)
    assert np.linalg.norm(da - db) / np.linalg.norm(db) < 1e-3
    for key in ("rmse", "peak"):
        assert m_direct["error_report"][key] == pytest.approx(m_via["error_report"][key], rel=1e-4), key
    assert m_direct["source"]["conversion"] == "from the factors"


def test_direct_compression_counts_its_steps(tmp_path, cloth_raw, finished_bars):
    """The direct path's bar counts one step per subset and one per view and ends full."""
    btf = write_bonn_btf(cloth_raw, tmp_path / "c.btf", components=4, progress=False)
    compress_dfmf_file(btf, tmp_path / "d.btfz", components=2, subset_size=3, progress=True)
    assert ("compress c.btf", 27 + 81, 27 + 81) in finished_bars, finished_bars


def test_direct_compression_defaults_are_compress_defaults(tmp_path, cloth_raw):
    """Without options the direct path makes the file compress makes of the imported raw:
    the same components, subsets, bits, quantization and version."""
    btf = write_bonn_btf(cloth_raw, tmp_path / "c.btf", components=12, progress=False)
    direct = compress_dfmf_file(btf, tmp_path / "d.btfz", progress=False)
    via = compress_file(read_bonn_btf(btf, tmp_path / "c.raw", progress=False), tmp_path / "v.btfz", progress=False)
    keys = ("components", "subsets", "subset_size", "bits", "quantization", "version", "views", "lights")
    assert {k: direct[k] for k in keys} == {k: via[k] for k in keys}
    assert direct["components"] == 8 and direct["version"] == 2


def test_colour_model_11_is_refused(tmp_path):
    d = sampling.directions("ubo2003")[:9]
    rng = np.random.default_rng(0)
    f = [(rng.random((81, 2)), rng.random((4, 2))) for _ in range(3)]
    path = tmp_path / "m11.btf"
    path.write_bytes(dfmf_bytes(d, 2, 2, f, model=11))
    with pytest.raises(FormatError, match="m11.btf: colour model 11 is not linear in its factors"):
        compress_dfmf_file(path, tmp_path / "x.btfz", progress=False)
    assert not (tmp_path / "x.btfz").exists()


def test_memory_follows_the_factors(tmp_path):
    """81 × 81 directions at 256² texels (a 5.2 GB raw as float32) from a 1.2 MB file of
    rank-4 factors: converted in a child whose own peak RSS (VmHWM) stays under 1 GB,
    through the CLI, and the result is exact at full rank (C = 12 ≥ 3 · 4)."""
    d = sampling.directions("ubo2003")
    rng = np.random.default_rng(1)
    f = [(rng.random((81 * 81, 4)) * 0.1, rng.random((256 * 256, 4))) for _ in range(3)]
    path = tmp_path / "big.btf"
    path.write_bytes(dfmf_bytes(d, 256, 256, f))
    out = tmp_path / "big.btfz"
    code = ("import sys, json\nfrom mi_btf.cli import main\n"
            f"rc = main(['compress', {str(path)!r}, '-o', {str(out)!r}, '-C', '12', '--bits', '16', '--format-version', '1', '-q'])\n"
            "hwm = [int(l.split()[1]) for l in open('/proc/self/status') if l.startswith('VmHWM')][0] / 1024\n"
            "print(json.dumps({'rc': rc, 'hwm_mb': hwm}))\n")
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    r = json.loads(res.stdout.strip().splitlines()[-1])
    assert r["rc"] == 0 and r["hwm_mb"] < 1024, r
    p = read_packed(out)
    for v, l in ((0, 0), (40, 77), (80, 3)):
        ref = np.stack([f[c][0][v * 81 + l] @ f[c][1].T for c in range(3)], -1).reshape(256, 256, 3)
        assert np.abs(decode_image(p, v, l) - ref).max() < 1e-3 * ref.max(), (v, l)
