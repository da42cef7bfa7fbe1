"""Raw value stores (docs/format.md §2): values.zarr and values.npy hold the same BTF, the zarr
reader's and the folder's musts one malformed store each, and the low-rank generator's known quality."""
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from conftest import low_rank_values
from compress.encoder import compress
from mi_btf import raw as rawm
from mi_btf.raw import FormatError


@pytest.fixture(scope="module")
def values(ubo):
    return low_rank_values(2, 81, 81, 6, 5, seed=4) * 0.8 + 0.01


@pytest.fixture(scope="module")
def stores(tmp_path_factory, values, ubo):
    root = tmp_path_factory.mktemp("stores")
    return {(store, comp): rawm.write_raw(root / f"{store}-{comp}.raw", values, ubo, ubo, store=store,
                                          compression=comp)
            for store, comp in (("zarr", "none"), ("zarr", "zstd"), ("npy", "none"))}


def test_every_store_holds_the_values_and_compresses_alike(stores, values):
    ref = None
    for (store, comp), path in stores.items():
        r = rawm.open_raw(path)
        assert (path / f"values.{store}").exists() and not (path / f"values.{'npy' if store == 'zarr' else 'zarr'}").exists()
        assert np.array_equal(r.array(), values), (store, comp)
        assert np.array_equal(r.view(17), values[17])
        assert np.array_equal(r.view_block(17), values[17].transpose(1, 2, 0, 3).reshape(30, 243))
        tensors, _ = compress(r, subset_size=9, components=3, progress=False)
        if ref is None:
            ref = tensors
        for k in ("layers", "L_range", "R_range"):                      # version 2: the coded bytes
            assert tensors[k] == ref[k], (store, comp, k)
    zstd = sum(f.stat().st_size for f in (stores["zarr", "zstd"] / "values.zarr").rglob("*") if f.is_file())
    assert zstd < values.nbytes                                     # smooth test data does compress


def test_partial_writes_fill_whole_views(tmp_path, values, ubo):
    """RawWriter takes a view and light at a time (as the zip importer writes) into a zarr store."""
    with rawm.RawWriter(tmp_path / "p.raw", ubo, ubo, 6, 5) as wr:
        for v in (3, 0, 1, 2, *range(4, 81)):                       # out of order: each view once
            for l in range(81):
                wr.values[v, l] = values[v, l]
    assert np.array_equal(rawm.open_raw(tmp_path / "p.raw").array(), values)


def _zarr_meta(path):
    return path / "values.zarr" / "zarr.json"


def _edit(key, value):
    def go(p):
        m = json.loads(_zarr_meta(p).read_text())
        if value is KeyError:
            del m[key]
        else:
            m[key] = value
        _zarr_meta(p).write_text(json.dumps(m))
    return go


def _truncate(p):
    chunk = p / "values.zarr" / "c" / "5" / "0" / "0" / "0" / "0"
    chunk.write_bytes(chunk.read_bytes()[:100])


def _remove_chunk(p):
    (p / "values.zarr" / "c" / "7" / "0" / "0" / "0" / "0").unlink()


def _both(p):
    np.save(p / "values.npy", np.zeros(3, np.float32))


#: docs/format.md §2.1, one case per "a reader MUST reject" line: (case, edit, message)
ZARR_MUSTS = [
    ("no zarr.json", lambda p: _zarr_meta(p).unlink(), "zarr.json: missing"),
    ("zarr.json not JSON", lambda p: _zarr_meta(p).write_text("{oops"), "zarr.json: the file is not valid JSON"),
    ("zarr_format 2", _edit("zarr_format", 2), "field 'zarr_format'"),
    ("a group", _edit("node_type", "group"), "field 'node_type'"),
    ("shape differs", _edit("shape", [81, 81, 6, 5, 4]), "field 'shape'"),
    ("float64", _edit("data_type", "float64"), "field 'data_type'"),
    ("storage transformer", _edit("storage_transformers", [{"name": "x"}]), "field 'storage_transformers'"),
    ("chunks split images", _edit("chunk_grid", {"name": "regular", "configuration": {"chunk_shape": [1, 81, 3, 5, 3]}}),
     "field 'chunk_grid'"),
    ("irregular grid", _edit("chunk_grid", {"name": "rectilinear"}), "field 'chunk_grid'"),
    ("v2 chunk keys", _edit("chunk_key_encoding", {"name": "v2"}), "field 'chunk_key_encoding'"),
    ("big-endian", _edit("codecs", [{"name": "bytes", "configuration": {"endian": "big"}}]), "field 'codecs'"),
    ("unknown codec", _edit("codecs", [{"name": "transpose", "configuration": {"order": [0, 1, 2, 3, 4]}},
                                       {"name": "bytes"}]), "field 'codecs'"),
    ("no codecs", _edit("codecs", KeyError), "field 'codecs'"),
    ("codec not an object", _edit("codecs", ["bytes"]), "field 'codecs'"),
    ("codec configuration not an object", _edit("codecs", [{"name": "bytes", "configuration": 3}]), "field 'codecs'"),
    ("missing chunk", _remove_chunk, "chunk c/7/0/0/0/0 (views from 7, lights from 0) is missing"),
    ("truncated chunk", _truncate, "chunk c/5/0/0/0/0 is 100 bytes; its shape [1, 81, 6, 5, 3] needs 29160"),
    ("both stores", _both, "holds both values.zarr and values.npy"),
    ("neither store", lambda p: shutil.rmtree(p / "values.zarr"), "values.zarr or values.npy missing"),
]


def _refused(tmp_path, good, edit, message):
    """A copy of the raw folder `good`, edited, is one FormatError naming its path and `message`."""
    bad = tmp_path / "bad.raw"
    shutil.copytree(good, bad)
    edit(bad)
    with pytest.raises(FormatError) as e:
        rawm.open_raw(bad)
    assert message in str(e.value) and str(bad) in str(e.value), str(e.value)


@pytest.mark.parametrize("case,edit,message", ZARR_MUSTS, ids=[c[0] for c in ZARR_MUSTS])
def test_zarr_reader_musts(tmp_path, stores, case, edit, message):
    _refused(tmp_path, stores["zarr", "none"], edit, message)


def _doc(key, value):
    """Set btf.json's `key` to `value` (KeyError: remove it)."""
    def go(p):
        d = json.loads((p / "btf.json").read_text())
        if value is KeyError:
            del d[key]
        else:
            d[key] = value(d) if callable(value) else value
        (p / "btf.json").write_text(json.dumps(d))
    return go


def _npy(edit):
    """Rewrite values.npy's bytes with `edit(bytes)`."""
    def go(p):
        f = p / "values.npy"
        f.write_bytes(edit(f.read_bytes()))
    return go


def _npy_header(old, new):
    return _npy(lambda b: b.replace(old, new, 1))


def _dirs(edit):
    return lambda d: [edit(i, r) for i, r in enumerate(d["view_dirs"])]


#: docs/format.md §2, one case per clause of the folder's "a reader MUST reject" list, on a
#: values.npy store (the zarr store's own lines are ZARR_MUSTS): (case, edit, message)
RAW_MUSTS = [
    ("no btf.json", lambda p: (p / "btf.json").unlink(), "btf.json: missing"),
    ("no value store", lambda p: (p / "values.npy").unlink(), "values.zarr or values.npy missing"),
    ("btf.json not JSON", lambda p: (p / "btf.json").write_text("[1,"), "btf.json: the file is not valid JSON"),
    ("btf.json NaN", lambda p: (p / "btf.json").write_text('{"format": NaN}'), "NaN is not a JSON number"),
    ("btf.json nested 40 deep", lambda p: (p / "btf.json").write_text("[" * 40 + "]" * 40), "nests deeper than 32"),
    ("btf.json over 64 MiB", lambda p: (p / "btf.json").write_bytes(b" " * ((64 << 20) + 1)),
     "implausibly large (> 64 MiB)"),
    ("btf.json not an object", lambda p: (p / "btf.json").write_text("[]"), "btf.json: not a JSON object"),
    ("format", _doc("format", "mi-btf"), "field 'format'"),
    ("version 2", _doc("version", 2), "field 'version' is 2"),
    ("version 1.0", _doc("version", 1.0), "field 'version' is 1.0"),
    ("version true", _doc("version", True), "field 'version' is True"),
    ("convention", _doc("convention", "brdf"), "field 'convention'"),
    ("colour_space", _doc("colour_space", "acescg"), "field 'colour_space'"),
    ("dtype", _doc("dtype", "float16"), "field 'dtype'"),
    ("sampling not an object", _doc("sampling", "ubo2003"), "field 'sampling' must be an object"),
    ("source not an object", _doc("source", [1]), "field 'source' must be an object"),
    ("noise not an object", _doc("noise", [1.0] * 81), "field 'noise' must be"),
    ("noise energy not one per view", _doc("noise", {"energy": [1.0] * 80}), "[81 numbers >= 0, one per view]"),
    ("noise energy negative", _doc("noise", {"energy": [1.0] * 80 + [-1e-9]}), "field 'noise' must be"),
    ("noise energy a string", _doc("noise", {"energy": [1.0] * 80 + ["1"]}), "field 'noise' must be"),
    ("noise energy beyond float64", _doc("noise", {"energy": [1.0] * 80 + [10 ** 400]}), "field 'noise' must be"),
    ("noise estimator not a string", _doc("noise", {"energy": [1.0] * 81, "estimator": 2}), "field 'noise' must be"),
    ("noise member unknown", _doc("noise", {"energy": [1.0] * 81, "spp": 4}), "field 'noise' must be"),
    ("view_dirs missing", _doc("view_dirs", KeyError), "view_dirs: expected an (N >= 3, 3) array"),
    ("view_dirs pairs", _doc("view_dirs", _dirs(lambda i, r: r[:2])), "view_dirs: expected a list of [x, y, z]"),
    ("view_dirs strings", _doc("view_dirs", _dirs(lambda i, r: [str(x) for x in r])),
     "view_dirs: expected a list of [x, y, z]"),
    ("2 light_dirs", _doc("light_dirs", lambda d: d["light_dirs"][:2]), "light_dirs: expected an (N >= 3, 3)"),
    ("65537 light_dirs", _doc("light_dirs", lambda d: [d["light_dirs"][0]] * 65537), "more than 65536"),
    ("not unit", _doc("view_dirs", _dirs(lambda i, r: [2 * x for x in r] if i == 5 else r)), "not unit vectors"),
    ("on the horizon", _doc("light_dirs", lambda d: d["light_dirs"][:-1] + [[1.0, 0.0, 0.0]]),
     "strictly above the horizon"),
    ("shape of 4", _doc("shape", lambda d: d["shape"][:4]), "field 'shape'"),
    ("shape 0", _doc("shape", lambda d: [81, 81, 0, 5, 3]), "field 'shape'"),
    ("shape 2 colours", _doc("shape", lambda d: [81, 81, 6, 5, 2]), "field 'shape'"),
    ("shape float", _doc("shape", lambda d: [81, 81, 6.0, 5, 3]), "field 'shape'"),
    ("shape against view_dirs", _doc("shape", lambda d: [80, 81, 6, 5, 3]), "matching 81 view_dirs"),
    ("shape beyond 32768", _doc("shape", lambda d: [81, 81, 6, 32769, 3]), "H and W <= 32768"),
    ("npy version 3", _npy(lambda b: b[:6] + b"\x03\x00" + b[8:]), "values.npy: not a .npy file"),
    ("npy header broken", _npy_header(b"'descr'", b"'des(r'"), "values.npy: not a .npy file"),
    ("npy float64", _npy_header(b"'<f4'", b"'<f8'"), "array is float64"),
    ("npy big-endian", _npy_header(b"'<f4'", b"'>f4'"), "array is >f4"),
    ("npy Fortran order", _npy_header(b"False", b"True "), "(Fortran order)"),
    ("npy shape differs", _npy_header(b"(81, 81, 6, 5, 3)", b"(81, 81, 5, 6, 3)"), "btf.json says <f4[81, 81, 6, 5, 3]"),
    ("npy truncated", _npy(lambda b: b[:-4]), "the header needs"),
    ("npy padded", _npy(lambda b: b + b"\0" * 4), "the header needs"),
]


@pytest.mark.parametrize("case,edit,message", RAW_MUSTS, ids=[c[0] for c in RAW_MUSTS])
def test_raw_reader_musts(tmp_path, stores, case, edit, message):
    """Each malformed folder is one FormatError naming the file (btf.json, values.npy or the
    folder) and the field."""
    _refused(tmp_path, stores["npy", "none"], edit, message)


def test_corrupt_compressed_chunk_is_a_clean_error(tmp_path, stores):
    """A zstd chunk that passes the size checks but does not decode: the view read names it."""
    bad = tmp_path / "bad.raw"
    shutil.copytree(stores["zarr", "zstd"], bad)
    chunk = bad / "values.zarr" / "c" / "9" / "0" / "0" / "0" / "0"
    chunk.write_bytes(b"\x28\xb5\x2f\xfd" + bytes(range(200)))
    r = rawm.open_raw(bad)
    assert np.array_equal(r.view(8), rawm.open_raw(stores["zarr", "zstd"]).view(8))
    with pytest.raises(FormatError, match=r"values.zarr: view 9: its chunk cannot be read"):
        r.view_block(9)
    with pytest.raises(FormatError, match="view 9"):
        compress(r, subset_size=81, components=2, progress=False)


def test_generated_btf_has_its_known_quality(tmp_path):
    """`mi-btf generate`: PCA with the mean plus C >= rank components leaves the noise,
    whose RMSE is known: σ·sqrt(1 − (C+1)/texels) (the C + 1 kept texel-side dimensions take
    their share of it), plus the 16-bit quantization; one component fewer and the error is well above."""
    from mi_btf.synth.lowrank import lowrank_raw
    sigma, rank, n = 0.01, 4, 16 * 16
    lowrank_raw(tmp_path / "g.raw", res=16, rank=rank, noise=sigma, progress=False, threads=2)
    lowrank_raw(tmp_path / "g1.raw", res=16, rank=rank, noise=sigma, progress=False, threads=1, store="npy")
    r = rawm.open_raw(tmp_path / "g.raw")
    assert np.array_equal(r.array(), rawm.open_raw(tmp_path / "g1.raw").array())   # seeded per view
    assert r.meta["source"] == {"kind": "mi-btf generate", "rank": rank, "noise": sigma, "seed": 0, "res": 16}
    for c in (rank, rank + 4):
        _, meta = compress(r, subset_size=81, components=c, bits=16, progress=False)
        want = sigma * np.sqrt(1 - (c + 1) / n)
        assert meta["error_report"]["rmse"] == pytest.approx(want, rel=0.02), c
    assert meta["error_report"]["prefix"][rank - 1]["rmse"] > 1.4 * sigma     # one component short


def test_mutated_zarr_metadata_gets_a_clean_answer(tmp_path, stores):
    """400 random edits of zarr.json (fuzzing's JSON mutator, nested up to 3 edits): each store
    opens and reads all its views, or is one FormatError naming the file; nothing else."""
    import random

    import fuzzing
    base = json.loads(_zarr_meta(stores["zarr", "none"]).read_text())
    bad = tmp_path / "f.raw"
    shutil.copytree(stores["zarr", "none"], bad)
    outcomes = {"clean": 0, "accepted": 0}
    for seed in range(400):
        rng = random.Random(seed)
        doc = json.loads(json.dumps(base))
        for _ in range(rng.randrange(1, 4)):                       # a copy after each edit: the
            doc = json.loads(json.dumps(fuzzing._edit_json(rng, doc)))   # mutator shares its values
        _zarr_meta(bad).write_text(json.dumps(doc))
        try:
            r = rawm.open_raw(bad)
            for v in range(r.shape[0]):
                r.view(v)
            outcomes["accepted"] += 1
        except FormatError as e:
            assert str(bad) in str(e), (seed, e)
            outcomes["clean"] += 1
    assert outcomes["clean"] > 300 and outcomes["accepted"] > 0, outcomes


def test_zip_batch_import_is_hidden_beside_the_output_and_removed(tmp_path, monkeypatch):
    """`compress_files` imports a zip into a hidden folder next to the output (same disk, not
    mistaken for a result if the run is killed) and removes it after."""
    import fuzzing
    import mi_btf.formats as formats
    from compress.encoder import compress_files
    src = tmp_path / "in" / "tiny.zip"
    src.parent.mkdir()
    src.write_bytes(fuzzing.corpus("zip"))
    seen, real = [], formats.import_btf
    monkeypatch.setattr(formats, "import_btf", lambda path, out, **kw: (seen.append(Path(out)), real(path, out, **kw))[1])
    out = tmp_path / "out" / "tiny.btfz"
    out.parent.mkdir()
    compress_files([src], [out], components=2, progress=False)
    assert len(seen) == 1 and seen[0].parent.parent == out.parent and seen[0].parent.name.startswith(".tiny.zip.import-")
    assert not seen[0].parent.exists() and sorted(p.name for p in out.parent.iterdir()) == ["tiny.btfz"]


@pytest.mark.parametrize("kw", [{}, {"method": "exact"}, {"target_bytes": 60000}], ids=["randomized", "exact", "rate"])
def test_the_progress_bar_ends_full(tmp_path, stores, finished_bars, kw):
    """Every view read the bar announced is counted, no more: it closes at n == total > 0."""
    from compress import compress_file
    compress_file(stores["npy", "none"], tmp_path / "p.btfz", subset_size=9, components=2, progress=True, **kw)
    bars = [b for b in finished_bars if b[0] == "compress"]
    assert len(bars) == 1 and bars[0][1] == bars[0][2] > 0, finished_bars


def test_one_bar_for_many_inputs_ends_full(tmp_path, stores, finished_bars):
    """compress_files over a raw folder, a DFMF file and a UBO2003 zip: one bar, whose total
    grows as each input announces its reads (a DFMF conversion counts its views, the zip's
    import one step), ends with every announced read counted."""
    from compress.encoder import compress_files
    from mi_btf.formats import write_bonn_btf, write_ubo2003
    src = stores["npy", "none"]
    btf = write_bonn_btf(src, tmp_path / "d.btf", components=4, progress=False)
    zp = write_ubo2003(src, tmp_path / "z.zip", progress=False)
    compress_files([src, btf, zp], [tmp_path / f"{n}.btfz" for n in "abc"], subset_size=9, components=2,
                   progress=True)
    bars = [b for b in finished_bars if b[0] == "compress"]
    # a raw: 5 passes over its 81 views (randomized PCA: start, 2 power iterations, projection;
    # then the error report); the DFMF file: its 81 views; the zip: its import, then as a raw
    n = 5 * 81 + 81 + 1 + 5 * 81
    assert bars == [("compress", n, n)], finished_bars


def test_compression_shows_progress_in_views(tmp_path, stores, capsys):
    from compress import compress_file
    compress_file(stores["npy", "none"], tmp_path / "p.btfz", subset_size=9, components=2, progress=True)
    err = capsys.readouterr().err
    assert re.search(r"\d+/\d+ \[[^\]]*(\bview/s|s/view\b)", err), err[-300:]          # tqdm's rate, per view
    assert re.search(r"(^|\r)compress: +\d+%", err), err[-300:]                          # and its label
    compress_file(stores["npy", "none"], tmp_path / "q.btfz", subset_size=9, components=2, progress=False)
    assert capsys.readouterr().err == ""
