"""Regenerate the fuzzing seed corpus: one small valid file per reader.

    .venv/bin/python tests/corpus/make_corpus.py

4 views x 4 lights (θ 0°, 30°, 60°, 60°), 4 x 3 texels, a rank-2 BTF: a packed
file of each format version (``tiny.btfz``: version 1, ``tiny2.btfz``: version 2, both 16-bit,
C = 2; ``tiny2w.btfz``: tiny2.btfz with layers 1 and 2 stored as 2 and 1 wavelet levels), a DFMF file (``tiny.btf``, colour model 0,
float32 factors) and a UBO2003 zip (``tiny.zip``, 16 JPEGs and the sidecar).
"""
from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent.parent))


def directions() -> np.ndarray:
    from mi_btf.sampling import angles_to_dirs
    return angles_to_dirs([0, 30, 60, 60], [0, 45, 90, 270])


def values() -> np.ndarray:
    """(4, 4, 3, 4, 3) float32 rank-2 values in (0.05, 0.6)."""
    rng = np.random.default_rng(7)
    u = rng.random((2, 3 * 4))
    r = rng.random((2, 4, 4, 3)) * 0.3
    return (np.einsum("kx,kvlc->vlxc", u, r).reshape(4, 4, 3, 4, 3) + 0.05).astype(np.float32)


def with_wavelet(src: Path, dst: Path, levels):
    """`src` (version 2) rewritten with L[k] stored as levels[k] 5/3 levels (docs/format.md §3.8)."""
    import json
    import zlib

    from mi_btf import packed
    p = packed.read_packed(src)
    header, meta, start = packed.read_header(src)
    data = src.read_bytes()
    coded = {}
    for name in packed.v2_names(meta["coding"]["chunks"]):
        b, e = header[name]["data_offsets"]
        coded[name] = data[start + b:start + e]
    streams, at = [], 0
    for n in meta["coding"]["chunks"]["layers"]:
        streams.append(coded["layers"][at:at + n])
        at += n
    for k, lev in enumerate(levels):
        streams[2 * k] = zlib.compress(packed.shuffle(packed.layer_stream(np.asarray(p.L[k]), lev)), 9)
    coded["layers"] = b"".join(streams)
    meta = json.loads(json.dumps(meta))
    meta["coding"]["chunks"]["layers"] = [len(x) for x in streams]
    meta["coding"]["wavelet"] = list(levels)
    packed._write_v2(dst, coded, meta)


def main():
    from compress import compress_file
    from mi_btf.formats import write_bonn_btf, write_ubo2003
    from mi_btf.raw import write_raw
    d = directions()
    with tempfile.TemporaryDirectory() as tmp:
        raw = write_raw(Path(tmp) / "tiny.raw", values(), d, d, meta={"source": {"kind": "corpus"}})
        compress_file(raw, HERE / "tiny.btfz", subset_size=2, components=2, bits=16, progress=False, version=1)
        compress_file(raw, HERE / "tiny2.btfz", subset_size=2, components=2, bits=16, progress=False, version=2)
        with_wavelet(HERE / "tiny2.btfz", HERE / "tiny2w.btfz", [0, 2, 1])
        write_bonn_btf(raw, HERE / "tiny.btf", components=2, scalar_size=4, progress=False)
        write_ubo2003(raw, HERE / "tiny.zip", progress=False)
        shutil.rmtree(raw)
    for f in ("tiny.btfz", "tiny2.btfz", "tiny2w.btfz", "tiny.btf", "tiny.zip"):
        print(f, (HERE / f).stat().st_size, "bytes")


if __name__ == "__main__":
    main()
