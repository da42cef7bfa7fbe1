"""Hostile files: every reader answers with one FormatError naming the file, or reads it.

A bounded property-based run over mutations of the seed corpus (``tests/corpus``),
then one regression test per failure found by the fuzzers (issue #9).
"""
import io
import json
import re
import resource
import shutil
import struct
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import fuzzing
from conftest import file_then
from mi_btf import packed, sampling
from mi_btf.formats import read_bonn_btf, read_ubo2003
from mi_btf.raw import FormatError

#: cases per reader in the suite (benchmarks/fuzz_bench.py runs >= 10 000)
EXAMPLES = {"packed": 2000, "packed2": 1500, "packed2w": 800, "dfmf": 1500, "zip": 600}


@pytest.fixture(scope="module")
def wd():
    return fuzzing.workdir()


@pytest.mark.parametrize("reader", sorted(EXAMPLES))
def test_mutated_files_get_a_clean_answer(reader, wd):
    @settings(max_examples=EXAMPLES[reader], deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(seed=st.integers(0, 2 ** 32 - 1))
    def case(seed):
        outcome, detail = fuzzing.run_case(reader, fuzzing.mutate(reader, seed), wd)
        assert outcome in ("clean error", "accepted"), f"seed {seed}: {outcome}: {detail}"
    case()


def test_corpus_files_are_accepted(wd):
    for reader in fuzzing.READERS:
        assert fuzzing.run_case(reader, fuzzing.corpus(reader), wd) == ("accepted", "")


# --- packed regressions ---------------------------------------------------------------------

def _split(data):
    n = struct.unpack("<Q", data[:8])[0]
    return json.loads(data[8:8 + n]), data[8 + n:]


def _join(header, body, text=None):
    head = (text if text is not None else json.dumps(header)).encode() if not isinstance(text, bytes) else text
    return struct.pack("<Q", len(head)) + head + body


def _packed_variant(edit=None, meta_edit=None, text_edit=None, body_edit=None, reader="packed"):
    hdr, body = _split(fuzzing.corpus(reader))
    meta = json.loads(hdr["__metadata__"]["mi_btf"])
    if meta_edit:
        meta_edit(meta)
    hdr["__metadata__"]["mi_btf"] = json.dumps(meta)
    if edit:
        edit(hdr)
    text = json.dumps(hdr)
    if text_edit:
        text = text_edit(text)
    return _join(hdr, body_edit(body) if body_edit else body, text)


def _set(key, value):
    def edit(h):
        h[key] = value
    return edit


def _tensor(name, field, value):
    def edit(h):
        h[name][field] = value
    return edit


def _move_last_tensor(h, delta):
    """Shift the last tensor's offsets by `delta` bytes (a gap when > 0)."""
    last = max((k for k in h if k != "__metadata__"), key=lambda k: h[k]["data_offsets"][0])
    h[last]["data_offsets"] = [o + delta for o in h[last]["data_offsets"]]


PACKED_CASES = {
    "dtype list": (_packed_variant(_tensor("R", "dtype", ["U8"])), r"tensor 'R': dtype \['U8'\]"),
    "dtype object": (_packed_variant(_tensor("R", "dtype", {})), r"tensor 'R': dtype \{\}"),
    "shape []": (_packed_variant(_tensor("view_planes", "shape", [])), "shape .* is not a list of 1 to 8"),
    "header nested 100000 deep": (_packed_variant(text_edit=lambda t: t.replace(
        '"L":', '"deep": ' + "[" * 100_000 + "]" * 100_000 + ', "L":', 1)), "header nests deeper than 32"),
    "metadata nested 100000 deep": (_packed_variant(meta_edit=_set("source", json.loads("[]")),
                                                    text_edit=lambda t: t.replace(
        '\\"source\\": []', '\\"source\\": ' + "[" * 100_000 + "]" * 100_000, 1)), "metadata 'mi_btf' nests deeper"),
    "4301-digit integer": (_packed_variant(text_edit=lambda t: t.replace('"data_offsets": [0,', '"data_offsets": ['
                                                                          + "1" * 4301 + ",", 1)),
                           "header is not valid JSON .*4300 digits"),
    "bytes after the last tensor": (_packed_variant(body_edit=lambda b: b + b"\0" * 16),
                                    "16 bytes after the last tensor"),
    "gap between tensors": (_packed_variant(edit=lambda h: _move_last_tensor(h, 8),
                                            body_edit=lambda b: b + b"\0" * 8), "gap of 8 bytes before"),
    "overlapping tensors": (_packed_variant(edit=lambda h: _move_last_tensor(h, -8),
                                            body_edit=lambda b: b[:-8]), "overlaps the tensor before"),
    "UTF-16 header": (_packed_variant(text_edit=lambda t: t.encode("utf-16")), "header does not start with '{'"),
    "byte-order mark": (_packed_variant(text_edit=lambda t: t.encode("utf-8-sig")), "header does not start with '{'"),
    "not UTF-8": (_packed_variant(text_edit=lambda t: t.replace('"mi-btf', '"mi-btf\u00e9', 1).encode("latin-1")),
                  "header is not UTF-8"),
    "NaN in the header": (_packed_variant(text_edit=lambda t: t.replace('"data_offsets": [0,',
                                                                         '"data_offsets": [NaN,', 1)),
                          r"header is not valid JSON \(NaN is not a JSON number\)"),
}
for key, value, pattern in (("quantization", 5, "'quantization' is 5"), ("sampling", 5, "'sampling' is 5"),
                            ("interpolation", 5, "'interpolation' is 5"), ("encoder", 5, "'encoder' is 5"),
                            ("source", 5, "'source' is 5"), ("error_report", 5, "'error_report' is 5"),
                            ("bits", 16.0, "'bits' is 16.0"), ("version", True, "'version' is True"),
                            ("format", ["mi-btf"], "'format' is"), ("height", 2.5, "'height' is 2.5")):
    PACKED_CASES[f"metadata {key} = {value!r}"] = (_packed_variant(meta_edit=_set(key, value)), pattern)
PACKED_CASES["encoder.method = 5"] = (_packed_variant(meta_edit=lambda m: m["encoder"].update(method=5)),
                                      r"'encoder.method' is 5")
PACKED_CASES["error_report.prefix[1] = []"] = (_packed_variant(
    meta_edit=lambda m: m["error_report"]["prefix"].__setitem__(1, [])), r"'error_report.prefix\[1\]' is \[\]")
PACKED_CASES["error_report.prefix one row short"] = (_packed_variant(
    meta_edit=lambda m: m["error_report"]["prefix"].pop()), r"'error_report.prefix' has \d+ rows, expected \d+")
PACKED_CASES["error_report.prefix[1].components = 5"] = (_packed_variant(
    meta_edit=lambda m: m["error_report"]["prefix"][1].update(components=5)),
    r"'error_report.prefix\[1\].components' is 5")
PACKED_CASES["__metadata__ value not a string"] = (_packed_variant(edit=lambda h: h["__metadata__"].update(x=5)),
                                                   "'__metadata__' values must all be strings")
PACKED_CASES["byte length against dtype x shape"] = (_packed_variant(_tensor("R", "shape", [1, 2, 3])),
                                                     r"tensor 'R': shape \[1, 2, 3\] of F16 needs 12 bytes")
PACKED_CASES["sampling.views = 3"] = (_packed_variant(meta_edit=lambda m: m["sampling"].update(views=3)),
                                      r"'sampling.views' is 3")
PACKED_CASES["data_offsets backwards"] = (_packed_variant(_tensor("view_planes", "data_offsets", [8, 4])),
                                          r"tensor 'view_planes': data_offsets \[8, 4\] lie outside")
PACKED_CASES["data_offsets negative"] = (_packed_variant(edit=lambda h: _move_last_tensor(h, -(1 << 40))),
                                         r"tensor '\w+': data_offsets \[-\d+, -?\d+\] lie outside")
PACKED_CASES["metadata 'mi_btf' a JSON list"] = (_packed_variant(edit=lambda h: h["__metadata__"].update(mi_btf="[1]")),
                                                 "metadata 'mi_btf' is not a JSON object$")
PACKED_CASES["error_report.bytes = 5"] = (_packed_variant(meta_edit=lambda m: m["error_report"].update(bytes=5)),
                                          r"'error_report.bytes' is 5")
PACKED_CASES["error_report.bytes without R"] = (_packed_variant(
    meta_edit=lambda m: m["error_report"]["bytes"].pop("R")), r"'error_report.bytes.R' is missing")



def _restream(reader, name, edit, tail=b""):
    """The version-2 corpus file of `reader` with the one stream of tensor `name` inflated,
    edited by edit(bytes) -> bytes and deflated again (followed by the bytes `tail`), the
    header written as the writer writes it (``packed.v2_header``)."""
    import zlib
    hdr, body = _split(fuzzing.corpus(reader))
    meta = json.loads(hdr["__metadata__"]["mi_btf"])
    coded = {k: body[slice(*hdr[k]["data_offsets"])] for k in packed.v2_names(meta["coding"]["chunks"])}
    coded[name] = zlib.compress(edit(zlib.decompress(coded[name]))) + tail
    meta["coding"]["chunks"][name] = [len(coded[name])]
    text = packed.v2_header(coded, meta)
    return struct.pack("<Q", len(text)) + text + b"".join(coded.values())


def _values(name, edit, reader="packed"):
    """The corpus file of `reader` with tensor `name`'s values edited in place by edit(array)
    (version 2: through :func:`_restream`)."""
    hdr, body = _split(fuzzing.corpus(reader))
    if json.loads(hdr["__metadata__"]["mi_btf"])["version"] < 2:
        b, e = hdr[name]["data_offsets"]
        a = np.frombuffer(body[b:e], packed._ST_DTYPES[hdr[name]["dtype"]]).copy()
        edit(a)
        return _join(hdr, body[:b] + a.tobytes() + body[e:])
    ref = getattr(packed.read_packed(fuzzing.CORPUS / fuzzing.READERS[reader]), name)

    def values(raw):
        a = np.array(packed.unshuffle(raw, ref.dtype)).reshape(ref.shape)
        edit(a)
        return packed.shuffle(a)
    return _restream(reader, name, values)


def _put(index, value):
    def edit(a):
        a.reshape(-1)[index] = value
    return edit


#: values the tables must not hold (docs/format.md §3.7)
for what, name, edit, pattern in (
        ("views onto one subset", "view_subset", _put(slice(None), 0), r"'view_subset' must map views onto all of 0..1"),
        ("a view direction of length 2", "view_dirs", lambda a: a.__imul__(2), "'view_dirs' must hold unit vectors"),
        ("a light below the horizon", "light_dirs", _put(2, -1.0), "'light_dirs' must hold unit vectors"),
        ("a negative layer scale", "L_range", _put(1, -1.0), "'L_range' has a negative scale"),
        ("a NaN layer offset", "L_range", _put(0, np.nan), "'L_range' has non-finite values"),
        ("an infinite weight", "R", _put(0, np.inf), "'R' has non-finite values"),
        ("a NaN triangle plane", "view_planes", _put(0, np.nan), "'view_planes' has non-finite values"),
        ("a vertex beyond the directions", "view_index", _put(0, 1000), "'view_index' refers to directions outside"),
        ("a neighbour below -1", "light_adj", _put(0, -2), "'light_adj' refers to triangles outside"),
        ("a neighbour beyond the triangles", "view_adj", _put(0, 1000), "'view_adj' refers to triangles outside"),
        ("a grid cell beyond the triangles", "view_grid", _put(0, 1000), "'view_grid' refers to triangles outside")):
    PACKED_CASES[f"version 1: {what}"] = (_values(name, edit), "tensor " + pattern)
_BODY = len(_split(fuzzing.corpus("packed"))[1])
PACKED_CASES["version 1: a tensor the format does not name"] = (_packed_variant(
    edit=lambda h: h.update(extra={"dtype": "U8", "shape": [8], "data_offsets": [_BODY, _BODY + 8]}),
    body_edit=lambda b: b + bytes(8)), r"unknown tensors \['extra'\]")
PACKED_CASES["metadata nested 40 deep"] = (_packed_variant(meta_edit=_set("source", {"a": json.loads("[" * 39 + "]" * 39)})),
                                           "metadata 'mi_btf' nests deeper than 32 levels")
PACKED_CASES["version 2: a stream 4 bytes short"] = (_restream("packed2", "view_subset", lambda raw: raw[:-4]),
                                                     "tensor 'view_subset' stream 0 inflates to other than")
PACKED_CASES["version 2: a stream followed by 3 bytes"] = (_restream("packed2", "view_dirs", bytes, tail=b"abc"),
                                                           "tensor 'view_dirs' stream 0 inflates to other than .* "
                                                           r"\(or holds bytes after its end\)")
PACKED_CASES["metadata with a lone surrogate"] = (_packed_variant(text_edit=lambda t: t.replace(
    '\\"source\\": ', '\\"source\\ud800\\": 0, \\"source\\": ', 1)), "metadata 'mi_btf' is not UTF-8")
PACKED_CASES["version 2: 65536 subsets of 32768² texels"] = (_packed_variant(
    meta_edit=lambda m: m.update(views=65536, subsets=65536, height=32768, width=32768), reader="packed2"),
    "tensor 'L_range' stream 0: .* bytes cannot inflate to the")
PACKED_CASES["__metadata__ without mi_btf"] = (_packed_variant(edit=lambda h: h.update(__metadata__={"x": "y"})),
                                               "no '__metadata__.mi_btf' entry")
PACKED_CASES["version 2: a weight beyond float16"] = (_values("R_range", _put(0, 1e6), "packed2"),
                                                       "tensor 'R_range' gives weights beyond float16")
PACKED_CASES["version 2: views onto one subset"] = (_values("view_subset", _put(slice(None), 0), "packed2"),
                                                     r"tensor 'view_subset' must map views onto all of 0..1")


@pytest.mark.parametrize("case", sorted(PACKED_CASES))
def test_packed_regressions(case, tmp_path):
    data, pattern = PACKED_CASES[case]
    path = tmp_path / "bad.btfz"
    path.write_bytes(data)
    with pytest.raises(FormatError, match=file_then(path, pattern, r"(tensor '\w+':? |metadata field )?")):
        packed.read_packed(path)


def test_deep_json_through_load_dict(tmp_path, variant):
    """1 000 levels, through Mitsuba's plugin constructor (a deeper Python stack)."""
    import mitsuba as mi
    import mi_btf
    mi_btf.register()
    path = tmp_path / "deep.btfz"
    path.write_bytes(_packed_variant(text_edit=lambda t: t.replace('"L":', '"d": ' + "[" * 1000 + "]" * 1000
                                                                    + ', "L":', 1)))
    with pytest.raises(Exception, match="deep.btfz: header nests deeper than 32"):
        mi.load_dict({"type": "btf", "filename": str(path)})


def test_exact_prefix_has_null_psnr(tmp_path, low_rank_raw):
    """A lossless prefix stores PSNR null (JSON has no infinity) and still reads."""
    from compress import compress_file
    from compress.report import format_report
    out = tmp_path / "exact.btfz"
    compress_file(low_rank_raw, out, subset_size=81, components=0, bits=16, progress=False)
    meta = packed.read_packed(out).meta
    assert all(r["psnr_db"] is None or np.isfinite(r["psnr_db"]) for r in meta["error_report"]["prefix"])
    assert "dB" in format_report(meta["error_report"]) or "exact" in format_report(meta["error_report"])


# --- the browser's reader -------------------------------------------------------------------

NODE = shutil.which("node")
READ_PACKED_JS = Path(__file__).resolve().parent / "js" / "read_packed.mjs"
WEB_EXAMPLES = 400          #: mutated files per packed corpus file


@pytest.mark.skipif(NODE is None, reason="needs Node (./run.sh installs it)")
def test_web_reader_answers_as_the_python_reader(tmp_path):
    """mi_btf/web's reader (check.js through packed.js's parsePacked, under Node) refuses every
    mutated packed file and every regression above that the Python reader refuses, with one
    BTFFormatError naming the file and the field the Python reader names, and reads every file
    the Python reader reads to the same layers (their count and the sum of their values). The
    one difference, under Node: a metadata integer written as 8.0, which the Python reader
    refuses (in Chromium there is none: tests/test_site.py)."""
    cases = {f"{r}_{seed}.btfz": fuzzing.mutate(r, seed) for r in ("packed", "packed2", "packed2w")
             for seed in range(WEB_EXAMPLES)}
    cases.update({f"{r}_corpus.btfz": fuzzing.corpus(r) for r in ("packed", "packed2", "packed2w")})
    cases.update({f"regression_{i}.btfz": PACKED_CASES[c][0] for i, c in enumerate(sorted(PACKED_CASES))})
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
    (tmp_path / "list.json").write_text(json.dumps([str(tmp_path / n) for n in cases]))
    run = subprocess.run([NODE, str(READ_PACKED_JS), str(tmp_path / "list.json")], capture_output=True,
                         text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    web = json.loads(run.stdout)
    seen = {"accepted": 0, "refused": 0, "integral float": 0}
    for name in cases:
        js = web[str(tmp_path / name)]
        error, layers = fuzzing.python_answer(tmp_path / name)
        assert fuzzing.web_agrees(name, error, js), (name, error, js)
        if error is None:
            assert (js["layers"], js["sum"]) == layers, name
        seen["accepted" if error is None else "integral float" if fuzzing.INTEGRAL_FLOAT.search(error) else "refused"] += 1
    assert seen["accepted"] >= 50 and seen["refused"] >= 1000 and seen["integral float"] <= 20, seen


# --- DFMF regressions -----------------------------------------------------------------------

def _dfmf_fields():
    """Byte offsets of the corpus DFMF file's fields (header version 5, 4 views x 4 lights, 4 x 3
    texels); `header` is the header size field's value."""
    data = fuzzing.corpus("dfmf")
    head = 10 + int.from_bytes(data[10:14], "little")
    views = head + 4                      # first view's θ
    per_view = 8 + 4 + 4 * 8
    texels = head + 4 + 4 * per_view
    model = texels + 8 + 4 + 4            # w, h, rotation count, component count
    channel = model + 4 + 12 + 36         # colour model, mean, transform
    return data, {"view0_theta": views, "view0_lights": views + 8, "view1_lights": views + per_view + 12,
                  "width": texels, "height": texels + 4, "model": model, "transform": model + 16,
                  "channel0": channel, "header": head - 10, "rgb_scale": 10 + 8 + 240 + 4,
                  "channels": 10 + 8 + 240 + 4 + 12 + 4 + 4}


def _patch(data, at, blob):
    b = bytearray(data)
    b[at:at + len(blob)] = blob
    return bytes(b)


def _k0_file(side):
    """Every channel with k = 0 and a `side` x `side` texel grid: tiny, claiming a huge raw."""
    data, f = _dfmf_fields()
    out = bytearray(data[:f["width"]]) + struct.pack("<II", side, side) + data[f["height"] + 4:f["channel0"]]
    for _ in range(3):
        out += struct.pack("<BIII", 4, 0, 16, side * side)
    return bytes(out)


def _dfmf_cases():
    data, f = _dfmf_fields()
    nan = struct.pack("<f", float("nan"))
    return {
        "k = 0 in every channel, 1024 x 1024": (_k0_file(1024), "channel 0 components is 0"),
        "width 0": (_patch(data, f["width"], struct.pack("<I", 0)), "the width is 0"),
        "NaN angle": (_patch(data, f["view0_theta"], nan), "view 0: angles must be finite"),
        "view with 0 lights": (_patch(data, f["view0_lights"], struct.pack("<I", 0)),
                               "the light count of view 0 is 0"),
        "NaN factor": (data[:-4] + nan, "channel 2: non-finite factor"),
        "inf factor": (data[:-8] + struct.pack("<f", float("inf")) + data[-4:], r"channel \d: non-finite factor"),
        "header size field off by 4": (_patch(data, 10, struct.pack("<I", f["header"] + 4)),
                                       f"header size field says {f['header'] + 4} bytes, the fields take"),
        "2 colour channels": (_two_channels(data, f), "2 colour channels; only 3"),
        "2 views": (_patch(data, f["view0_theta"] - 4, struct.pack("<I", 2)), "the view count is 2, outside"),
        "θ beyond π/2": (_patch(data, f["view0_theta"], struct.pack("<f", 1.6)), "view 0: angles must be finite"),
        "θ of float32(π/2)": (_patch(data, f["view0_theta"], struct.pack("<f", np.pi / 2)),
                              "directions at or below the horizon"),
        "negative θ": (_patch(data, f["view0_lights"] + 4, struct.pack("<f", -0.1)), "the lights of view 0: angles"),
        "other lights in view 1": (_patch(data, f["view1_lights"] + 4, struct.pack("<f", 0.3)),
                                   "view 1 has other light directions than view 0"),
        "NaN RGB scale": (_patch(data, f["rgb_scale"], nan), "the RGB scale .* is not finite"),
        "cut inside the RGB scale": (data[:f["rgb_scale"] + 4], r"truncated while reading the RGB scale \(needs 12 "),
        "scalar size 3": (_patch(data, f["channel0"], b"\x03"), "channel 0: scalar size 3, expected 2, 4 or 8"),
        "cut inside the signature": (data[:6], r"truncated while reading the signature \(needs 10 bytes at offset 0, "
                                               r"file has 6\)"),
        "cut inside the header strings": (data[:10 + 8 + 100], r"truncated while reading the header strings "
                                                               r"\(needs 80 bytes at offset 98, file has 118\)"),
        "another DFMF signature": (data[:7] + b"FX" + data[9:],
                                   r"signature b'!DFMF08FXR' is not a DFMF BTF \(expected !DFMF08FCR\)"),
        "rows against the sampling": (_patch(data, f["channel0"] + 5, struct.pack("<I", 17)),
                                      "channel 0: factor sizes 17 x 12 do not match 4 views x 4 lights"),
    }


def _two_channels(data, f):
    """The corpus file with its channel names R, G only (count 2, header size 5 bytes less)."""
    at = data.index(b"\x01\x00\x00\x00B", 10)
    out = _patch(data[:at] + data[at + 5:], f["channels"], struct.pack("<I", 2))
    return _patch(out, 10, struct.pack("<I", f["header"] - 5))


@pytest.mark.parametrize("case", sorted(_dfmf_cases()))
def test_dfmf_regressions(case, tmp_path):
    data, pattern = _dfmf_cases()[case]
    (tmp_path / "bad.btf").write_bytes(data)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(FormatError, match=file_then(tmp_path / "bad.btf", pattern)):
        read_bonn_btf(tmp_path / "bad.btf", tmp_path / "out.raw", progress=False)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 50_000        # KiB
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.btf"]


@pytest.mark.parametrize("case", sorted(_dfmf_cases()))
def test_dfmf_regressions_through_direct_compression(case, tmp_path):
    """`mi-btf compress bad.btf` (straight from the factors, no import) refuses each file the
    same way, and writes nothing."""
    from compress.encoder import compress_files
    data, pattern = _dfmf_cases()[case]
    (tmp_path / "bad.btf").write_bytes(data)
    with pytest.raises(FormatError, match=file_then(tmp_path / "bad.btf", pattern)):
        compress_files([tmp_path / "bad.btf"], [tmp_path / "out.btfz"], progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.btf"]


def _dfmf_layout(views: int, lights: int, xml: int):
    """[(label, bytes)] of every field of a DFMF file before the factors, spelled out from
    the layout table of docs/format.md §5.2 and the reader's field names (header version
    5 with `xml` bytes of XML and channel names R, G, B, a rotation count of 0)."""
    out = [("the signature", 10), ("the header size", 4), ("the header version", 4)]
    out += [("the header strings", 80)] * 3 + [("ppmm", 4), ("the RGB scale", 12), ("the cosine flag", 4),
                                               ("the XML size", 4), ("the XML", xml), ("the channel count", 4)]
    out += [("a channel name length", 4), ("a channel name", 1)] * 3 + [("the view count", 4)]
    for v in range(views):
        out += [(f"view {v}", 8), (f"the light count of view {v}", 4), (f"the lights of view {v}", 8 * lights)]
    out += [("the width", 4), ("the height", 4), ("the rotation count", 4), ("the component count", 4),
            ("the colour model", 4), ("the colour mean", 12), ("the colour transform", 36)]
    return out


def test_dfmf_cut_inside_any_field_names_that_field(tmp_path):
    """A DFMF file cut at the first, a middle and the last byte of any field is refused with
    "truncated while reading FIELD (needs N bytes at offset O, file has S)", every number
    from the layout; cut inside a channel's factors, with the bytes that channel needs."""
    from mi_btf.formats.bonn_btf import read_header, write_bonn_btf
    from mi_btf.raw import write_raw
    d = sampling.angles_to_dirs(np.array([0.0, 30.0, 60.0]), np.array([0.0, 90.0, 200.0]))
    raw = write_raw(tmp_path / "t.raw", np.random.default_rng(0).random((3, 3, 2, 2, 3)).astype(np.float32), d, d)
    data = write_bonn_btf(raw, tmp_path / "t.btf", components=2, progress=False).read_bytes()
    xml = b"<btf>hand</btf>"
    at = 10 + 4 + 4 + 240 + 4 + 12 + 4                                  # the XML size field
    data = data[:10] + struct.pack("<I", int.from_bytes(data[10:14], "little") + len(xml)) + data[14:at] \
        + struct.pack("<I", len(xml)) + xml + data[at + 4:]
    layout = _dfmf_layout(3, 3, len(xml))
    (tmp_path / "whole.btf").write_bytes(data)
    assert read_header(tmp_path / "whole.btf")["xml"] == xml.decode()
    off = 0
    for label, n in layout:
        for cut in sorted({off, off + n // 2, off + n - 1}) if n else ():
            if cut == 0:
                continue                                                # an empty file has its own message
            (tmp_path / "cut.btf").write_bytes(data[:cut])
            want = f"truncated while reading {label} (needs {n} bytes at offset {off}, file has {cut})"
            with pytest.raises(FormatError, match=file_then(tmp_path / "cut.btf", re.escape(want) + "$")):
                read_header(tmp_path / "cut.btf")
        off += n
    for c in range(3):                                                  # per channel: a header, then S, U, SV
        ss, k, rows, cols = struct.unpack("<BIII", data[off:off + 13])
        assert (rows, cols) == (9, 4) and ss in (2, 4, 8)
        for label, n, at in ((f"channel {c} scalar size", 1, off), (f"channel {c} components", 4, off + 1),
                             (f"channel {c} rows", 4, off + 5), (f"channel {c} columns", 4, off + 9)):
            (tmp_path / "cut.btf").write_bytes(data[:at + n - 1])
            want = f"truncated while reading {label} (needs {n} bytes at offset {at}, file has {at + n - 1})"
            with pytest.raises(FormatError, match=file_then(tmp_path / "cut.btf", re.escape(want) + "$")):
                read_header(tmp_path / "cut.btf")
        need = ss * k * (1 + rows + cols)
        (tmp_path / "cut.btf").write_bytes(data[:off + 13 + need - 1])
        want = f"truncated: channel {c} needs {need} bytes at offset {off + 13}, file has {off + 13 + need - 1}"
        with pytest.raises(FormatError, match=file_then(tmp_path / "cut.btf", re.escape(want) + "$")):
            read_header(tmp_path / "cut.btf")
        off += 13 + need
    assert off == len(data)


def test_dfmf_singular_transform_decodes_with_btflib_matrix(tmp_path):
    """Colour model 11 ignores the stored transform (btflib): a zero matrix warns, decodes."""
    data, f = _dfmf_fields()
    from mi_btf.formats.bonn_btf import RGB_TO_YUV, write_bonn_btf
    from mi_btf.raw import open_raw, write_raw
    import corpus.make_corpus as mk
    d = mk.directions()
    raw = write_raw(tmp_path / "t.raw", mk.values(), d, d)
    good = write_bonn_btf(raw, tmp_path / "m11.btf", components=16, colour_model=11, scalar_size=8,
                          progress=False)
    blob = good.read_bytes()
    at = blob.index(np.asarray(RGB_TO_YUV, "<f4").tobytes())
    (tmp_path / "zero.btf").write_bytes(_patch(blob, at, b"\0" * 36))
    with pytest.warns(UserWarning, match="zero.btf: the stored colour transform is not"):
        back = open_raw(read_bonn_btf(tmp_path / "zero.btf", tmp_path / "z.raw", progress=False))
    np.testing.assert_allclose(back.values, mk.values(), rtol=1e-5, atol=1e-6)


# --- UBO2003 zip regressions ----------------------------------------------------------------

def _zip_with(edit_entry=None, extra=(), method=zipfile.ZIP_STORED, drop=()):
    src = zipfile.ZipFile(io.BytesIO(fuzzing.corpus("zip")))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as dst:
        for i, name in enumerate(src.namelist()):
            if name in drop or any(d in name for d in drop):
                continue
            content = src.read(name)
            if edit_entry:
                name, content = edit_entry(i, name, content)
            dst.writestr(name, content, method)
        for name, content, m in extra:
            dst.writestr(name, content, m)
    return out.getvalue()


def _image(fmt, size=(4, 3), mode="RGB"):
    from PIL import Image
    buf = io.BytesIO()
    Image.new(mode, size).save(buf, fmt)
    return buf.getvalue()


def _first_image(content_fn):
    def edit(i, name, content):
        return name, (content_fn() if i == 1 else content)          # entry 0 is the sidecar
    return edit


def _sidecar(blob):
    def edit(i, name, content):
        return name, (blob if name == "mi-btf.json" else content)
    return edit


def _central_field(data, offset, value: bytes, entry=0):
    """Patch a field of central-directory entry `entry` (and its local header twin)."""
    b = bytearray(data)
    at = -1
    for _ in range(entry + 1):
        at = b.index(b"PK\x01\x02", at + 1)
    b[at + offset:at + offset + len(value)] = value
    return bytes(b)


def _zip_cases():
    """name -> (function making the zip's bytes, regex of the whole message after the path).
    Where the words come from Python's zipfile (bad names, methods, versions), only mi-btf's
    own part is spelled out."""
    base = fuzzing.corpus("zip")
    bad_name = base.replace(b"tl000 pl000 tv000 pv000", b"tl000 pl000 tv000 pv\xff\xfe0")
    e = re.escape
    first = e("entry '00000 tl000 pl000 tv000 pv000.jpg'")
    return {
        "bad UTF-8 name flagged UTF-8": (lambda: _central_field(bad_name, 8, struct.pack("<H", 0x800), entry=1),
                                         r"not a readable zip file \(UnicodeDecodeError: .*\)"),
        "unknown compression method": (lambda: _central_field(base, 10, struct.pack("<H", 99), entry=1),
                                       first + r" cannot be read \(NotImplementedError: .*\)"),
        "zip version 99": (lambda: _central_field(base, 6, struct.pack("<H", 99 * 10), entry=0),
                           r"not a readable zip file \(NotImplementedError: .*\)"),
        "encrypted sidecar": (lambda: _central_field(base, 8, struct.pack("<H", 1), entry=0),
                              e("entry 'mi-btf.json' cannot be read (RuntimeError: ") + ".*encrypted.*\\)"),
        "nested sidecar": (lambda: _zip_with(_sidecar(b'{"scale": ' + b"[" * 20_000 + b"]" * 20_000 + b"}")),
                           e("entry 'mi-btf.json': the sidecar nests deeper than 32 levels")),
        "sidecar scale NaN": (lambda: _zip_with(_sidecar(b'{"scale": NaN}')),
                              e("entry 'mi-btf.json': the sidecar is not valid JSON (NaN is not a JSON number)")),
        "sidecar scale -1": (lambda: _zip_with(_sidecar(b'{"scale": -1}')),
                             e("entry 'mi-btf.json': 'scale' must be a finite number > 0, not -1")),
        "sidecar scale true": (lambda: _zip_with(_sidecar(b'{"scale": true}')),
                               e("entry 'mi-btf.json': 'scale' must be a finite number > 0, not True")),
        "300 MB deflated sidecar": (lambda: _zip_with(_sidecar(b'{"scale": 1, "p": "' + b" " * (300 << 20) + b'"}'),
                                              method=zipfile.ZIP_DEFLATED),
                                    e("entry 'mi-btf.json' claims 314572821 bytes uncompressed; refusing more "
                                      "than 65536")),
        "PNG under a .jpg name": (lambda: _zip_with(_first_image(lambda: _image("PNG"))),
                                  first + e(" is not a JPEG image (starts with b'\\x89PNG\\r\\n\\x1a\\n')")),
        "TIFF under a .jpg name": (lambda: _zip_with(_first_image(lambda: _image("TIFF"))),
                                   first + e(" is not a JPEG image (starts with b'II*\\x00\\x08\\x00\\x00\\x00')")),
        "9000 x 9000 JPEG first": (lambda: _zip_with(_first_image(lambda: _image("JPEG", (9000, 9000), "L"))),
                                   first + e(" is 9000x9000 pixels; refusing more than 16777216")),
        "fewer than 3 directions": (lambda: _zip_with(drop=("tv060", "tv030")),
                                    e("1 view and 4 light directions; need at least 3 each")),
        "second image of another size": (lambda: _zip_with(lambda i, n, c: (n, _image("JPEG", (5, 3)) if i == 2
                                                                                else c)),
                                         e("entry '00001 tl030 pl045 tv000 pv000.jpg' is 5x3, the others 4x3")),
        "θ of 90": (lambda: _zip_with(lambda i, n, c: (n.replace("tv000", "tv090") if i == 1 else n, c)),
                    e("entry '00000 tl000 pl000 tv090 pv000.jpg': θ must be below 90 degrees")),
        "no image names": (lambda: _zip_with(lambda i, n, c: (n.replace(".jpg", ".jpe"), c)),
                           e("no images named like '... tl000 pl000 tv030 pv030.jpg'")),
    }


@pytest.mark.parametrize("case", sorted(_zip_cases()))
def test_zip_regressions(case, tmp_path):
    make, pattern = _zip_cases()[case]
    (tmp_path / "bad.zip").write_bytes(make())
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(FormatError, match=file_then(tmp_path / "bad.zip", pattern) + "$"):
        read_ubo2003(tmp_path / "bad.zip", tmp_path / "out.raw", progress=False)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 100_000       # KiB
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.zip"]


@pytest.mark.parametrize("reader", ["dfmf", "zip"])
def test_import_larger_than_the_free_disk_is_refused_first(reader, tmp_path, monkeypatch):
    """The importers refuse, naming the source file, before writing anything."""
    import collections
    import shutil as sh
    from mi_btf.formats import import_btf
    usage = collections.namedtuple("usage", "total used free")
    monkeypatch.setattr(sh, "disk_usage", lambda p: usage(1 << 30, 1 << 30, 1000))
    src = tmp_path / ("in" + fuzzing.Path(fuzzing.READERS[reader]).suffix)
    src.write_bytes(fuzzing.corpus(reader))
    with pytest.raises(FormatError, match=f"{src.name}: 4 x 4 directions of 4x3 texels make a .* GB raw BTF, "
                                          "more than the 0.0 GB free"):
        import_btf(src, tmp_path / "out.raw", progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == [src.name]
