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
(file row 0 is the top scanline, x runs fastest) is
:math:`D_c[i, x] = \sum_k U_c[i, k]\, (SV)_c[x, k]`. Colour models, decoded as
Bonn's btflib does (``undecorrelate.m``):

- 0: D is RGB;
- 11: :math:`Y = e^{D_0} - \epsilon`, :math:`U = D_1 (Y + \epsilon)`,
  :math:`V = D_2 (Y + \epsilon)` with :math:`\epsilon = 10^{-5}`, then
  rgb = :data:`YUV_TO_RGB` · (Y, U, V), a fixed BT.601 matrix. The file's colour
  mean and transform are not used (btflib uses them only for model 3); a transform
  that is not :data:`RGB_TO_YUV` gets a warning.

The header's RGB scale is read and reported but not applied, as in btflib and
``btf.hh``. Values are multiplied by cos θ_light when the file says the cosine is
not in the data (the mi-btf convention includes it), and never clamped. Decoding
streams view by view and texel block by texel block (the factors are
memory-mapped), so memory stays bounded and the output raw BTF can be far larger
than memory; :class:`~mi_btf.raw.RawWriter` refuses it up front when the
destination's disk cannot hold it.
"""
from __future__ import annotations

import struct
import warnings
from pathlib import Path

import numpy as np

from ..raw import FormatError, RawWriter, open_raw
from ..sampling import angles_to_dirs, dirs_to_angles

SIGNATURES = (b"!DFMF08FCR", b"!DFMF08FC")
EPS = 1e-5
_DTYPES = {2: np.float16, 4: np.float32, 8: np.float64}
MAX_DIRS = 1 << 16
MAX_SIDE = 1 << 16
BLOCK_BYTES = 64 << 20        #: float64 bytes of one decoded block (bounds the import's memory)

#: BT.601 YUV (U = 0.492 (B − Y), V = 0.877 (R − Y)): the forward matrix a model-11 file stores
RGB_TO_YUV = np.array([[0.299, 0.587, 0.114], [-0.14713, -0.28886, 0.436], [0.615, -0.51499, -0.10001]])
#: btflib's fixed inverse (``undecorrelate.m``, ``mat_YUV2RGB``)
YUV_TO_RGB = np.array([[1.0, 0.0, 1.13983], [1.0, -0.39465, -0.5806], [1.0, 2.03211, 0.0]])
_RGB_TO_YUV_EXACT = np.linalg.inv(YUV_TO_RGB)        #: the encoder's RGB -> YUV, exactly what the reader inverts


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

    def count(self, what, hi, lo=0):
        n = self.u32(what)
        if not lo <= n <= hi:
            raise FormatError(self.path, f"{what} is {n}, outside [{lo}, {hi}]")
        return n

    def angles(self, n, what):
        """(n, 2) float64 (θ, φ) in radians; θ in [0, π/2], φ finite."""
        a = self.f32(2 * n, what).reshape(n, 2)
        if not np.all(np.isfinite(a)) or a[:, 0].min(initial=0) < 0 or a[:, 0].max(initial=0) > np.pi / 2 + 1e-6:
            raise FormatError(self.path, f"{what}: angles must be finite with θ in [0, π/2] radians")
        return a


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
    if not np.all(np.isfinite(rgb_scale)):
        raise FormatError(path, f"the RGB scale {rgb_scale.tolist()} is not finite")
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
    nv = r.count("the view count", MAX_DIRS, 3)
    views, lights = [], None
    for v in range(nv):
        views.append(r.angles(1, f"view {v}")[0])
        nl = r.count(f"the light count of view {v}", MAX_DIRS, 3)
        lv = r.angles(nl, f"the lights of view {v}")
        if lights is None:
            lights = lv
        elif lv.shape != lights.shape or np.abs(lv - lights).max() > 1e-6:
            raise FormatError(path, f"view {v} has other light directions than view 0; "
                                    "mi-btf needs one light set for all views")
    w = r.count("the width", MAX_SIDE, 1)
    h = r.count("the height", MAX_SIDE, 1)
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
        k = r.count(f"channel {c} components", 1 << 20, 1)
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


def header_dirs(path, hd) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) view and (L, 3) light unit directions of the header `hd` of DFMF file `path`;
    refuses a set with a direction within cos θ <= 1e-4 of the horizon."""
    vd, ld = _to_dirs(hd["views"]), _to_dirs(hd["lights"])
    if vd[:, 2].min() <= 1e-4 or ld[:, 2].min() <= 1e-4:
        raise FormatError(path, "directions at or below the horizon")
    return vd, ld


def _to_angles(d) -> np.ndarray:
    """(N, 2) little-endian float32 (θ, φ) in radians, φ in [0, 2π), of (N, 3) vectors."""
    return np.radians(np.stack(dirs_to_angles(d), -1)).astype("<f4")


def _to_rgb(d, model):
    """(..., 3) decorrelated channels -> linear RGB (btflib's ``undecorrelate``)."""
    if model == 0:
        return d
    y = np.exp(np.minimum(d[..., 0], 700.0)) - EPS          # 700: below float64 overflow
    yuv = np.stack([y, d[..., 1] * (y + EPS), d[..., 2] * (y + EPS)], -1)
    return yuv @ YUV_TO_RGB.T


def _check_factors(path, mm, f, rows, cols):
    """Refuse non-finite S, U or S·V values (read block by block, nothing kept)."""
    for c, fc in enumerate(f):
        dt = np.dtype(fc["dtype"]).newbyteorder("<")
        n = fc["k"] * (1 + rows + cols)
        step = max(1, BLOCK_BYTES // dt.itemsize)
        for b in range(0, n, step):
            part = np.frombuffer(mm, dt, count=min(step, n - b), offset=fc["S"] + b * dt.itemsize)
            if not np.all(np.isfinite(part)):
                raise FormatError(path, f"channel {c}: non-finite factor values")


def read_bonn_btf(path, out, progress: bool = True, store: str = "zarr", compression: str = "none") -> Path:
    """Convert a DFMF ``.btf`` file into a raw BTF folder `out`, view by view (`store`,
    `compression`: as :class:`~mi_btf.raw.RawWriter`)."""
    from tqdm import tqdm
    path = Path(path)
    hd = read_header(path)
    vd, ld = header_dirs(path, hd)
    lt, h, w = len(ld), hd["height"], hd["width"]
    if hd["colour_model"] == 11 and np.abs(hd["colour_transform"] - RGB_TO_YUV).max() > 1e-3:
        warnings.warn(f"{path}: the stored colour transform is not the BT.601 RGB -> YUV matrix; decoding "
                      "colour model 11 with the fixed matrix, as btflib does", stacklevel=2)
    mm = np.memmap(path, np.uint8, "r")
    f = hd["factors"]
    _check_factors(path, mm, f, len(vd) * lt, h * w)

    def arr(c, key, n):
        dt = np.dtype(f[c]["dtype"]).newbyteorder("<")
        return np.frombuffer(mm, dt, count=n, offset=f[c][key])

    sv = [arr(c, "SV", h * w * f[c]["k"]).reshape(h * w, f[c]["k"]) for c in range(3)]
    u = [arr(c, "U", len(vd) * lt * f[c]["k"]).reshape(len(vd) * lt, f[c]["k"]) for c in range(3)]
    cos_l = ld[:, 2].astype(np.float64) if not hd["cosine_in_data"] else np.ones(lt)
    block = max(1, BLOCK_BYTES // (lt * 3 * 8))                      # texels decoded at once
    meta = {"source": {"kind": "bonn-dfmf", "file": path.name, "colour_model": hd["colour_model"],
                       "cosine_in_data": hd["cosine_in_data"], "rgb_scale": hd["rgb_scale"].tolist(),
                       "setup": hd["strings"][0]}}
    with RawWriter(out, vd, ld, h, w, meta, source=path, store=store, compression=compression) as wr:
        view = np.empty((lt, h * w, 3), np.float32)
        for v in tqdm(range(len(vd)), desc=f"import {path.name}", unit="view", disable=not progress):
            rows = slice(v * lt, (v + 1) * lt)
            for x0 in range(0, h * w, block):
                xs = slice(x0, min(x0 + block, h * w))
                d = np.stack([u[c][rows].astype(np.float64) @ sv[c][xs].astype(np.float64).T
                              for c in range(3)], -1)
                rgb = _to_rgb(d, hd["colour_model"]) * cos_l[:, None, None]
                if not np.all(np.isfinite(rgb)):
                    raise FormatError(path, f"view {v} decodes to non-finite values")
                view[:, xs] = rgb
            wr.values[v] = view.reshape(lt, h, w, 3)
    return Path(out)


def _refine_fit(target_of_view, v_count, lt, u, sv, iters, weight_of_view=None, label="", progress=False):
    r"""Refit one rank-k colour-model-11 channel so that what a reader decodes is closest.

    A model-11 file stores :math:`D = U\,(SV)^T` per channel and the reader decodes
    :math:`\hat Y = e^{D_1} - ε` and :math:`\hat U = D_2 ∘ (\hat Y + ε)` (likewise V). An SVD
    of :math:`\log(Y + ε)` or :math:`U / (Y + ε)` spends its rank on relative error, most of it
    in dark entries that hardly count in RGB. This minimises the decoded error itself,

    .. math:: f(U, SV) = \tfrac12 \lVert g(U (SV)^T) - T \rVert^2 / \lVert T \rVert^2,

    with :math:`g(D) = e^D - ε` (luminance, ``weight_of_view`` None) or :math:`g(D) = D ∘ W`
    (chroma, W = :math:`\hat Y + ε`), by L-BFGS over both factors from the given start. With
    :math:`G = (g(D) - T) ∘ g'(D)`: :math:`∇_U f = G\,SV`, :math:`∇_{SV} f = G^T U` (over
    :math:`\lVert T \rVert^2`). One pass over the raw per iteration, a view at a time, so memory
    stays O((rows + texels) · k).

    target_of_view(v), weight_of_view(v) -> (lt, texels) float64; u: (v_count · lt, k) angular
    factor; sv: (texels, k) texel factor. Returns the refined (u, sv).
    """
    import scipy.optimize
    from tqdm import tqdm
    rows, k = u.shape
    cols = sv.shape[0]
    bal = np.sqrt(np.linalg.norm(sv, axis=0) / np.maximum(np.linalg.norm(u, axis=0), 1e-30))
    bal = np.where(bal > 0, bal, 1.0)
    u, sv = u * bal, sv / bal                      # equal column norms: a well-conditioned start
    norm2 = sum(float(np.square(target_of_view(v)).sum()) for v in range(v_count)) or 1.0

    def fg(x):
        uu = x[:rows * k].reshape(rows, k).astype(np.float32)          # float32 passes: 2x faster,
        ss = x[rows * k:].reshape(cols, k).astype(np.float32)          # same fit (float16 is stored)
        gu, gs, f = np.empty_like(uu), np.zeros_like(ss), 0.0
        for v in range(v_count):
            sl = slice(v * lt, (v + 1) * lt)
            d = uu[sl] @ ss.T
            if weight_of_view is None:
                dg = np.exp(np.minimum(d, 50.0))
                r = dg - np.float32(EPS) - target_of_view(v).astype(np.float32)
            else:
                dg = weight_of_view(v).astype(np.float32)
                r = d * dg - target_of_view(v).astype(np.float32)
            f += float(np.square(r).sum())
            g = r * dg
            gu[sl] = g @ ss
            gs += g.T @ uu[sl]
        return 0.5 * f / norm2, np.concatenate([gu.ravel(), gs.ravel()]).astype(np.float64) / norm2

    bar = tqdm(total=iters, desc=f"  model 11 {label}: linear-domain fit", unit="it", disable=not progress,
               leave=False)
    res = scipy.optimize.minimize(fg, np.concatenate([u.ravel(), sv.ravel()]), jac=True, method="L-BFGS-B",
                                  options={"maxiter": iters}, callback=lambda *_: bar.update())
    bar.close()
    return res.x[:rows * k].reshape(rows, k), res.x[rows * k:].reshape(cols, k)


def write_bonn_btf(raw_path, out, components: int = 32, colour_model: int = 0, scalar_size: int = 2,
                   rotations: bool = True, progress: bool = True, refine_iters: int = 60) -> Path:
    """Export a raw BTF folder as a DFMF ``.btf`` file (cosine in the data, RGB scale 1).

    Each colour channel keeps its texel means and first ``components − 1`` principal components.
    With colour model 11 the luminance channel starts from a fit of log(max(Y, τ) + ε),
    τ = 0.1 · mean Y (floored so the rank is not spent on shadows), the chroma channels from
    U / (Ŷ + ε) with the fitted Ŷ; each is then refined for ``refine_iters`` L-BFGS iterations
    so that what a reader decodes is closest in the linear domain (:func:`_refine_fit`).
    """
    raw = open_raw(raw_path)
    v_count, lt, h, w = raw.shape
    if scalar_size not in _DTYPES:
        raise ValueError("scalar_size must be 2, 4 or 8")
    if colour_model not in (0, 11):
        raise ValueError("colour model must be 0 (RGB) or 11 (log-Y, U/Y, V/Y)")
    if refine_iters < 0:
        raise ValueError("refine_iters must be >= 0")
    transform = RGB_TO_YUV if colour_model == 11 else np.eye(3)
    rows, cols = v_count * lt, h * w
    k = max(1, min(components, rows, cols))

    fitted = {}

    def yuv_of_view(v):
        return (raw.view(v).astype(np.float64) @ _RGB_TO_YUV_EXACT.T).reshape(lt, cols, 3)

    def y_hat(v):                                                     # Y + ε as a reader decodes it
        u0, sv0 = fitted[0]
        return np.exp(np.minimum(u0[v * lt:(v + 1) * lt] @ sv0.T, 700.0))

    if colour_model == 11:                                       # floor of the log-domain start
        tau = 0.1 * max(sum(float(yuv_of_view(v)[..., 0].sum()) for v in range(v_count)) / (rows * cols), 0.0)

    def channel(c):
        """U (rows × k), S (k,), S·V (cols × k): the texel means plus the first k − 1
        principal components, from the streamed randomized PCA of the compressor
        (one view per block, so memory stays O(texels · k)); for colour model 11 then
        refined so that the decoded channel is closest (:func:`_refine_fit`)."""
        from compress.pca import pca_randomized

        def block(v):
            if colour_model == 0:
                d = raw.view(v).astype(np.float64)[..., c].reshape(lt, cols)
            elif c == 0:
                d = np.log(np.maximum(yuv_of_view(v)[..., 0], tau) + EPS)
            else:
                d = yuv_of_view(v)[..., c] / y_hat(v)
            return np.ascontiguousarray(d.T, dtype=np.float32)

        m, us, vt = pca_randomized(block, [lt] * v_count, k - 1, power_iters=3)
        sv = np.concatenate([m[:, None], us], 1)                     # texel side, S folded in
        u = np.concatenate([np.ones((rows, 1)), vt.T], 1)             # angular side
        if colour_model == 11 and refine_iters > 0:
            u, sv = _refine_fit(lambda v: yuv_of_view(v)[..., c], v_count, lt, u, sv, refine_iters,
                                None if c == 0 else y_hat, "YUV"[c], progress)
        fitted[c] = u, sv
        s = np.linalg.norm(sv, axis=0)
        pad = k - sv.shape[1]                                         # rank below k: zero components
        if pad > 0:
            sv, u, s = (np.pad(a, [(0, 0)] * (a.ndim - 1) + [(0, pad)]) for a in (sv, u, s))
        return u, s, sv

    return write_dfmf(out, raw.view_dirs, raw.light_dirs, w, h, (channel(c) for c in range(3)), colour_model,
                      transform, scalar_size, rotations, k)


def write_dfmf(out, view_dirs, light_dirs, width: int, height: int, channels, colour_model: int = 0,
               transform=None, scalar_size: int = 4, rotations: bool = True, k: int | None = None) -> Path:
    """Write a DFMF ``.btf`` file from given factors (cosine in the data, RGB scale 1).

    channels: three (U (rows × k), S (k,), S·V (texels × k)) per colour channel, rows =
    view · lights + light, texel = y · width + x (an iterable, consumed one channel at a
    time, so a caller can compute them lazily); `k`: the components in the header
    (default: from the first channel). Written atomically."""
    from ..atomic import atomic_path
    if scalar_size not in _DTYPES:
        raise ValueError("scalar_size must be 2, 4 or 8")
    v_count, lt = len(view_dirs), len(light_dirs)
    rows, cols = v_count * lt, width * height
    transform = np.eye(3) if transform is None else transform
    channels = iter(channels)
    first = next(channels)
    k = first[0].shape[1] if k is None else k
    sig = SIGNATURES[0] if rotations else SIGNATURES[1]
    head = struct.pack("<I", 5) + b"mi-btf export".ljust(80, b"\0") + b"synthetic".ljust(80, b"\0") \
        + b"directional".ljust(80, b"\0") + struct.pack("<f", 0.0) + struct.pack("<3f", 1, 1, 1) \
        + struct.pack("<I", 1) + struct.pack("<I", 0) + struct.pack("<I", 3) \
        + b"".join(struct.pack("<I", 1) + ch for ch in (b"R", b"G", b"B"))
    head = struct.pack("<I", len(head) + 4) + head
    vs, ls = _to_angles(view_dirs), _to_angles(light_dirs)
    samp = struct.pack("<I", v_count) + b"".join(v.tobytes() + struct.pack("<I", lt) + ls.tobytes() for v in vs)
    dt = np.dtype(_DTYPES[scalar_size]).newbyteorder("<")
    with atomic_path(out) as tmp, open(tmp, "wb") as f:
        f.write(sig + head + samp + struct.pack("<II", width, height))
        if rotations:
            f.write(struct.pack("<I", 0))
        f.write(struct.pack("<Ii", k, colour_model) + struct.pack("<3f", 0, 0, 0)
                + np.asarray(transform, "<f4").tobytes())
        for u, s_, sv in [first, *channels]:
            if u.shape != (rows, k) or sv.shape != (cols, k) or len(s_) != k:
                raise ValueError(f"factors must be U ({rows} x {k}), S ({k}) and S·V ({cols} x {k})")
            f.write(struct.pack("<BIII", scalar_size, k, rows, cols))
            for a in (s_, u, sv):
                f.write(np.ascontiguousarray(a, dt).tobytes())
    return Path(out)
