"""Array helpers shared by the decoders and the compressor."""
from __future__ import annotations

import numpy as np

ALIGN = 64           # bytes: the widest alignment Dr.Jit's LLVM back end asks of a packet source


def aligned(a, dtype=None) -> np.ndarray:
    """`a` as a C-contiguous array whose data starts on an :data:`ALIGN`-byte boundary
    (a copy only when it does not already).

    On the LLVM back end Dr.Jit maps a host array without copying and marks it *unaligned*
    unless its address is a multiple of min(64, vector width × item size); a packet gather
    from an unaligned source silently becomes one gather per value. numpy aligns to 16
    bytes only, so without this the traced kernel, its speed and its hash depended on
    where malloc happened to put each table: a different kernel in different processes.

    BLAS is alignment-sensitive too: a matrix product may peel its first elements off
    differently, so the compressor's kernels (:mod:`compress.passes`) align every array
    they get, and a file's bytes do not depend on where a worker unpickled its inputs.
    """
    a = np.asarray(a, dtype)
    if a.flags.c_contiguous and a.ctypes.data % ALIGN == 0:
        return a
    buf = np.empty(a.nbytes + ALIGN, np.uint8)
    off = (-buf.ctypes.data) % ALIGN
    out = buf[off:off + a.nbytes].view(a.dtype).reshape(a.shape)
    out[...] = a
    return out
