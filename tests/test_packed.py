import json
import re
import struct

import numpy as np
import pytest

from compress.encoder import compress, compress_file
from mi_btf import decode, packed, raw as rawm
from mi_btf.raw import FormatError

from conftest import low_rank_values


@pytest.fixture(scope="module")
def packed_path(tmp_path_factory, low_rank_raw):
    out = tmp_path_factory.mktemp("p") / "lr.btfz"
    compress_file(low_rank_raw, out, subset_size=3, components=3, bits=16, progress=False, version=1)
    return out


@pytest.fixture(scope="module")
def packed_v2(tmp_path_factory, low_rank_raw):
    out = tmp_path_factory.mktemp("p2") / "lr2.btfz"
    compress_file(low_rank_raw, out, subset_size=3, components=3, bits=8, progress=False)
    return out


def test_raw_round_trip(tmp_path, ubo):
    vals = low_rank_values(2, 81, 81, 4, 6, seed=4)
    rawm.write_raw(tmp_path / "x.raw", vals, ubo, ubo)
    r = rawm.open_raw(tmp_path / "x.raw")
    assert np.array_equal(r.array(), vals)
    assert r.meta["sampling"] == {"views": "ubo2003", "lights": "ubo2003"}
    blk = r.view_block(7)
    assert blk.shape == (24, 243) and blk[5, 3 * 10 + 2] == vals[7, 10, 0, 5, 2]


def test_file_round_trip_bit_exact(tmp_path, low_rank_raw):
    raw = rawm.open_raw(low_rank_raw)
    tensors, meta = compress(raw, subset_size=5, components=2, progress=False, version=1)
    packed.write_packed(tmp_path / "a.btfz", tensors, meta)
    p = packed.read_packed(tmp_path / "a.btfz")
    for k, v in tensors.items():
        got = {"L": p.L, "L_range": p.L_range, "R": p.R, "view_subset": p.view_subset,
               "view_dirs": p.view_dirs, "light_dirs": p.light_dirs}.get(k)
        if got is None:
            pre, tab = k.split("_", 1)
            got = getattr(getattr(p, f"{pre}_tri"), tab)
        assert got.dtype == v.dtype and np.array_equal(got, v), k
    assert p.meta == json.loads(json.dumps(meta, sort_keys=True))
    # the safetensors library reads the same tensors
    from safetensors.numpy import load_file
    ref = load_file(str(tmp_path / "a.btfz"))
    assert set(ref) == set(tensors) and all(np.array_equal(ref[k], tensors[k]) for k in ref)
    # component k of every subset is one contiguous byte range of the file
    data = (tmp_path / "a.btfz").read_bytes()
    for k in range(3):
        b, e = p.component_range(k)
        assert data[b:e] == np.ascontiguousarray(tensors["L"][k]).tobytes()


@pytest.mark.parametrize("version", [1, 2])
def test_a_one_texel_file_is_written_read_and_decoded(tmp_path, version):
    """The smallest BTF the format allows (height = width = 1, format.md §3.3) goes through the
    writer and the reader, and decodes to the raw at measured pairs."""
    from mi_btf.synth.lowrank import lowrank_raw
    lowrank_raw(tmp_path / "one.raw", res=1, rank=2, noise=0.0, progress=False)
    compress_file(tmp_path / "one.raw", tmp_path / "one.btfz", components=2, bits=16, version=version, progress=False)
    p = packed.read_packed(tmp_path / "one.btfz")
    vals = rawm.open_raw(tmp_path / "one.raw").array()
    assert (p.meta["height"], p.meta["width"]) == (1, 1) == vals.shape[2:4]
    for v, l in ((0, 0), (40, 17), (80, 80)):
        assert np.allclose(decode.decode_image(p, v, l), vals[v, l], rtol=1e-2, atol=1e-3 * vals.max())


def test_exact_at_full_rank(low_rank_raw):
    """A low-rank BTF compressed at full rank decodes at every measured pair within the
    quantisation bound that the file's own ranges give: half a step d_k / (2 qmax) of each
    layer times |R_k|, plus R's float16 rounding (2^-11 of |L_k R_k|). A reader that
    dequantised with q / (qmax + 1), or an encoder with qmax = 2^bits, is off by a whole
    step and fails."""
    raw = rawm.open_raw(low_rank_raw)
    vals = raw.array().astype(np.float64)
    for bits, version in ((16, 1), (8, 1), (16, 2), (8, 2)):
        tensors, meta = compress(raw, subset_size=81, components=4, bits=bits, progress=False, version=version)
        p = _as_packed(tensors, meta)
        lay = p.layers().astype(np.float64)                              # (k+1, S, H, W)
        half_step = np.asarray(p.L_range, np.float64)[..., 1] / (2 * p.qmax)   # (k+1, S)
        r = np.abs(np.asarray(p.R, np.float64))                          # (k+1, V, Lt, 3)
        if version >= 2:          # R quantized: half its step (R_range scale / 255), then float16
            r_half = np.asarray(p.R_range, np.float64)[..., 1] / (2 * 255)      # (k+1, V)
        else:
            r_half = np.zeros(r.shape[:2])
        worst = 0.0
        for v in range(0, 81, 8):
            s_ = int(p.view_subset[v])
            for l in range(0, 81, 5):
                err = np.abs(decode.decode_image(p, v, l) - vals[v, l])   # (H, W, 3)
                rr = r[:, v, l] + r_half[:, v, None]
                bound = (np.einsum("k,kc->c", half_step[:, s_], rr)
                         + np.einsum("khw,kc->hwc", np.abs(lay[:, s_]), rr * 2.0 ** -11 + r_half[:, v, None])
                         + 1e-6 * np.abs(vals[v, l]).max())
                assert np.all(err <= bound), (bits, version, v, l, (err / bound).max())
                worst = max(worst, (err / bound).max())
        assert worst > 0.05, worst            # the bound is tight enough to mean something
        assert meta["error_report"]["rel_rmse_pct"] < (0.01 if (bits, version) == (16, 1) else 1.0)


def _as_packed(tensors, meta, tmp=[]):
    import tempfile, os
    d = tempfile.mkdtemp()
    packed.write_packed(os.path.join(d, "t.btfz"), tensors, meta)
    return packed.read_packed(os.path.join(d, "t.btfz"))


@pytest.mark.parametrize("bits", [16, 8])
def test_error_report_matches_direct_decode(low_rank_raw, tmp_path, bits):
    """The error report of each prefix equals a direct decode of every measured pair, at
    both bit depths (8 bits: where the quantisation error dominates)."""
    path = tmp_path / "lr.btfz"
    compress_file(low_rank_raw, path, subset_size=3, components=3, bits=bits, progress=False)
    p = packed.read_packed(path)
    vals = rawm.open_raw(low_rank_raw).array()
    rep = p.meta["error_report"]
    for k in (0, 1, 3):
        full = np.stack([np.stack([decode.decode_image(p, v, l, components=k) for l in range(81)]) for v in range(81)])
        rmse = np.sqrt(np.mean((full.astype(np.float64) - vals) ** 2))
        assert rep["prefix"][k]["rmse"] == pytest.approx(rmse, rel=1e-4)
    assert rep["ratio_float32"] == pytest.approx(vals.size * 4 / rep["bytes"]["payload"])


def test_error_falls_monotonically_with_components(tmp_path, ubo):
    rng = np.random.default_rng(9)
    vals = (low_rank_values(12, 81, 81, 8, 8, seed=2) + 0.01 * rng.random((81, 81, 8, 8, 3))).astype(np.float32)
    rawm.write_raw(tmp_path / "n.raw", vals, ubo, ubo)
    raw = rawm.open_raw(tmp_path / "n.raw")
    for method in ("exact", "randomized"):
        _, meta = compress(raw, subset_size=3, components=10, bits=16, method=method, progress=False)
        e = [r["rmse"] for r in meta["error_report"]["prefix"]]
        assert all(b < a for a, b in zip(e, e[1:])), (method, e)


def test_randomized_matches_exact(low_rank_raw, tmp_path, ubo):
    rng = np.random.default_rng(1)
    vals = (low_rank_values(6, 81, 81, 8, 8, seed=5) + 0.005 * rng.random((81, 81, 8, 8, 3))).astype(np.float32)
    rawm.write_raw(tmp_path / "m.raw", vals, ubo, ubo)
    raw = rawm.open_raw(tmp_path / "m.raw")
    e = {m: compress(raw, subset_size=81, components=5, bits=16, method=m, progress=False)[1]["error_report"]["rmse"]
         for m in ("exact", "randomized")}
    assert e["randomized"] == pytest.approx(e["exact"], rel=0.02)


def test_per_layer_ranges_beat_seed_quantization(tmp_path, ubo):
    """At a realistic texel count (64², unit columns of U ~ 1/64) the seed's
    fixed x10 mapping uses few of the 256 levels; per-layer ranges use all."""
    d = ubo[:19]                                  # θ <= 30°: small, but surrounds the normal
    rawm.write_raw(tmp_path / "q.raw", low_rank_values(3, 19, 19, 64, 64, seed=8), d, d)
    raw = rawm.open_raw(tmp_path / "q.raw")
    e = {q: compress(raw, subset_size=3, components=4, bits=8, quant=q, progress=False)[1]["error_report"]["rmse"]
         for q in ("layer", "seed")}
    assert e["layer"] < 0.5 * e["seed"]


def test_decode_at_measured_directions_and_bilinear(packed_path):
    p = packed.read_packed(packed_path)
    h, w = p.L.shape[2:]
    rng = np.random.default_rng(0)
    v, l = rng.integers(0, 81, 50), rng.integers(0, 81, 50)
    y, x = rng.integers(0, h, 50), rng.integers(0, w, 50)
    uv = np.stack([(x + 0.5) / w, (y + 0.5) / h], 1)
    got = decode.decode(p, uv, p.view_dirs[v], p.light_dirs[l])
    ref = np.stack([decode.decode_image(p, vi, li)[yi, xi] for vi, li, yi, xi in zip(v, l, y, x)])
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-6)
    # halfway between texel centres (with wrap-around) is the mean of the two
    uv2 = np.stack([np.full(50, 0.0), (y + 0.5) / h], 1)
    img = [decode.decode_image(p, vi, li) for vi, li in zip(v, l)]
    ref2 = np.stack([(im[yi, 0] + im[yi, w - 1]) / 2 for im, yi in zip(img, y)])
    np.testing.assert_allclose(decode.decode(p, uv2, p.view_dirs[v], p.light_dirs[l]), ref2, rtol=1e-5, atol=1e-6)


# --- bad files ------------------------------------------------------------------------------

def _container(path) -> tuple[dict, bytes]:
    """(JSON header, data section) of a packed file, read with the test's own reading of the
    container: an 8-byte little-endian length, then the header."""
    data = path.read_bytes()
    n = struct.unpack("<Q", data[:8])[0]
    return json.loads(data[8:8 + n]), data[8 + n:]


def _rewrite_header(src, dst, edit):
    hdr, body = _container(src)
    edit(hdr)
    new = json.dumps(hdr).encode()
    dst.write_bytes(struct.pack("<Q", len(new)) + new + body)


def test_truncated_file(tmp_path, packed_path):
    data = packed_path.read_bytes()
    for cut in (4, 100, len(data) - 10):
        bad = tmp_path / "cut.btfz"
        bad.write_bytes(data[:cut])
        with pytest.raises(FormatError, match="cut.btfz"):
            packed.read_packed(bad)


def test_wrong_shape_in_header(tmp_path, packed_path):
    def edit(h):                       # same bytes, other shape
        c1, v, lt, ch = h["R"]["shape"]
        h["R"]["shape"] = [c1 * v, lt, ch]
    _rewrite_header(packed_path, tmp_path / "shape.btfz", edit)
    with pytest.raises(FormatError, match=r"shape.btfz: tensor 'R'"):
        packed.read_packed(tmp_path / "shape.btfz")


def test_huge_claims_do_not_allocate(tmp_path, packed_path):
    import resource
    def edit(h):
        h["L"]["shape"] = [1 << 20, 1 << 10, 1 << 10, 1 << 10]
        h["L"]["data_offsets"] = [0, 1 << 60]
    _rewrite_header(packed_path, tmp_path / "huge.btfz", edit)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(FormatError, match=r"huge.btfz: tensor 'L': data_offsets"):
        packed.read_packed(tmp_path / "huge.btfz")
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 100_000   # KiB
    # a header length claiming more than the file
    data = packed_path.read_bytes()
    (tmp_path / "len.btfz").write_bytes(struct.pack("<Q", 1 << 62) + data[8:])
    with pytest.raises(FormatError, match="header length"):
        packed.read_packed(tmp_path / "len.btfz")


def test_semantic_checks(tmp_path, packed_path):
    def meta_edit(key, value):
        def edit(h):
            m = json.loads(h["__metadata__"]["mi_btf"])
            m[key] = value
            h["__metadata__"]["mi_btf"] = json.dumps(m)
        return edit
    for key, value, pattern in (("version", 3, "version"), ("components", 5, "error_report.prefix. has 4 rows"),
                                ("bits", 12, "bits"), ("convention", "brdf", "convention")):
        _rewrite_header(packed_path, tmp_path / "m.btfz", meta_edit(key, value))
        with pytest.raises(FormatError, match=pattern):
            packed.read_packed(tmp_path / "m.btfz")
    # non-finite values in R
    data = bytearray(packed_path.read_bytes())
    p = packed.read_packed(packed_path)
    b, _ = p.offsets["R"]
    data[b:b + 2] = np.array([np.inf], dtype="<f2").tobytes()
    (tmp_path / "inf.btfz").write_bytes(bytes(data))
    with pytest.raises(FormatError, match="'R' has non-finite"):
        packed.read_packed(tmp_path / "inf.btfz")


def test_failed_write_keeps_old_file(tmp_path, packed_path, low_rank_raw):
    out = tmp_path / "keep.btfz"
    out.write_bytes(packed_path.read_bytes())
    raw = rawm.open_raw(low_rank_raw)
    tensors, meta = compress(raw, subset_size=3, components=1, progress=False, version=1)
    tensors["view_subset"] = tensors["view_subset"] + 100            # invalid
    with pytest.raises(FormatError):
        packed.write_packed(out, tensors, meta)
    assert out.read_bytes() == packed_path.read_bytes()
    assert [f.name for f in tmp_path.iterdir()] == ["keep.btfz"]


def test_bad_raw_files(tmp_path, low_rank_raw, ubo):
    bad = tmp_path / "bad.raw"
    rawm.write_raw(bad, rawm.open_raw(low_rank_raw).array(), ubo, ubo, store="npy")
    with open(bad / "values.npy", "r+b") as f:
        f.truncate(1000)
    with pytest.raises(FormatError, match="values.npy: file is 1000 bytes"):
        rawm.open_raw(bad)
    (bad / "btf.json").write_text("{not json")
    with pytest.raises(FormatError, match="btf.json: the file is not valid JSON"):
        rawm.open_raw(bad)


def test_cli_compress_and_info(tmp_path, low_rank_raw, capsys):
    from mi_btf.cli import main
    out = tmp_path / "c.btfz"
    assert main(["compress", str(low_rank_raw), "-o", str(out), "--subset", "all", "-C", "2", "-q"]) == 0
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "PSNR" in text and "ratio" in text and "subset_size: 81" in text
    # the table's numbers are the file's error report and byte ranges, read independently
    p = packed.read_packed(out)
    assert f"{out}: {out.stat().st_size} bytes" in text
    rep = p.meta["error_report"]
    assert re.search(r"^components +RMSE +rel\. RMSE +PSNR$", text, re.M)
    for k, row in enumerate(rep["prefix"]):
        line = next(ln for ln in text.splitlines() if ln.split()[:1] == [str(k)])
        _, rmse, rel, db = line.split()
        assert float(rmse) == pytest.approx(row["rmse"], rel=1e-3), k
        assert rel.endswith("%") and float(rel[:-1]) == pytest.approx(row["rel_rmse_pct"], abs=0.006), k
        assert db == "exact" if row["psnr_db"] is None else float(db.removesuffix("dB")) == pytest.approx(
            row["psnr_db"], abs=0.006), k
    m = re.search(r"^payload ([\d.]+) MB \(L ([\d.]+), R ([\d.]+), tables ([\d.]+)\); ratio ([\d.]+):1 vs "
                  r"float32 raw, ([\d.]+):1 vs 8-bit raw$", text, re.M)
    b = rep["bytes"]
    assert [float(x) for x in m.groups()] == pytest.approx(
        [b["payload"] / 1e6, b["L"] / 1e6, b["R"] / 1e6, b["tables"] / 1e6, rep["ratio_float32"],
         rep["ratio_uint8"]], abs=0.051)
    for name, (b, e) in p.offsets.items():
        assert f"{b}..{e}" in text and f"({e - b} bytes)" in text, name
    assert main(["info", str(tmp_path / "missing.btfz")]) == 2
    assert "missing.btfz: no such file" in capsys.readouterr().err


def test_report_counts_beyond_32_bits(tmp_path, packed_path):
    """A UBO2014 BTF has 1.1e10 values (beyond 32 bits): its report must be readable; a count
    beyond 2^53 (no longer exact in JSON) is refused with the field named."""
    import json as json_
    from safetensors.numpy import load_file, save_file
    tensors = load_file(str(packed_path))
    meta = packed.read_packed(packed_path).meta
    for values, ok in ((151 * 151 * 400 * 400 * 3, True), (1 << 53, False)):
        m = json_.loads(json_.dumps(meta))
        m["error_report"]["values"] = values
        path = tmp_path / f"v{values}.btfz"
        save_file(tensors, str(path), metadata={"mi_btf": json_.dumps(m)})
        if ok:
            assert packed.read_packed(path).meta["error_report"]["values"] == values
        else:
            with pytest.raises(FormatError, match="error_report.values"):
                packed.read_packed(path)


def _drop(name):
    def f(t):
        del t[name]
    return f


def _set_item(name, index, value):
    def f(t):
        t[name] = t[name].copy()
        t[name][index] = value
    return f


#: docs/format.md §3.7, the tensor lines, one malformed file each (written by safetensors itself)
TENSOR_MUSTS = {
    "a missing tensor": (_drop("view_grid"), "view_grid"),
    "an unknown tensor": (lambda t: t.__setitem__("extra", np.zeros(3, np.float32)), "extra"),
    "a dtype that disagrees with §3.4": (lambda t: t.__setitem__("R", t["R"].astype(np.float32)), "'R'"),
    "a shape that disagrees with the metadata": (lambda t: t.__setitem__("L", t["L"][:, :, :-1]), "'L'"),
    "non-finite L_range": (_set_item("L_range", (0, 0, 0), np.nan), "'L_range' has non-finite"),
    "non-finite planes": (_set_item("light_planes", (0, 0, 0), np.inf), "'light_planes' has non-finite"),
    "non-finite directions": (_set_item("view_dirs", (0, 0), np.nan), "'view_dirs' has non-finite"),
    "a negative scale in L_range": (_set_item("L_range", (1, 0, 1), -1.0), "'L_range' has a negative scale"),
    "view_subset not onto all subsets": (_set_item("view_subset", slice(None), 0), "'view_subset' must map"),
    "view_subset out of range": (_set_item("view_subset", 0, 99), "'view_subset' must map"),
    "a direction that is not a unit vector": (_set_item("light_dirs", (3, 2), 2.0), "'light_dirs' must hold unit"),
    "a direction below the horizon": (_set_item("view_dirs", 5, [0.0, 0.6, -0.8]), "'view_dirs' must hold unit"),
    "index out of range": (_set_item("view_index", (0, 0), 81), "'view_index' refers to directions outside"),
    "adj out of range": (_set_item("light_adj", (0, 0), 10 ** 6), "'light_adj' refers to triangles outside"),
    "adj below -1": (_set_item("light_adj", (0, 1), -2), "'light_adj' refers to triangles outside"),
    "grid out of range": (_set_item("view_grid", (0, 0), -1), "'view_grid' refers to triangles outside"),
    "grid one past the last triangle": (lambda t: _set_item("view_grid", (3, 4), len(t["view_planes"]))(t),
                                        "'view_grid' refers to triangles outside"),
    "index one past the last direction": (lambda t: _set_item("light_index", (2, 1), len(t["light_dirs"]))(t),
                                          "'light_index' refers to directions outside"),
}


@pytest.mark.parametrize("case", sorted(TENSOR_MUSTS))
def test_reader_rejects_each_tensor_must(case, tmp_path, packed_path):
    """Each tensor line of the must-reject list of docs/format.md §3.7, as a file that the
    safetensors library writes, gets one FormatError naming the file and the tensor; the
    untouched file reads."""
    from safetensors.numpy import load_file, save_file
    edit, pattern = TENSOR_MUSTS[case]
    tensors = load_file(str(packed_path))
    meta = packed.read_packed(packed_path).meta
    edit(tensors)
    bad = tmp_path / "bad.btfz"
    save_file(tensors, str(bad), metadata={"mi_btf": json.dumps(meta)})
    with pytest.raises(FormatError, match="bad.btfz") as e:
        packed.read_packed(bad)
    assert re.search(pattern, str(e.value)), (case, str(e.value))
    save_file(load_file(str(packed_path)), str(tmp_path / "good.btfz"), metadata={"mi_btf": json.dumps(meta)})
    packed.read_packed(tmp_path / "good.btfz")


# --- version 2 (docs/format.md §3.8) ----------------------------------------------------------

def _v2_parts(path):
    """(meta, {name: [stream bytes]}) of a version-2 file, split with the test's own reading
    of the container (8-byte length, JSON header, U8 tensors in stream order)."""
    hdr, body = _container(path)
    meta = json.loads(hdr.pop("__metadata__")["mi_btf"])
    parts = {}
    for name in packed.v2_names(meta["coding"]["chunks"]):
        b, e = hdr[name]["data_offsets"]
        blob, at = body[b:e], 0
        parts[name] = []
        for size in meta["coding"]["chunks"][name]:
            parts[name].append(blob[at:at + size])
            at += size
    return meta, parts


@pytest.fixture(scope="module")
def packed_v2_plain(tmp_path_factory, packed_v2):
    """packed_v2 with every layer stored plain (no ``coding.wavelet``): the base the edits of
    the layer streams start from."""
    meta, parts = _v2_parts(packed_v2)
    p = packed.read_packed(packed_v2)
    for k in range(p.components + 1):
        parts["layers"][2 * k] = _z(_planes(np.asarray(p.L[k])))
    meta["coding"].pop("wavelet", None)
    out = tmp_path_factory.mktemp("plain") / "lr2plain.btfz"
    _v2_write(out, meta, parts)
    return out


def _v2_write(path, meta, parts):
    meta = json.loads(json.dumps(meta))
    meta.setdefault("coding", {}).setdefault("chunks", {})
    meta["coding"]["chunks"] = {k: [len(x) for x in v] for k, v in parts.items()} | {
        k: v for k, v in meta["coding"]["chunks"].items() if k not in parts}
    packed._write_v2(path, {k: b"".join(v) for k, v in parts.items()}, meta)


def _planes(array):
    """The stream content of an array as §3.8 defines it, written out independently."""
    b = np.ascontiguousarray(array).astype(array.dtype.newbyteorder("<")).tobytes()
    size = array.dtype.itemsize
    return b"".join(b[j::size] for j in range(size))


def test_v2_streams_hold_the_tensors_by_byte_plane(packed_v2):
    """Every stream of a version-2 file inflates (with zlib, read here independently of the
    reader) to the byte planes of the tensor the reader returns; layers are L[k], R[k] in turn;
    R is offset + scale · q / 255 rounded to float16; the preview is the rounded block mean."""
    import zlib
    p = packed.read_packed(packed_v2)
    meta, parts = _v2_parts(packed_v2)
    assert meta["version"] == 2 and meta["coding"]["codec"] == "deflate"
    for name, arr in (("L_range", p.L_range), ("view_subset", p.view_subset), ("view_dirs", p.view_dirs),
                      ("view_planes", p.view_tri.planes), ("light_grid", p.light_tri.grid),
                      ("R_range", p.R_range), ("preview", p.preview)):
        assert zlib.decompress(parts[name][0]) == _planes(np.asarray(arr)), name
    from test_wavelet import forward_ref, pack_ref, zigzag_ref
    c1 = p.components + 1
    assert len(parts["layers"]) == 2 * c1
    levels = meta["coding"].get("wavelet", [0] * c1)
    for k in range(c1):
        want = np.asarray(p.L[k])
        if levels[k]:                   # §3.8's wavelet layers, by the test's transcription
            c = np.stack([forward_ref(img, levels[k]) for img in want])
            want = zigzag_ref(pack_ref(c, levels[k])).astype("<u2")
        assert zlib.decompress(parts["layers"][2 * k]) == _planes(want), k
        q = np.frombuffer(zlib.decompress(parts["layers"][2 * k + 1]), np.uint8).reshape(p.R.shape[1:])
        rng = np.asarray(p.R_range[k], np.float32)
        ref = (rng[:, None, None, 0] + rng[:, None, None, 1] * (q.astype(np.float32) / np.float32(255))).astype(np.float16)
        assert np.array_equal(np.asarray(p.R[k]), ref), k
        assert p.component_range(k) == p.chunks["layers"][2 * k]
    f = meta["preview_factor"]
    l0 = np.asarray(p.L[0], np.float64)
    s_, h, w = l0.shape
    blocks = np.array([[[l0[i, y:y + f, x:x + f].mean() for x in range(0, w, f)] for y in range(0, h, f)]
                       for i in range(s_)])                              # edge blocks: the texels they hold
    assert np.array_equal(np.asarray(p.preview), np.rint(blocks).astype(p.preview.dtype))
    assert np.all(np.asarray(p.R[0]) == 1)


def test_v2_same_quality_as_v1_in_fewer_bytes(low_rank_raw, tmp_path):
    """Without a target, version 2 stores the configuration of version 1: the same L, R
    within its 8-bit quantization (relative RMSE within 2 %), in fewer bytes."""
    reps = {}
    for version in (1, 2):
        out = tmp_path / f"v{version}.btfz"
        meta = compress_file(low_rank_raw, out, subset_size=3, components=3, progress=False, version=version)
        reps[version] = (meta["error_report"]["rel_rmse_pct"], out.stat().st_size)
        assert packed.read_packed(out).version == version
    assert reps[2][0] == pytest.approx(reps[1][0], rel=0.02)
    assert reps[2][1] < reps[1][1]


def test_deflate_efforts_store_the_same_values(cloth_raw, tmp_path):
    """``deflate="best"`` (zopfli) and ``"fast"`` (zlib 9) write files whose every tensor
    reads back identical; the zopfli file is the smaller one, and its layer streams inflate
    with zlib itself."""
    import zlib
    metas, files = {}, {}
    for effort in packed.DEFLATE:
        files[effort] = tmp_path / f"{effort}.btfz"
        metas[effort] = compress_file(cloth_raw, files[effort], subset_size=3, components=8, progress=False,
                                      deflate=effort)
    best, fast = (packed.read_packed(files[e]) for e in ("best", "fast"))
    for name in ("L", "L_range", "R", "R_range", "view_subset", "preview", "parallax_height"):
        assert np.array_equal(np.asarray(getattr(best, name)), np.asarray(getattr(fast, name))), name
    assert files["best"].stat().st_size < files["fast"].stat().st_size
    assert metas["best"]["error_report"]["bytes"]["L"] < metas["fast"]["error_report"]["bytes"]["L"]
    data = files["best"].read_bytes()
    levels = best.meta["coding"].get("wavelet", [0] * (best.components + 1))
    for k in range(best.components + 1):
        b, e = best.component_range(k)
        assert zlib.decompress(data[b:e]) == packed.shuffle(packed.layer_stream(np.asarray(best.L[k]), levels[k]))
    with pytest.raises(ValueError, match="deflate effort must be one of"):
        compress_file(cloth_raw, tmp_path / "x.btfz", progress=False, deflate="gzip")
    assert not (tmp_path / "x.btfz").exists()


def test_zopfli_splits_blocks_where_the_statistics_change():
    """A stream whose halves have different value distributions (as the subsets of one layer
    do): zopfli's block splitting codes it at least 5 % smaller than zlib level 9, and both
    inflate to the data."""
    import zlib
    rng = np.random.default_rng(12)
    data = np.concatenate([rng.integers(0, 256, 4096), np.rint(rng.normal(128, 2, 4096)).clip(0, 255),
                           rng.integers(120, 136, 4096)]).astype(np.uint8).tobytes()
    best, fast = packed.zlib_stream(data, "best"), packed.zlib_stream(data, "fast")
    assert zlib.decompress(best) == data and zlib.decompress(fast) == data
    assert len(best) < 0.95 * len(fast), (len(best), len(fast))


def _stream_edit(name, i, fn):
    def edit(meta, parts):
        parts[name][i] = fn(parts[name][i])
    return edit


def _logical_edit(name, dtype, fn):
    """Inflate a one-stream tensor, edit its values, code it again."""
    import zlib

    def edit(meta, parts):
        raw = zlib.decompress(parts[name][0])
        size = np.dtype(dtype).itemsize
        arr = np.frombuffer(b"".join(raw[j * (len(raw) // size):(j + 1) * (len(raw) // size)]
                                     for j in range(size)), np.uint8)
        vals = np.frombuffer(np.ascontiguousarray(arr.reshape(size, -1).T).tobytes(), dtype).copy()
        fn(vals)
        parts[name][0] = zlib.compress(_planes(vals))
    return edit


def _meta_edit(fn):
    def edit(meta, parts):
        fn(meta)
    return edit


def _z(data):
    import zlib
    return zlib.compress(data)


def _with_height(fn, extra_column=False, listed=True):
    """An edit adding a `parallax_height` tensor (§3.9) in its place in the stream order: a (H, W)
    map of 0.03 edited by fn (or one column wider); `listed`: in ``coding.chunks`` too."""
    def edit(meta, parts):
        h = np.full((meta["height"], meta["width"] + extra_column), 0.03, np.float32)
        fn(h)
        stream = _z(_planes(h))
        parts.pop("parallax_height", None)
        meta["coding"]["chunks"].pop("parallax_height", None)
        items = list(parts.items())
        at = [k for k, _ in items].index("preview")
        parts.clear()
        parts.update(items[:at] + [("parallax_height", [stream])] + items[at:])
        if listed:
            meta["coding"]["chunks"]["parallax_height"] = [len(stream)]
    return edit


def _with_wavelet(levels, fn=None, wavelet=True):
    """An edit storing each L[k] with levels[k] 5/3 levels (coefficients made by the test's
    scalar transcription of §3.8, in band order, zigzagged, U16 by byte plane); fn(coefficients (S, H, W), k)
    may spoil them first; `wavelet`: the list in ``coding.wavelet`` (True: `levels`)."""
    import zlib
    from test_wavelet import forward_ref, pack_ref, zigzag_ref

    def edit(meta, parts):
        shape = (meta["subsets"], meta["height"], meta["width"])
        for k, lev in enumerate(levels):
            if lev:
                q = np.frombuffer(zlib.decompress(parts["layers"][2 * k]), np.uint8).reshape(shape)
                c = np.stack([forward_ref(img, lev) for img in q])
                if fn is not None:
                    fn(c, k)
                parts["layers"][2 * k] = _z(_planes(zigzag_ref(pack_ref(c, lev)).astype("<u2")))
        meta["coding"]["wavelet"] = list(levels) if wavelet is True else wavelet
    return edit


def _spoil_value(c, k):
    c[0, 0, 0] -= 600           # the inverse's first texel is 600 lower: below 0


def _spoil_guard(c, k):
    c[0, -1, -1] = 1 << 12      # a coefficient of 2^(8 + 4)


#: docs/format.md §3.8, what a version-2 reader must reject: one malformed file each
V2_MUSTS = {
    "a wavelet list of another length": (_with_wavelet([0, 1], wavelet=[0, 1]), "coding.wavelet"),
    "a wavelet level beyond 8": (_with_wavelet([0, 1, 0, 0], wavelet=[0, 9, 0, 0]), "coding.wavelet"),
    "a wavelet level that is not an integer": (_with_wavelet([0, 1, 0, 0], wavelet=[0, 1.0, 0, 0]),
                                               "coding.wavelet"),
    "a wavelet stream of the plain size": (_with_wavelet([0, 0, 0, 0], wavelet=[0, 2, 0, 0]),
                                           "'layers' stream 2 inflates to other"),
    "a wavelet coefficient beyond the guard": (_with_wavelet([2, 0, 0, 0], _spoil_guard),
                                               "layer 0: a wavelet coefficient beyond ±2\\^12"),
    "wavelet coefficients that give a value below 0": (_with_wavelet([0, 3, 0, 0], _spoil_value),
                                                       "layer 1: the wavelet coefficients give values outside 0 .. 255"),
    "another codec": (_meta_edit(lambda m: m["coding"].__setitem__("codec", "zstd")), "coding.codec"),
    "a tensor missing from the chunks": (_meta_edit(lambda m: m["coding"]["chunks"].pop("preview")),
                                         "coding.chunks.preview' is missing"),
    "an unknown tensor in the chunks": (_meta_edit(lambda m: m["coding"]["chunks"].__setitem__("extra", [3])),
                                        "unknown tensor 'extra'"),
    "a stream count other than the table's": (
        _meta_edit(lambda m: m["coding"]["chunks"].__setitem__("view_grid", [1, 1])), "view_grid' has 2 streams"),
    "a stream size that is not an integer >= 1": (
        _meta_edit(lambda m: m["coding"]["chunks"].__setitem__("view_dirs", [0])), "coding.chunks.view_dirs"),
    "a tensor that is not U8[sum of chunks]": (
        _meta_edit(lambda m: m["coding"]["chunks"]["light_dirs"].__setitem__(0, m["coding"]["chunks"]["light_dirs"][0] + 1)),
        "expected U8|data_offsets|gap|after the last"),
    "triangles with another member": (_meta_edit(lambda m: m["triangles"].__setitem__("extra", 1)), "triangles"),
    "a triangle count out of range": (_meta_edit(lambda m: m["triangles"].__setitem__("view", 0)), "triangles.view"),
    "r_bits other than 8": (_meta_edit(lambda m: m.__setitem__("r_bits", 16)), "'r_bits'"),
    "a preview factor that is not a power of two": (_meta_edit(lambda m: m.__setitem__("preview_factor", 3)),
                                                    "'preview_factor'"),
    "a stream that cannot inflate to its size": (
        _meta_edit(lambda m: m["triangles"].__setitem__("view", 1 << 20)), "cannot inflate"),
    "a stream that does not inflate": (_stream_edit("view_planes", 0, lambda b: b[:2] + bytes(len(b) - 2)),
                                       "'view_planes' stream 0 does not inflate"),
    "a stream that inflates to fewer bytes": (_stream_edit("layers", 1, lambda b: _z(np.random.default_rng(0).bytes(1000))),
                                              "'layers' stream 1 inflates to other"),
    "a stream that inflates to more bytes": (_stream_edit("view_subset", 0, lambda b: _z(b"\1" * 10 ** 4)),
                                             "'view_subset' stream 0 inflates to other"),
    "bytes after a stream's end": (_stream_edit("light_adj", 0, lambda b: b + b"junk"),
                                   "'light_adj' stream 0 inflates to other"),
    "non-finite R_range": (_logical_edit("R_range", "<f4", lambda a: a.__setitem__(5, np.nan)),
                           "'R_range' has non-finite"),
    "a negative scale in R_range": (_logical_edit("R_range", "<f4", lambda a: a.__setitem__(7, -1.0)),
                                    "'R_range' has a negative scale"),
    "weights beyond float16": (_logical_edit("R_range", "<f4", lambda a: a.__setitem__(slice(1, None, 2), 1e9)),
                               "beyond float16"),
    "an unknown member of encoder.rate": (_meta_edit(lambda m: m["encoder"].__setitem__("rate", {"speed": 1})),
                                          "encoder.rate' has an unknown member"),
    "an unknown weighting in encoder.rate": (_meta_edit(lambda m: m["encoder"].__setitem__("rate", {"weighting": "lights"})),
                                             "encoder.rate.weighting"),
    "non-finite planes, inflated": (_logical_edit("light_planes", "<f4", lambda a: a.__setitem__(0, np.inf)),
                                    "'light_planes' has non-finite"),
    "a view_subset out of range, inflated": (_logical_edit("view_subset", "<i4", lambda a: a.__setitem__(0, 99)),
                                             "'view_subset' must map"),
    "an unknown tensor in the file": (lambda m, parts: parts.__setitem__("extra", [b"x"]), "unknown tensor"),
    "a height with a non-finite value": (_with_height(lambda h: h.__setitem__((1, 2), np.nan)),
                                         "tensor 'parallax_height' must hold finite heights within ±1.0 tile widths"),
    "a height beyond one tile width": (_with_height(lambda h: h.__setitem__((0, 0), -1.01)),
                                       "tensor 'parallax_height' must hold finite heights within ±1.0 tile widths"),
    "a height of another shape": (_with_height(lambda h: None, extra_column=True),
                                  "'parallax_height' stream 0 inflates to other than the"),
    "a height not in the chunks": (_with_height(lambda h: None, listed=False),
                                   "tensor 'parallax_height' is not in 'coding.chunks'"),
    "a height in the chunks but not in the file": (
        lambda m, parts: (parts.pop("parallax_height", None), m["coding"]["chunks"].__setitem__("parallax_height", [40])),
        "tensor 'parallax_height' is missing"),
}


@pytest.mark.parametrize("case", sorted(V2_MUSTS))
def test_reader_rejects_each_v2_must(case, tmp_path, packed_v2_plain):
    """Each line of §3.8's must-reject list, as one malformed version-2 file: one FormatError
    naming the file and the field; the file rewritten without the edit reads."""
    edit, pattern = V2_MUSTS[case]
    meta, parts = _v2_parts(packed_v2_plain)
    good = tmp_path / "good.btfz"
    _v2_write(good, meta, parts)
    packed.read_packed(good)
    edit(meta, parts)
    bad = tmp_path / "bad.btfz"
    if case == "an unknown tensor in the file":
        packed._write_v2(bad, {k: b"".join(v) for k, v in parts.items()}, meta)
    elif case.startswith(("a tensor missing", "an unknown tensor in the chunks", "a stream count", "a stream size",
                          "a tensor that is not", "a height not in", "a height in the chunks")):
        packed._write_v2(bad, {k: b"".join(v) for k, v in parts.items()}, meta)   # chunks as edited
    else:
        _v2_write(bad, meta, parts)
    with pytest.raises(FormatError, match="bad.btfz") as e:
        packed.read_packed(bad)
    assert re.search(pattern, str(e.value)), (case, str(e.value))


@pytest.mark.parametrize("levels", [[1, 2, 3, 8], [0, 3, 0, 1]])
def test_v2_wavelet_layers_read_back_exactly(tmp_path, packed_v2_plain, levels):
    """Layers stored as 5/3 coefficients (made here by the scalar transcription of §3.8, the
    low-rank file's 12 × 10 layers reduced to their 1 × 1 corner at 8 levels) read back as exactly
    the plain file's L."""
    meta, parts = _v2_parts(packed_v2_plain)
    assert meta["components"] + 1 == len(levels) and "wavelet" not in meta["coding"]
    _with_wavelet(levels)(meta, parts)
    _v2_write(tmp_path / "w.btfz", meta, parts)
    got, want = packed.read_packed(tmp_path / "w.btfz"), packed.read_packed(packed_v2_plain)
    assert got.meta["coding"]["wavelet"] == levels
    assert got.L.dtype == want.L.dtype and np.array_equal(got.L, want.L)
    assert np.array_equal(got.R, want.R)


def test_rate_in_a_v1_file_is_refused(tmp_path, packed_path):
    def edit(h):
        m = json.loads(h["__metadata__"]["mi_btf"])
        m["encoder"]["rate"] = {"step": 0.1}
        h["__metadata__"]["mi_btf"] = json.dumps(m)
    _rewrite_header(packed_path, tmp_path / "r.btfz", edit)
    with pytest.raises(FormatError, match="encoder.rate' is a version 2 field"):
        packed.read_packed(tmp_path / "r.btfz")


def _metadata_string(path) -> str:
    return _container(path)[0]["__metadata__"]["mi_btf"]


def test_metadata_is_written_sorted_and_strict(tmp_path, packed_path, packed_v2):
    """Both writers store the metadata with sorted keys (the same input gives the same bytes)
    and refuse a NaN (strict JSON, §3.3.1) before anything is written."""
    for path in (packed_path, packed_v2):
        text = _metadata_string(path)
        assert text == json.dumps(json.loads(text), sort_keys=True, allow_nan=False), path.name
        assert list(json.loads(text)) == sorted(json.loads(text))
    from safetensors.numpy import load_file
    header, body = _container(packed_v2)
    coded = {k: body[slice(*v["data_offsets"])] for k, v in header.items() if k != "__metadata__"}
    for path, tensors in ((packed_v2, coded), (packed_path, load_file(str(packed_path)))):
        meta = json.loads(_metadata_string(path))
        with pytest.raises(ValueError, match="JSON compliant"):
            packed.write_packed(tmp_path / "nan.btfz", tensors, {**meta, "source": {"x": float("nan")}})
        assert list(tmp_path.iterdir()) == []


def test_preview_factor_powers_of_two(packed_v2):
    meta = packed.read_packed(packed_v2).meta
    c = meta["components"]
    for f in (1, 2, 4, 8, 16, 32, 64):
        packed._check_v2("x.btfz", {**meta, "preview_factor": f}, c)
    for f in (0, 3, 9, 128, 8.0, True):
        with pytest.raises(FormatError, match=r"x.btfz: metadata field 'preview_factor' is"):
            packed._check_v2("x.btfz", {**meta, "preview_factor": f}, c)


def test_r_dequantization_is_float32_then_float16():
    """§3.8: R = float16(offset + scale · q / 255) computed in float32; a float64 computation
    rounds differently for about 1 value in 4000, which every decoder would then disagree on."""
    rng = np.random.default_rng(9)
    r_range = np.stack([rng.normal(size=(4, 100)), rng.uniform(0, 3, size=(4, 100))], axis=-1).astype(np.float32)
    q = rng.integers(0, 256, size=(4, 100, 250, 3)).astype(np.uint8)
    got = packed.dequantize_r(q, r_range)
    f = np.float32
    want = (r_range[:, :, None, None, 0] + r_range[:, :, None, None, 1] * (q.astype(f) / f(255))).astype(np.float16)
    assert got.dtype == np.float16 and np.array_equal(got, want)


def test_reader_names_what_it_was_given(tmp_path, packed_path, low_rank_raw):
    """A raw folder, a plain folder and a missing path each get their own error naming the
    path; a file read keeps its path."""
    with pytest.raises(FormatError, match=rf"{low_rank_raw.name}: is a raw BTF folder, not a packed file; "
                                          rf"make one with 'mi-btf compress .*{low_rank_raw.stem}.btfz'"):
        packed.read_packed(low_rank_raw)
    with pytest.raises(FormatError, match=rf"{tmp_path.name}: is a folder, not a packed file"):
        packed.read_packed(tmp_path)
    with pytest.raises(FormatError, match="nothing.btfz: no such file"):
        packed.read_packed(tmp_path / "nothing.btfz")
    assert packed.read_packed(packed_path).path == packed_path


def test_view_subset_error_names_the_subsets(tmp_path, packed_path):
    from safetensors.numpy import load_file, save_file
    p = packed.read_packed(packed_path)
    t = load_file(str(packed_path))
    t["view_subset"] = np.zeros_like(t["view_subset"])
    save_file(t, str(tmp_path / "bad.btfz"), metadata={"mi_btf": json.dumps(p.meta)})
    with pytest.raises(FormatError, match=rf"bad.btfz: tensor 'view_subset' must map views onto all of "
                                          rf"0\.\.{p.meta['subsets'] - 1}$"):
        packed.read_packed(tmp_path / "bad.btfz")


def test_triangle_count_beyond_2_20_is_refused_from_the_header(tmp_path, packed_path):
    """A version-1 file whose view triangulation claims 2^20 + 1 triangles, consistent in every
    size (a sparse file of 100 MB on disk): refused on the count before anything is mapped."""
    header, _ = _container(packed_path)
    t = (1 << 20) + 1
    header["view_planes"]["shape"] = [t, 3, 3]
    header["view_index"]["shape"] = [t, 3]
    header["view_adj"]["shape"] = [t, 3]
    at = 0
    for key in sorted((k for k in header if k != "__metadata__"), key=lambda k: header[k]["data_offsets"][0]):
        size = np.dtype(packed._ST_DTYPES[header[key]["dtype"]]).itemsize * int(np.prod(header[key]["shape"]))
        header[key]["data_offsets"] = [at, at + size]
        at += size
    head = json.dumps(header).encode()
    path = tmp_path / "huge.btfz"
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(head)) + head)
        f.truncate(8 + len(head) + at)
    with pytest.raises(FormatError, match="huge.btfz: tensors 'view_planes' / 'view_grid' missing or of bad shape"):
        packed.read_packed(path)


def test_texel_taps_bilinear_in_float64():
    """Bilinear taps with texel centres at (i + 1/2) / W, wrapping, weights summing to 1 and
    computed in float64 from float32 uv (the Dr.Jit decoder's reference)."""
    rng = np.random.default_rng(4)
    uv = rng.uniform(-1, 2, size=(5000, 2)).astype(np.float32)
    rows, cols, wts = decode.texel_taps(uv, 6, 5)
    u64 = uv.astype(np.float64)
    x, y = u64[:, 0] * 5 - 0.5, u64[:, 1] * 6 - 0.5
    fx, fy = x - np.floor(x), y - np.floor(y)
    assert wts.dtype == np.float64
    np.testing.assert_allclose(wts[:, 3], fx * fy, rtol=0, atol=1e-15)
    np.testing.assert_allclose(wts.sum(axis=1), 1.0, atol=1e-15)
    assert np.array_equal(cols[:, 0], np.floor(x).astype(np.int64) % 5)
    assert np.array_equal(rows[:, 2], (np.floor(y).astype(np.int64) + 1) % 6)
    r, c, w = decode.texel_taps(uv, 6, 5, "nearest")
    assert np.array_equal(c[:, 0], np.floor(u64[:, 0] * 5).astype(np.int64) % 5) and np.all(w == 1)
