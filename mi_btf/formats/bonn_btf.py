r"""Bonn ``.btf`` files in the DFMF layout of btflib (signature ``!DFMF08FCR``).

Layout (little-endian), as read and written here:

=====================  ==========================================================
signature              10 bytes, ``!DFMF08FCR`` (``!DFMF08FC`` without rotations)
header block           u32 size (of the block, this field included), u32 version,
                       3 × 80-byte strings (setup, sensor, light source), f32 ppmm,
                       3 f32 RGB scale; version > 1: u32 cosine-in-data flag;
                       version > 2: u32 n + n bytes XML; version > 3: u32 channel
                       count + per channel u32 n + n bytes name
sampling               u32 views; per view: f32 θ, f32 φ (radians), u32 lights,
                       lights × (f32 θ, f32 φ)
texels                 u32 width, u32 height
rotations              (signature ending in R) u32 n + n × 9 f32
DFMF                   u32 components, i32 colour model, 3 f32 colour mean,
                       9 f32 colour transform M (row-major)
per channel            u8 scalar size (2/4/8), u32 components k, u32 rows, u32 cols;
                       S (k), U (rows × k), S·V (cols × k), row-major
=====================  ==========================================================

Channel c of angular row i = view · lights + light and texel x = y · width + x
is :math:`D_c[i, x] = \sum_k U_c[i, k]\, (SV)_c[x, k]`. Colour models:

- 0: D is RGB;
- 11: :math:`D = (\log(Y + \epsilon), U/Y, V/Y)` with :math:`\epsilon = 10^{-5}` and
  (Y, U, V) = M · rgb, so rgb = M⁻¹ (Y, U, V) + colour mean.

Then rgb is multiplied by the RGB scale, and by cos θ_light when the file says the
cosine is not in the data (the mi-btf convention includes it). Values are never
clamped. Decoding streams view by view (the factors are memory-mapped), so the
output raw BTF can be far larger than memory.
"""
from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from ..raw import FormatError, RawWriter, open_raw
from ..sampling import angles_to_dirs, dirs_to_angles

SIGNATURES = (b"!DFMF08FCR", b"!DFMF08FC")
EPS = 1e-5
_DTYPES = {2: np.float16, 4: np.float32, 8: np.float64}
MAX_DIRS = 1 << 16
MAX_SIDE = 1 << 16


class _Reader:
    def __init__(self, path: Path, data: bytes | memoryview):
        self.path, self.buf, self.pos = path, data, 0

    def take(self, n: int, what: str) -> bytes:
        if n < 0 or self.pos + n > len(self.buf):
            raise FormatError(self.path, f"truncated while reading {what} "
                                         f"(needs {n} bytes at offset {self.pos}, file has {len(self.buf)})")
        b = bytes(self.buf[self.pos:self.pos + n])
        self.pos += n
        return b

    def u32(self, what):
        return struct.unpack("<I", self.take(4, what))[0]

    def i32(self, what):
        return struct.unpack("<i", self.take(4, what))[0]

    def f32(self, n, what):
        return np.frombuffer(self.take(4 * n, what), "<f4").astype(np.float64)

    def count(self, what, hi):
        n = self.u32(what)
        if n > hi:
            raise FormatError(self.path, f"{what} is {n}, more than {hi}")
        return n


def read_header(path) -> dict:
    """Parse and check the header and factor layout of a DFMF file against its size.
    Returns a dict with the sampling, sizes, colour model and the byte offsets of the
    factors; nothing is allocated from the header's counts before they are checked."""
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as f:
        import mmap
        if size == 0:
            raise FormatError(path, "empty file")
        mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    view = memoryview(mm)
    r = _Reader(path, view)
    sig = r.take(10, "the signature")
    if sig.startswith(b"!DFMF08FC") and not sig.startswith(b"!DFMF08FCR"):
        sig, r.pos = b"!DFMF08FC", 9
    if sig not in SIGNATURES:
        raise FormatError(path, f"signature {sig!r} is not a DFMF BTF (expected {SIGNATURES[0].decode()})")
    start = r.pos
    block = r.u32("the header size")
    version = r.u32("the header version")
    setup, sensor, light = (r.take(80, "the header strings") for _ in range(3))
    ppmm = float(r.f32(1, "ppmm")[0])
    rgb_scale = r.f32(3, "the RGB scale")
    cosine = bool(r.u32("the cosine flag")) if version > 1 else False
    xml = r.take(r.count("the XML size", size), "the XML") if version > 2 else b""
    channels = ["R", "G", "B"]
    if version > 3:
        n = r.count("the channel count", 64)
        channels = [r.take(r.count("a channel name length", 256), "a channel name").decode("latin-1")
                    for _ in range(n)]
    if r.pos - start != block:
        raise FormatError(path, f"header size field says {block} bytes, the fields take {r.pos - start}")
    if len(channels) != 3:
        raise FormatError(path, f"{len(channels)} colour channels; only 3 are supported")
    nv = r.count("the view count", MAX_DIRS)
    views, lights = [], None
    for v in range(nv):
        views.append(r.f32(2, f"view {v}"))
        nl = r.count(f"the light count of view {v}", MAX_DIRS)
        lv = r.f32(2 * nl, f"the lights of view {v}").reshape(nl, 2)
        if lights is None:
            lights = lv
        elif lv.shape != lights.shape or np.abs(lv - lights).max() > 1e-6:
            raise FormatError(path, f"view {v} has other light directions than view 0; "
                                    "mi-btf needs one light set for all views")
    if not nv or lights is None or len(lights) < 3 or nv < 3:
        raise FormatError(path, f"{nv} views and {0 if lights is None else len(lights)} lights; need at least 3 each")
    w = r.count("the width", MAX_SIDE)
    h = r.count("the height", MAX_SIDE)
    if sig.endswith(b"R"):
        nrot = r.count("the rotation count", MAX_DIRS)
        r.take(36 * nrot, "the rotations")
    r.count("the component count", 1 << 20)
    model = r.i32("the colour model")
    mean = r.f32(3, "the colour mean")
    transform = r.f32(9, "the colour transform").reshape(3, 3)
    if model not in (0, 11):
        raise FormatError(path, f"colour model {model} is not supported (0 = RGB, 11 = log-Y, U/Y, V/Y)")
    rows, cols = nv * len(lights), w * h
    factors = []
    for c in range(3):
        ss = struct.unpack("<B", r.take(1, f"channel {c} scalar size"))[0]
        if ss not in _DTYPES:
            raise FormatError(path, f"channel {c}: scalar size {ss}, expected 2, 4 or 8")
        k = r.count(f"channel {c} components", 1 << 20)
        nr, nc = r.u32(f"channel {c} rows"), r.u32(f"channel {c} columns")
        if (nr, nc) != (rows, cols):
            raise FormatError(path, f"channel {c}: factor sizes {nr} x {nc} do not match "
                                    f"{nv} views x {len(lights)} lights and {w} x {h} texels")
        need = ss * k * (1 + rows + cols)
        if r.pos + need > size:
            raise FormatError(path, f"truncated: channel {c} needs {need} bytes at offset {r.pos}, "
                                    f"file has {size}")
        factors.append({"dtype": _DTYPES[ss], "k": k, "S": r.pos, "U": r.pos + ss * k,
                        "SV": r.pos + ss * k * (1 + rows)})
        r.pos += need
    if r.pos != size:
        raise FormatError(path, f"{size - r.pos} bytes after the last factor")
    view.release()
    mm.close()
    return {"signature": sig.decode(), "version": version, "ppmm": ppmm, "rgb_scale": rgb_scale,
            "cosine_in_data": cosine, "xml": xml.decode("utf-8", "replace"), "views": np.array(views),
            "lights": lights, "width": w, "height": h, "colour_model": model, "colour_mean": mean,
            "colour_transform": transform, "factors": factors,
            "strings": [s.rstrip(b"\0").decode("latin-1") for s in (setup, sensor, light)]}


def _to_dirs(a) -> np.ndarray:
    """(N, 3) float32 unit vectors of (θ, φ) in radians (N, 2)."""
    return angles_to_dirs(*np.degrees(a).T)


def _to_angles(d) -> np.ndarray:
    """(N, 2) little-endian float32 (θ, φ) in radians, φ in [0, 2π), of (N, 3) vectors."""
    return np.radians(np.stack(dirs_to_angles(d), -1)).astype("<f4")


def _to_rgb(d, model, mean, transform):
    """(..., 3) decorrelated channels -> linear RGB."""
    if model == 0:
        return d
    y = np.exp(d[..., 0]) - EPS
    yuv = np.stack([y, d[..., 1] * y, d[..., 2] * y], -1)
    return yuv @ np.linalg.inv(transform).T + mean


def _from_rgb(rgb, model, transform):
    if model == 0:
        return rgb
    yuv = rgb @ transform.T
    y = yuv[..., 0]
    if y.min() <= -EPS:
        raise ValueError("colour model 11 needs Y > 0 everywhere")
    safe = np.where(np.abs(y) > 1e-30, y, 1e-30)
    return np.stack([np.log(y + EPS), yuv[..., 1] / safe, yuv[..., 2] / safe], -1)


def read_bonn_btf(path, out, progress: bool = True) -> Path:
    """Convert a DFMF ``.btf`` file into a raw BTF folder `out`, view by view."""
    from tqdm import tqdm
    path = Path(path)
    hd = read_header(path)
    vd, ld = _to_dirs(hd["views"]), _to_dirs(hd["lights"])
    if vd[:, 2].min() <= 1e-4 or ld[:, 2].min() <= 1e-4:
        raise FormatError(path, "directions at or below the horizon")
    lt, h, w = len(ld), hd["height"], hd["width"]
    mm = np.memmap(path, np.uint8, "r")
    f = hd["factors"]

    def arr(c, key, n):
        dt = np.dtype(f[c]["dtype"]).newbyteorder("<")
        return np.frombuffer(mm, dt, count=n, offset=f[c][key])

    sv = [arr(c, "SV", h * w * f[c]["k"]).reshape(h * w, f[c]["k"]).astype(np.float32) for c in range(3)]
    u = [arr(c, "U", len(vd) * lt * f[c]["k"]).reshape(len(vd) * lt, f[c]["k"]) for c in range(3)]
    cos_l = ld[:, 2].astype(np.float64) if not hd["cosine_in_data"] else np.ones(lt)
    meta = {"source": {"kind": "bonn-dfmf", "file": path.name, "colour_model": hd["colour_model"],
                       "cosine_in_data": hd["cosine_in_data"], "setup": hd["strings"][0]}}
    with RawWriter(out, vd, ld, h, w, meta) as wr:
        for v in tqdm(range(len(vd)), desc=f"import {path.name}", unit="view", disable=not progress):
            rows = slice(v * lt, (v + 1) * lt)
            d = np.stack([u[c][rows].astype(np.float32) @ sv[c].T for c in range(3)], -1).astype(np.float64)
            rgb = _to_rgb(d, hd["colour_model"], hd["colour_mean"], hd["colour_transform"])
            rgb = rgb * hd["rgb_scale"] * cos_l[:, None, None]
            wr.values[v] = rgb.reshape(lt, h, w, 3)
    return Path(out)


#: Rec. 709 luma and chroma differences (Y, U = B - Y, V = R - Y scaled as in BT.601).
YUV = np.array([[0.299, 0.587, 0.114], [-0.14713, -0.28886, 0.436], [0.615, -0.51499, -0.10001]])


def write_bonn_btf(raw_path, out, components: int = 32, colour_model: int = 0, scalar_size: int = 2,
                   rotations: bool = True, progress: bool = True) -> Path:
    """Export a raw BTF folder as a DFMF ``.btf`` file (cosine in the data, RGB scale 1)."""
    from ..atomic import atomic_path
    raw = open_raw(raw_path)
    v_count, lt, h, w = raw.shape
    if scalar_size not in _DTYPES:
        raise ValueError("scalar_size must be 2, 4 or 8")
    if colour_model not in (0, 11):
        raise ValueError("colour model must be 0 (RGB) or 11 (log-Y, U/Y, V/Y)")
    transform = YUV if colour_model == 11 else np.eye(3)
    rows, cols = v_count * lt, h * w
    k = max(1, min(components, rows, cols))

    def channel(c):
        """U (rows × k), S (k,), S·V (cols × k): the texel means plus the first k − 1
        principal components, from the streamed randomized PCA of the compressor
        (one view per block, so memory stays O(texels · k))."""
        from compress.pca import pca_randomized

        def block(v):
            d = _from_rgb(np.asarray(raw.values[v], np.float64), colour_model, transform)
            return np.ascontiguousarray(d[..., c].reshape(lt, cols).T, dtype=np.float32)

        m, us, vt = pca_randomized(block, [lt] * v_count, k - 1, power_iters=3)
        sv = np.concatenate([m[:, None], us], 1)                     # texel side, S folded in
        u = np.concatenate([np.ones((rows, 1)), vt.T], 1)             # angular side
        s = np.linalg.norm(sv, axis=0)
        pad = k - sv.shape[1]                                         # rank below k: zero components
        if pad > 0:
            sv, u, s = (np.pad(a, [(0, 0)] * (a.ndim - 1) + [(0, pad)]) for a in (sv, u, s))
        return u, s, sv

    sig = SIGNATURES[0] if rotations else SIGNATURES[1]
    head = struct.pack("<I", 5) + b"mi-btf export".ljust(80, b"\0") + b"synthetic".ljust(80, b"\0") \
        + b"directional".ljust(80, b"\0") + struct.pack("<f", 0.0) + struct.pack("<3f", 1, 1, 1) \
        + struct.pack("<I", 1) + struct.pack("<I", 0) + struct.pack("<I", 3) \
        + b"".join(struct.pack("<I", 1) + ch for ch in (b"R", b"G", b"B"))
    head = struct.pack("<I", len(head) + 4) + head
    vs, ls = _to_angles(raw.view_dirs), _to_angles(raw.light_dirs)
    samp = struct.pack("<I", v_count) + b"".join(v.tobytes() + struct.pack("<I", lt) + ls.tobytes() for v in vs)
    dt = np.dtype(_DTYPES[scalar_size]).newbyteorder("<")
    with atomic_path(out) as tmp, open(tmp, "wb") as f:
        f.write(sig + head + samp + struct.pack("<II", w, h))
        if rotations:
            f.write(struct.pack("<I", 0))
        f.write(struct.pack("<Ii", k, colour_model) + struct.pack("<3f", 0, 0, 0)
                + np.asarray(transform, "<f4").tobytes())
        for c in range(3):
            u, s, sv = channel(c)
            f.write(struct.pack("<BIII", scalar_size, k, rows, cols))
            for a in (s, u, sv):
                f.write(np.ascontiguousarray(a, dt).tobytes())
    return Path(out)
