r"""The ``btf`` BSDF: a packed (or raw) BTF as a Mitsuba 3 material.

.. code-block:: xml

    <bsdf type="btf">
        <string name="filename" value="cloth.btfz"/>      <!-- resolved like meshes -->
        <transform name="to_uv"><scale x="4" y="4"/></transform>
        <float name="scale" value="1"/>
        <integer name="components" value="8"/>           <!-- first k; default (-1) all -->
        <string name="filter" value="auto"/>              <!-- bicubic (Catmull-Rom) where the file's
                                                              height map varies, else bilinear; or
                                                              bilinear, nearest, bicubic -->
        <string name="sampling" value="auto"/>            <!-- data (from the measured values)
                                                              where that pays for its cost, else
                                                              cosine; or data, cosine -->
        <string name="raw" value="cloth.raw"/>            <!-- instead of filename; a raw
                                                              folder given as filename works too -->
        <string name="height_from" value="cloth.btfz"/>   <!-- raw only: decode with the parallax
                                                              height of this packed file (format.md §3.9) -->
    </bsdf>

Convention: files store :math:`A(x, \omega_v, \omega_l) = f_{app} \cos\theta_l`
(radiance under a directional light of unit irradiance at normal incidence).
Mitsuba's ``eval(si, wo)`` returns :math:`f \cos\theta_o` with ``si.wi``
towards the camera and ``wo`` towards the light, so

.. math::  \mathrm{eval}(x, \omega_i, \omega_o) = \mathrm{scale} \cdot A(x_{uv}, \omega_i, \omega_o),

evaluated in the texture frame (the local frame rotated so that x follows
the texture u axis after ``to_uv``). Sampling draws light directions from tables of
the measured data (:mod:`mi_btf.importance`: per cluster of similar texels and measured
view, the cluster-mean value on 32 × 32 equal-solid-angle cells, mixed with a cosine lobe;
one table, the tile mean, where the clusters would not pay for their reads),
with the exact mixture density and ``weight = eval / pdf``; the flags say glossy when the
tile-mean tables peak well above a cosine. ``sampling="auto"`` (the default) samples the
data where the tables lower the second moment of a sample's weight more than their cost
per sample (``importance.DATA_COST``) and the cosine lobe elsewhere: of the sample files,
the cloth (gain 1.09, :attr:`sampling_gain`) samples the cosine lobe, the stone, leather and
embossed sample the data.
The tables come from the file: after ``L`` or ``R`` are changed through ``mi.traverse``
sampling stays exact (pdf and samples agree), only less well matched.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .env import BackendError

_CACHE: dict = {}          # (kind, path, mtime, size, variant, precision) -> device data
_CLASSES: dict = {}        # variant -> class


def clear_cache():
    """Forget uploaded files (e.g. after rewriting one in place with the same mtime)."""
    _CACHE.clear()


def _stat_key(kind, path, *extra):
    import mitsuba as mi
    st = os.stat(path)
    return (kind, str(Path(path).resolve()), st.st_mtime_ns, st.st_size, mi.variant(), *extra)


#: A material is flagged glossy (not diffuse) when some view's sampling table peaks more
#: than this many times higher than a cosine lobe (:func:`mi_btf.importance.glossiness`).
GLOSSY_PEAK = 3.0
#: interactions whose view lookup a BSDF keeps: a ``twosided`` parent calls it for the front
#: and the flipped back side, in eval_pdf and again in sample
MEMO = 4


def _sampling(clusters, light_tri, light_dirs):
    """(importance.Device, glossiness, gain) of the sampling tables of a file from its texel
    clusters (labels, cluster means), or from its tile mean where the clusters do not pay
    for their render time (:func:`~mi_btf.importance.sampling_tables`, which gives their
    gain over cosine sampling)."""
    from . import importance
    t = importance.sampling_tables(*clusters, light_tri, light_dirs)
    gloss = importance.glossiness(importance.tile_mean(*clusters), light_tri, light_dirs)
    return importance.Device.from_tables(t), gloss, t.gain


def load_packed(path, precision="auto"):
    """Device data of a packed file, its render-time packet copy and its sampling tables,
    read once per file and variant: (:class:`~mi_btf.drdecode.Packed`,
    :class:`~mi_btf.drdecode.Packets`, (:class:`~mi_btf.importance.Device`, glossiness, gain))."""
    from .drdecode import packed_to_device, packets_of
    from .importance import cluster_means_packed
    from .packed import read_packed
    key = _stat_key("packed", path, precision)
    if key not in _CACHE:
        p = read_packed(path)
        data = packed_to_device(p, precision)
        _CACHE[key] = (data, packets_of(data), _sampling(cluster_means_packed(p), p.light_tri, p.light_dirs))
    return _CACHE[key]


def load_raw(path, height_from=None):
    """Device data of a raw BTF folder (float32) with its triangulations, and its
    sampling tables: (:class:`~mi_btf.drdecode.Raw`, (Device, glossiness, gain)). height_from: a
    packed file whose parallax height (docs/format.md §3.9) the raw is decoded with."""
    from .drdecode import raw_to_device
    from .importance import cluster_means_raw
    from .interp import triangulate
    from .packed import read_packed
    from .raw import open_raw
    key = _stat_key("raw", Path(path) / "btf.json")       # a raw folder is written whole, then renamed
    if height_from:
        key += _stat_key("height", height_from)
    if key not in _CACHE:
        raw = open_raw(path)
        height = None
        if height_from:
            height = read_packed(height_from).parallax_height
            if height is None:
                raise ValueError(f"btf: height_from {str(height_from)!r} holds no parallax height")
            if height.shape != raw.shape[2:]:
                raise ValueError(f"btf: the height of {str(height_from)!r} is {height.shape[0]} x {height.shape[1]} "
                                 f"texels, the raw BTF {raw.shape[2]} x {raw.shape[3]}")
        lt = triangulate(raw.light_dirs)
        _CACHE[key] = (raw_to_device(raw, triangulate(raw.view_dirs), lt, parallax_height=height),
                       _sampling(cluster_means_raw(raw), lt, raw.light_dirs))
    return _CACHE[key]


def uv_frame(matrix) -> tuple[float, float, float]:
    """(e_x, e_y, handedness) of the texture-u axis in the local (s, t) frame for a
    uv transform with linear part A (2 × 2): e ∝ A⁻¹ (1, 0)ᵀ, handedness = sign det A."""
    a = np.asarray(matrix, dtype=np.float64)
    lin = a[:2, :2]
    det = float(np.linalg.det(lin))
    if abs(det) < 1e-12:
        raise ValueError("btf: to_uv is singular")
    e = np.linalg.solve(lin, [1.0, 0.0])
    e /= np.linalg.norm(e)
    return float(e[0]), float(e[1]), float(np.sign(det))


def _uv_matrix(t) -> np.ndarray:
    """3 × 3 uv matrix from a Mitsuba 3×3 or 4×4 transform (x, y and translation)."""
    m = np.array(t.matrix, dtype=np.float64)
    if m.shape == (4, 4):
        m = m[np.ix_([0, 1, 3], [0, 1, 3])]
    return m


def _make_class():
    import drjit as dr
    import mitsuba as mi

    from . import drdecode, importance
    from .decode import AUTO, choose_filter

    class BTFBSDF(mi.BSDF):
        """Measured BTF, Hatka–Haindl interpolated, PCA-decoded in Dr.Jit."""

        def __init__(self, props):
            mi.BSDF.__init__(self, props)
            fname = props.get("filename", None)
            rawname = props.get("raw", None)
            resolve = mi.file_resolver().resolve
            if fname is not None and os.path.isdir(str(resolve(str(fname)))):
                fname, rawname = None, fname              # a raw BTF folder given as filename
            if (fname is None) == (rawname is None):
                raise ValueError("btf: give exactly one of 'filename' (packed .btfz) or 'raw' (raw BTF folder)")
            filt = props.get("filter", AUTO)
            self.sampling = props.get("sampling", "auto")
            if self.sampling not in ("auto", "data", "cosine"):
                raise ValueError(f"btf: sampling must be 'auto', 'data' or 'cosine', not {self.sampling!r}")
            self.precision = props.get("precision", "auto")
            self.twosided = bool(props.get("twosided", False))
            requested = props.get("components", -1)       # raw mode: always all the data
            height_from = props.get("height_from", "")
            if fname is not None and height_from:
                raise ValueError("btf: height_from applies to a raw BTF; a packed file holds its own height")
            if fname is not None:
                self.path = str(resolve(str(fname)))
                if not os.path.isfile(self.path):
                    raise FileNotFoundError(f"btf: packed file {fname!r} not found (resolved to {self.path})")
                data, self._packets, (self._imp, gloss, gain) = load_packed(self.path, self.precision)
                self.raw = None
                # own wrappers of the cached tensors: enabling gradients on one BSDF's L or R
                # must not attach those of every other BSDF that uses the same file
                self.L, self.R = type(data.L)(data.L), type(data.R)(data.R)
                self._subset, self._view_tab, self._light = data.subset, data.view, data.light
                self._parallax = data.parallax
                c = data.shape[0]
                k = c if int(requested) < 0 else requested
                if not 0 <= int(k) <= c:
                    raise ValueError(f"btf: components = {k}, the file has {c}")
                self.components = int(k)
            else:
                self.path = str(resolve(str(rawname)))
                self.raw, (self._imp, gloss, gain) = load_raw(
                    self.path, str(resolve(str(height_from))) if height_from else None)
                self.components = None
            par = self.raw.parallax if self.raw is not None else self._parallax
            self.filter = choose_filter(filt, par is not None and not par.constant, "btf: ")
            self.scale = mi.Float(float(props.get("scale", 1.0)))
            self.to_uv = _uv_matrix(props.get("to_uv", mi.ScalarTransform4f()))
            self._set_uv(self.to_uv)
            self.glossiness = gloss
            #: what data-driven sampling gains over cosine sampling (importance.sampling_tables);
            #: "auto" samples the data where that pays for its render time
            self.sampling_gain = gain
            if self.sampling == "auto":
                self.sampling = "data" if gain > importance.DATA_COST else "cosine"
            self._lobe = mi.BSDFFlags.GlossyReflection if gloss > GLOSSY_PEAK else mi.BSDFFlags.DiffuseReflection
            flags = self._lobe | mi.BSDFFlags.FrontSide | mi.BSDFFlags.SpatiallyVarying
            if self.twosided:
                flags = flags | mi.BSDFFlags.BackSide
            self.m_components = [flags]
            self.m_flags = flags
            self._memo = []             # [(variable indices, their arrays, view)], newest first: see _view()

        def _set_uv(self, m):
            ex, ey, hand = uv_frame(m)
            op = lambda x: dr.opaque(mi.Float, x)
            self._uv_lin = [op(m[0, 0]), op(m[0, 1]), op(m[1, 0]), op(m[1, 1])]
            self._uv_off = [op(m[0, 2]), op(m[1, 2])]
            self._frame = (op(ex), op(ey), op(hand))

        def _texture_frame(self, d):
            ex, ey, hand = self._frame
            x = d.x * ex + d.y * ey
            y = hand * (d.y * ex - d.x * ey)
            return mi.Vector3f(x, y, d.z)

        def _from_texture_frame(self, d):
            """The inverse of :meth:`_texture_frame` (a rotation, then the handedness)."""
            ex, ey, hand = self._frame
            y = hand * d.y
            return mi.Vector3f(d.x * ex - y * ey, d.x * ey + y * ex, d.z)

        def _uv(self, si):
            a, b, c, d = self._uv_lin
            return mi.Point2f(a * si.uv.x + b * si.uv.y + self._uv_off[0],
                              c * si.uv.x + d * si.uv.y + self._uv_off[1])

        def _view(self, si):
            """What depends on the interaction alone, shared by the decode and the sampling
            density: (texture-frame view direction, its Hatka–Haindl lookup, the lanes with
            a view above the surface, texel uv, each view vertex's texel cluster, the lanes
            seen from below that a two-sided BSDF mirrors to the front, and the view
            vertices' filtered layers (:func:`~mi_btf.drdecode.vertex_layers`; None for a raw
            BTF or while L or R carry gradients)). Computed
            once per interaction: the path tracer's eval_pdf() (emitter sample) and sample()
            (BSDF sample) of one bounce get the same `si`, and a walk (a loop) is never
            merged by value numbering, so a later call reuses an earlier one's variables
            (the memo of the last MEMO interactions holds their arrays, so that their
            indices cannot be reused while it does; only while tracing a symbolic loop or
            call, where they are symbolic and hold no memory). The gathers here are masked by
            the view alone, not by the caller's mask (which differs between the calls)."""
            key = (si.wi, si.uv)
            ids = tuple(int(c.index) for v in key for c in v)
            if dr.grad_enabled(key) or not dr.flag(dr.JitFlag.SymbolicScope):
                ids = None      # differentiated directions (no reuse across AD scopes), or evaluated
                                # arrays, which the memo would keep alive after a wavefront render
            for hit in self._memo:
                if hit[0] == ids:
                    return hit[2]
            wi, flip = si.wi, mi.Bool(False)
            if self.twosided:                   # the back side as the front, mirrored through the surface
                flip = si.wi.z < 0
                wi = mi.Vector3f(si.wi.x, si.wi.y, dr.abs(si.wi.z))
            wv = self._texture_frame(wi)
            up = mi.Bool(wi.z > 0)
            tab = self.raw.view if self.raw is not None else self._view_tab
            uv = self._uv(si)
            look = drdecode.lookup(tab, wv, up)
            # each view vertex's cluster where the decode reads it (one table: cluster 0, no reads)
            clustered = self.sampling == "data" and self._imp.clusters > 1
            cluster_of = (lambda x: importance.label(self._imp, x, up)) if clustered else None
            kappa = [mi.UInt32(0)] * 3 if self.sampling == "data" else None
            layers = None
            if self.raw is None and self._packets is not None:    # read once for every decode of si
                layers, ks = drdecode.vertex_layers(self._data(), self._packets, uv, wv, look[0],
                                                    self.components, self.filter, up, cluster_of)
                kappa = ks if clustered else kappa
            elif clustered:
                par = self.raw.parallax if self.raw is not None else self._parallax
                uv_of = drdecode.vertex_uv(par, uv, wv, up)
                kappa = [cluster_of(uv_of(v)) for v in look[0]]
            view = (wv, look, up, uv, kappa, flip, layers)
            if ids is not None:
                self._memo = [(ids, key, view)] + self._memo[:MEMO - 1]
            return view

        def _data(self):
            return drdecode.Packed(self.L, self.R, self._subset, self._view_tab, self._light, self._parallax)

        @staticmethod
        def _mirrored(wo, flip):
            """wo mirrored through the surface where `flip` (a back-side query of a two-sided BSDF)."""
            return mi.Vector3f(wo.x, wo.y, dr.select(flip, -wo.z, wo.z))

        def _value_pdf(self, wo, active, view, with_pdf=True):
            """(value, density or None) of light direction wo at the interaction of `view`,
            computed in a symbolic conditional on the lanes with a value (active, view and
            wo above the surface): the LLVM back end skips each packet of lanes that has none
            (a pixel whose sun sample lies below its surface point's horizon): about 5 % of
            ``scenes/preview_sphere.xml``'s render time (docs/format.md §4)."""
            wv, look, up, uv, _, _, layers = view
            wl, ok = self._light_query(wo, active, view)

            def body(wl, ok):
                if self.raw is not None:
                    val = drdecode.decode_raw(self.raw, uv, wv, wl, self.filter, ok, look, up)
                else:
                    data = self._data()
                    if self._packets is None:         # L or R carry gradients: decode the tensors
                        val = drdecode.decode(data, uv, wv, wl, self.components, self.filter, ok, look, up)
                    else:
                        val = drdecode.decode_packets(data, self._packets, uv, wv, wl, self.components,
                                                      self.filter, ok, look, up, layers)
                val = dr.maximum(val, 0.0) * self.scale
                return (val, self._density(wl, ok, view)) if with_pdf else (val,)

            def none(wl, ok):
                return (mi.Color3f(0.0), mi.Float(0.0)) if with_pdf else (mi.Color3f(0.0),)
            out = dr.if_stmt((wl, ok), ok, body, none, arg_labels=("wl", "active"),
                             rv_labels=("value", "pdf")[:1 + with_pdf], label="btf_value")
            return (out[0], out[1]) if with_pdf else (out[0], None)

        def _light_query(self, wo, active, view):
            """(texture-frame light direction, lanes with a value) of wo: mirrored to the front
            for a back-side query of a two-sided BSDF; a value needs `active`, the view and wo
            above the surface."""
            up, flip = view[2], view[5]
            wo = self._mirrored(wo, flip) if self.twosided else wo
            return self._texture_frame(wo), active & up & (wo.z > 0)

        def _density(self, wl, ok, view):
            """The sampling density of texture-frame light directions wl on the lanes `ok`
            (the others: 0)."""
            _, (vi, wvt), _, _, kappa, _, _ = view
            if self.sampling == "cosine":
                return dr.select(ok, mi.warp.square_to_cosine_hemisphere_pdf(wl), 0.0)
            return importance.pdf(self._imp, kappa, vi, wvt, wl, ok)

        def eval(self, ctx, si, wo, active=True):
            return self._value_pdf(wo, active, self._view(si), with_pdf=False)[0]

        def pdf(self, ctx, si, wo, active=True):
            view = self._view(si)
            return self._density(*self._light_query(wo, active, view), view)

        def eval_pdf(self, ctx, si, wo, active=True):
            return self._value_pdf(wo, active, self._view(si))

        def sample(self, ctx, si, sample1, sample2, active=True):
            view = self._view(si)
            _, (vi, wvt), up, _, kappa, flip, _ = view
            active = active & up
            if self.sampling == "cosine":
                wo = mi.warp.square_to_cosine_hemisphere(sample2)
            else:
                wo = self._from_texture_frame(importance.sample(self._imp, kappa, vi, wvt, sample1, sample2, active))
            if self.twosided:
                wo = self._mirrored(wo, flip)
            value, pdf = self._value_pdf(wo, active, view)
            active = active & (pdf > 0)
            bs = dr.zeros(mi.BSDFSample3f)
            bs.wo = wo
            bs.pdf = dr.select(active, pdf, 0.0)
            bs.eta = 1.0
            bs.sampled_type = mi.UInt32(+self._lobe)
            bs.sampled_component = 0
            return bs, dr.select(active, value / dr.maximum(pdf, 1e-20), 0.0)

        def traverse(self, callback):
            flags = mi.ParamFlags.Differentiable
            if self.raw is None:
                callback.put("L", self.L, flags)
                callback.put("R", self.R, flags)
            callback.put("scale", self.scale, flags)

        def parameters_changed(self, keys=[]):
            self._memo = []
            if self.raw is None:
                s, h, w, k1 = self.L.shape
                v, lt, kr, ch = self.R.shape
                if kr != k1 or ch != 3 or v != dr.width(self._subset):
                    raise ValueError(f"btf: L {tuple(self.L.shape)} and R {tuple(self.R.shape)} do not agree")
                self.components = min(self.components, k1 - 1)
                if dr.grad_enabled(self.L) or dr.grad_enabled(self.R):
                    self._packets = None
                elif "L" in keys or "R" in keys or self._packets is None:
                    self._packets = drdecode.packets_of(self._data())

        def to_string(self):
            src = f"raw={self.path!r}" if self.raw is not None else f"filename={self.path!r}, components={self.components}"
            return f"BTF[{src}, filter={self.filter!r}, sampling={self.sampling!r}, twosided={self.twosided}]"

    return BTFBSDF


def register():
    """Register the ``btf`` BSDF plugin for the current Mitsuba variant."""
    import mitsuba as mi
    variant = mi.variant()
    if variant is None:
        raise BackendError("mi_btf.register(): no Mitsuba variant is set; call mi.set_variant('llvm_ad_rgb') "
                           "(or mi_btf.env.set_variant()) first")
    if not (variant.startswith("llvm") or variant.startswith("cuda")) or not variant.endswith("_rgb"):
        raise BackendError(f"the btf BSDF needs an RGB JIT variant (llvm_ad_rgb or cuda_ad_rgb), "
                           f"not {variant!r}: measured BTFs are RGB")
    if variant not in _CLASSES:
        _CLASSES[variant] = _make_class()
        cls = _CLASSES[variant]
        mi.register_bsdf("btf", lambda props: cls(props))
    return _CLASSES[variant]
