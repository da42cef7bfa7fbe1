"""Bonn formats: round trips through our writers and readers, and bad files."""
import json
import re
import struct
import zipfile

import numpy as np
import pytest

from conftest import exactly, file_then, low_rank_values
from mi_btf import raw as rawm
from mi_btf import sampling
from mi_btf.formats import detect, import_btf, read_bonn_btf, read_ubo2003, write_bonn_btf, write_ubo2003
from mi_btf.formats.bonn_btf import read_header
from mi_btf.raw import FormatError


@pytest.fixture(scope="module")
def small_raw(tmp_path_factory, ubo):
    path = tmp_path_factory.mktemp("fmt") / "small.raw"
    vals = low_rank_values(2, 81, 81, 6, 5, seed=3) * 0.8 + 0.01
    rawm.write_raw(path, vals, ubo, ubo)
    return path


def test_ubo2003_round_trip(small_raw, tmp_path):
    """zip of 6561 JPEGs: same directions; values within the 8-bit JPEG error."""
    src = rawm.open_raw(small_raw)
    z = write_ubo2003(small_raw, tmp_path / "m.zip", progress=False)
    with zipfile.ZipFile(z) as zf:
        names = [n for n in zf.namelist() if n.endswith(".jpg")]
    assert len(names) == 6561
    assert any(n.endswith(" tl015 pl060 tv030 pv330.jpg") for n in names)
    back = rawm.open_raw(read_ubo2003(z, tmp_path / "back.raw", progress=False))
    assert back.shape == src.shape
    with zipfile.ZipFile(z) as zf:
        side = json.loads(zf.read("mi-btf.json"))
    assert back.meta["source"] == {"kind": "ubo2003-zip", "file": "m.zip", "gamma": side["gamma"],
                                   "order": side["order"], "scale": side["scale"]}      # provenance kept
    assert side["scale"] == float(src.array().max())                  # the default: nothing clips
    assert np.allclose(back.view_dirs, src.view_dirs, atol=1e-5)
    assert np.allclose(back.light_dirs, src.light_dirs, atol=1e-5)
    err = np.abs(back.array() - src.array())
    peak = float(src.array().max())
    assert err.mean() < 0.01 * peak and err.max() < 0.06 * peak


def test_ubo2003_bgr_order(small_raw, tmp_path):
    z = write_ubo2003(small_raw, tmp_path / "bgr.zip", order="bgr", progress=False)
    good = rawm.open_raw(read_ubo2003(z, tmp_path / "good.raw", order="bgr", progress=False))
    swapped = rawm.open_raw(read_ubo2003(z, tmp_path / "swap.raw", order="rgb", progress=False))
    assert np.allclose(swapped.array()[..., ::-1], good.array())
    assert not np.allclose(swapped.array(), good.array(), atol=1e-2)
    # the JPEG itself, decoded by Pillow: stored channel 0 is blue, 2 is red (byte = 255 (x / scale)^(1/2.2))
    import io
    import json as json_
    from PIL import Image
    from mi_btf.formats.ubo2003 import SIDECAR
    r = rawm.open_raw(small_raw)
    src = r.array().astype(np.float64)
    with zipfile.ZipFile(z) as zf:
        scale = json_.loads(zf.read(SIDECAR))["scale"]
        name = next(n for n in zf.namelist() if n.endswith(" tl015 pl060 tv030 pv330.jpg"))
        px = np.asarray(Image.open(io.BytesIO(zf.read(name))).convert("RGB"), np.float64)
    nearest = lambda dirs, t, p: int(np.argmin(np.linalg.norm(
        dirs - sampling.angles_to_dirs(np.array([t]), np.array([p])), axis=1)))
    v, l = nearest(r.view_dirs, 30.0, 330.0), nearest(r.light_dirs, 15.0, 60.0)
    expected = 255 * np.clip(src[v, l] / scale, 0, 1) ** (1 / 2.2)
    assert np.abs(px[..., 0] - expected[..., 2]).mean() < 3 and np.abs(px[..., 2] - expected[..., 0]).mean() < 3
    assert np.abs(px[..., 0] - expected[..., 0]).mean() > 3 * np.abs(px[..., 0] - expected[..., 2]).mean()


def _hand_built_zip(path, colours, sidecar=None):
    """A UBO2003-style zip built with Pillow alone (not our writer): 3 views × 3 lights,
    each image 4 × 4 of one 8-bit colour colours[(view, light)], named as Bonn's
    ("NNNNN tlTTT plPPP tvTTT pvPPP.jpg", light angles first) under a folder."""
    import io
    from PIL import Image
    views, lights = [(0, 0), (30, 90), (60, 200)], [(15, 0), (45, 120), (75, 300)]
    with zipfile.ZipFile(path, "w") as zf:
        if sidecar is not None:
            zf.writestr("mi-btf.json", json.dumps(sidecar))
        for i, (tv, pv) in enumerate(views):
            for j, (tl, pl) in enumerate(lights):
                buf = io.BytesIO()
                Image.new("RGB", (4, 4), colours[i, j]).save(buf, "JPEG", quality=100, subsampling=0)
                zf.writestr(f"images/{3 * i + j:05d} tl{tl:03d} pl{pl:03d} tv{tv:03d} pv{pv:03d}.jpg", buf.getvalue())
    return views, lights


def test_ubo2003_hand_built_zip(tmp_path):
    """The smallest zip a reader takes (3 views, 3 lights) imported with the defaults
    (format by content, gamma 2.2, rgb): value = (byte / 255)^2.2 per channel, the
    directions from the names; with a scale, every value times it."""
    colours = np.random.default_rng(0).integers(20, 236, (3, 3, 3))
    colours = {(i, j): tuple(int(c) for c in colours[i, j]) for i in range(3) for j in range(3)}
    views, lights = _hand_built_zip(tmp_path / "hand.zip", colours)
    got = rawm.open_raw(import_btf(tmp_path / "hand.zip", tmp_path / "hand.raw", progress=False))
    assert got.shape == (3, 3, 4, 4)
    ang = lambda a: sampling.angles_to_dirs(np.array([t for t, _ in a], float), np.array([p for _, p in a], float))
    np.testing.assert_allclose(got.view_dirs, ang(views), atol=1e-6)
    np.testing.assert_allclose(got.light_dirs, ang(lights), atol=1e-6)
    byte = np.array([[colours[i, j] for j in range(3)] for i in range(3)], np.float64)[:, :, None, None]
    vals = got.array().astype(np.float64)
    assert np.abs(255 * vals ** (1 / 2.2) - byte).max() <= 1.5                # within one JPEG level
    assert np.abs(255 * vals ** (1 / 2.0) - byte).max() > 3                   # (the gamma matters)
    scaled = rawm.open_raw(read_ubo2003(tmp_path / "hand.zip", tmp_path / "x3.raw", scale=3.0, progress=False))
    np.testing.assert_allclose(scaled.array(), 3 * got.array(), rtol=1e-6)
    assert scaled.meta["source"]["scale"] == 3.0 and got.meta["source"]["scale"] == 1.0
    # import_btf hands its options to the zip reader: linear, channels swapped, stored as npy
    lin = rawm.open_raw(import_btf(tmp_path / "hand.zip", tmp_path / "lin.raw", fmt="ubo2003", gamma=1.0,
                                   order="bgr", progress=False, store="npy"))
    assert np.abs(255 * lin.array() - byte[..., ::-1]).max() <= 1.5
    assert lin.meta["source"]["gamma"] == 1.0 and lin.meta["source"]["order"] == "bgr"
    assert (tmp_path / "lin.raw" / "values.npy").is_file() and not (tmp_path / "lin.raw" / "values.zarr").exists()


def test_detect_names_what_it_found(tmp_path):
    """The format comes from the first bytes; anything else gets one error naming the file."""
    (tmp_path / "z.bin").write_bytes(b"PK\x03\x04rest")
    (tmp_path / "d.bin").write_bytes(b"!DFMF08FCR...")
    (tmp_path / "fmf.btf").write_bytes(b"!FMF08FCR and more")
    (tmp_path / "pvf.btf").write_bytes(b"!PVF0123456789")
    (tmp_path / "x.btf").write_bytes(b"hello, world")
    (tmp_path / "dir").mkdir()
    assert [detect(tmp_path / n) for n in ("z.bin", "d.bin")] == ["ubo2003", "dfmf"]
    for name, message in (("fmf.btf", "Bonn format b'!FMF08FCR ' is not supported (only DFMF, !DFMF08FCR)"),
                          ("pvf.btf", "Bonn format b'!PVF012345' is not supported (only DFMF, !DFMF08FCR)"),
                          ("x.btf", "unknown BTF format (starts with b'hello, wor'); expected a UBO2003 zip or "
                                    "a DFMF .btf"),
                          ("dir", "is a folder; expected a UBO2003 zip or a DFMF .btf file"),
                          ("nothing.zip", "no such file")):
        with pytest.raises(FormatError, match=exactly(f"{tmp_path / name}: {message}")):
            detect(tmp_path / name)
    with pytest.raises(ValueError, match="^unknown format 'tiff'$"):
        import_btf(tmp_path / "x.btf", tmp_path / "o.raw", fmt="tiff", progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.bin", "dir", "fmf.btf", "pvf.btf", "x.btf", "z.bin"]


def test_entry_names_carry_the_angles_to_a_tenth_of_a_degree():
    """The writer's angle in an entry name: 3 digits, a decimal only where the angle has one
    (23.5 -> "023.5", 7 -> "007"), and the reader's name pattern gives it back."""
    from mi_btf.formats.ubo2003 import NAME, _deg
    a = np.concatenate([[0.0, 7.0, 23.5, 89.9, 100.0, 359.9], np.round(np.random.default_rng(1).uniform(0, 360, 300), 1)])
    for x in a:
        s = _deg(x)
        assert re.fullmatch(r"\d{3}(\.\d)?", s) and float(s) == x and ("." in s) == (x % 1 != 0), (x, s)
    m = NAME.search(f"00001 tl{_deg(23.5)} pl{_deg(7.0)} tv{_deg(89.9)} pv{_deg(359.9)}.jpg")
    assert [float(g) for g in m.groups()] == [23.5, 7.0, 89.9, 359.9]


def test_ubo2003_bad_files(small_raw, tmp_path):
    z = write_ubo2003(small_raw, tmp_path / "m.zip", progress=False)
    cut = tmp_path / "missing.zip"
    with zipfile.ZipFile(z) as src, zipfile.ZipFile(cut, "w") as dst:
        for n in src.namelist():
            if "tl075 pl345 tv045 pv020" not in n:
                dst.writestr(n, src.read(n))
    with pytest.raises(FormatError, match=r"missing.zip: 1 image\(s\) missing for view \(θ 45, φ 20\)"):
        read_ubo2003(cut, tmp_path / "x.raw", progress=False)
    assert not (tmp_path / "x.raw").exists()
    broken = tmp_path / "broken.zip"
    with zipfile.ZipFile(z) as src, zipfile.ZipFile(broken, "w") as dst:
        for n in src.namelist():
            dst.writestr(n, b"not a jpeg" if "tl000 pl000 tv000" in n else src.read(n))
    with pytest.raises(FormatError, match="broken.zip: entry .* is not a JPEG image"):
        read_ubo2003(broken, tmp_path / "y.raw", progress=False)
    junk = tmp_path / "junk.zip"
    junk.write_bytes(b"PK\x03\x04 garbage")
    with pytest.raises(FormatError, match="junk.zip: not a readable zip file"):
        read_ubo2003(junk, tmp_path / "z.raw", progress=False)


@pytest.mark.parametrize("model,size,rotations", [(0, 4, True), (11, 8, True), (0, 2, True), (0, 4, False)])
def test_dfmf_round_trip(tmp_path, ubo, model, size, rotations):
    """Write DFMF with full rank, read back value by value (float16 factors: 1e-3); also the
    9-byte signature !DFMF08FC of a file without rotations."""
    vals = low_rank_values(2, 81, 81, 6, 5, seed=4) + 0.05
    src = rawm.write_raw(tmp_path / "s.raw", vals, ubo, ubo)
    btf = write_bonn_btf(src, tmp_path / "s.btf", components=30, colour_model=model, scalar_size=size,
                         progress=False, rotations=rotations)
    hd = read_header(btf)
    data = btf.read_bytes()
    sig = b"!DFMF08FCR" if rotations else b"!DFMF08FC"                  # then the header size
    assert data[:len(sig)] == sig and hd["version"] == 5                  # read right after the signature
    assert hd["signature"] == ("!DFMF08FCR" if rotations else "!DFMF08FC") and hd["colour_model"] == model
    back = rawm.open_raw(read_bonn_btf(btf, tmp_path / "b.raw", progress=False))
    assert np.allclose(back.view_dirs, ubo, atol=1e-6) and np.allclose(back.light_dirs, ubo, atol=1e-6)
    rel = np.abs(back.array() - vals).max() / vals.max()
    assert rel < (2e-3 if size == 2 else 1e-5)
    assert detect(btf) == "dfmf"
    assert np.array_equal(np.asarray(rawm.open_raw(import_btf(btf, tmp_path / "c.raw", progress=False)).values),
                          back.array())


def test_dfmf_colour_model_11_loses_no_more_than_model_0(tmp_path, cloth_raw):
    """At the same rank a model-11 export decodes about as close to the raw as model 0
    (the reference: a per-channel rank-C PCA of RGB), and its linear-domain fit is what makes it so."""
    ref = rawm.open_raw(cloth_raw).array().astype(np.float64)

    def err(model, iters):
        btf = write_bonn_btf(cloth_raw, tmp_path / f"{model}-{iters}.btf", components=16, colour_model=model,
                             refine_iters=iters, progress=False)
        back = np.asarray(rawm.open_raw(read_bonn_btf(btf, tmp_path / f"{model}-{iters}.raw",
                                                       progress=False)).values)
        return np.linalg.norm(back - ref) / np.linalg.norm(ref)

    # 30 of the default 60 L-BFGS iterations (half the time; measured on this raw: 0.1645 at 30,
    # 0.1639 at 60, against 0.1743 without the fit and 0.1641 for model 0)
    e0, e11, e11_log = err(0, 0), err(11, 30), err(11, 0)
    assert e11 <= 1.1 * e0, (e11, e0, e11_log)
    assert e11 < 0.97 * e11_log, (e11, e11_log, e0)     # the fit is what closes the gap


def test_dfmf_hand_built_bytes(tmp_path):
    """A DFMF file spelled out byte by byte from btflib's layout, not by our writer:
    angular row i = view · nL + light, texel = y · W + x (x fastest, file row 0 on top),
    channel c value = Σ_k U[i, k] · (SV)[x, k], colour model 0, cosine already in the data."""
    import struct
    P = struct.pack
    theta, phis = np.radians(10.0), np.radians([0.0, 120.0, 240.0])
    head = (P("<I", 2) + b"hand-built".ljust(80, b"\0") + b"none".ljust(80, b"\0") + b"none".ljust(80, b"\0")
            + P("<f", 0.0) + P("<3f", 1, 1, 1) + P("<I", 1))                  # version 2: the cosine flag
    head = P("<I", len(head) + 4) + head
    lights = b"".join(P("<2f", theta, ph) for ph in phis)
    sampling_ = P("<I", 3) + b"".join(P("<2f", theta, ph) + P("<I", 3) + lights for ph in phis)
    sv = [[1.0 * (c + 1), 10.0 * (c + 1)] for c in range(3)]                 # texel x = 0, 1
    body = P("<II", 2, 1) + P("<I", 0)                                        # W = 2, H = 1, no rotations
    body += P("<Ii", 1, 0) + P("<3f", 0, 0, 0) + P("<9f", *np.eye(3).ravel())  # k, model 0, mean, M
    for c in range(3):
        body += P("<BIII", 4, 1, 9, 2) + P("<f", 1.0)                          # float32, k = 1, 9 x 2; S
        body += b"".join(P("<f", i + 1.0) for i in range(9))                  # U[i] = i + 1
        body += b"".join(P("<f", x) for x in sv[c])                            # SV[x]
    btf = tmp_path / "hand.btf"
    btf.write_bytes(b"!DFMF08FCR" + head + sampling_ + body)
    raw = rawm.open_raw(read_bonn_btf(btf, tmp_path / "hand.raw", progress=False))
    assert raw.shape == (3, 3, 1, 2)
    assert raw.meta["source"] == {"kind": "bonn-dfmf", "file": "hand.btf", "colour_model": 0,   # provenance
                                  "cosine_in_data": True, "rgb_scale": [1.0, 1.0, 1.0], "setup": "hand-built"}
    vals = raw.array()
    for v in range(3):
        for l in range(3):
            for x in range(2):
                assert np.allclose(vals[v, l, 0, x], [(v * 3 + l + 1) * sv[c][x] for c in range(3)]), (v, l, x)
    assert np.allclose(raw.view_dirs, sampling.angles_to_dirs(np.full(3, 10.0), np.degrees(phis)), atol=1e-6)

    # colour model 11, btflib's undecorrelate.m: Y = exp(D0) - eps, U = D1 (Y + eps),
    # V = D2 (Y + eps), eps = 1e-5, rgb = [[1, 0, 1.13983], [1, -0.39465, -0.5806], [1, 2.03211, 0]] (Y, U, V)
    eps = 1e-5
    y = np.array([0.2, 0.4])                                                   # texel x = 0, 1
    d = [np.log(y + eps), np.array([0.1, 0.1]), np.array([-0.05, 0.2])]       # D_c[i, x] = 1 · d_c[x]
    body11 = P("<II", 2, 1) + P("<I", 0) + P("<Ii", 1, 11) + P("<3f", 0, 0, 0)
    body11 += P("<9f", 0.299, 0.587, 0.114, -0.14713, -0.28886, 0.436, 0.615, -0.51499, -0.10001)
    for c in range(3):
        body11 += P("<BIII", 8, 1, 9, 2) + P("<d", 1.0) + P("<9d", *[1.0] * 9) + P("<2d", *d[c])
    btf11 = tmp_path / "hand11.btf"
    btf11.write_bytes(b"!DFMF08FCR" + head + sampling_ + body11)
    got = np.asarray(rawm.open_raw(read_bonn_btf(btf11, tmp_path / "hand11.raw", progress=False)).values)
    yuv = np.stack([y, d[1] * (y + eps), d[2] * (y + eps)], -1)               # (x, 3)
    rgb = yuv @ np.array([[1, 0, 1.13983], [1, -0.39465, -0.5806], [1, 2.03211, 0]]).T
    assert np.allclose(got, rgb[None, None, None], rtol=1e-5, atol=1e-7)


def test_dfmf_ubo2014_sampling_without_cosine(tmp_path):
    """151 x 151 UBO2014 directions; a file whose data lacks the cosine gets it on import."""
    d = sampling.directions("ubo2014")
    vals = np.ones((151, 151, 2, 2, 3), np.float32) * 0.3
    src = rawm.write_raw(tmp_path / "u.raw", vals, d, d)
    btf = write_bonn_btf(src, tmp_path / "u.btf", components=1, scalar_size=4, progress=False)
    data = bytearray(btf.read_bytes())
    # cosine flag: after signature (10), size, version, 3 x 80 strings, ppmm, 3 floats
    at = 10 + 4 + 4 + 240 + 4 + 12
    assert data[at:at + 4] == b"\x01\x00\x00\x00"
    data[at:at + 4] = b"\x00\x00\x00\x00"
    (tmp_path / "nocos.btf").write_bytes(bytes(data))
    back = rawm.open_raw(read_bonn_btf(tmp_path / "nocos.btf", tmp_path / "b.raw", progress=False))
    assert back.meta["sampling"]["views"] == "ubo2014"
    assert np.allclose(back.array()[:, :, 0, 0, 0], 0.3 * d[None, :, 2], rtol=1e-5)


def test_dfmf_bad_files(tmp_path, small_raw):
    btf = write_bonn_btf(small_raw, tmp_path / "g.btf", components=4, scalar_size=4, progress=False)
    data = btf.read_bytes()
    hd = read_header(btf)
    model_at = hd["factors"][0]["S"] - 13 - 36 - 12 - 4                # before mean, transform, channel 0
    need = 4 * 4 * (1 + 81 * 81 + 30)
    e = re.escape
    cases = {
        "sig.btf": (b"!XXXX08FCR" + data[10:], e("signature b'!XXXX08FCR' is not a DFMF BTF (expected !DFMF08FCR)")),
        "trunc.btf": (data[:-100], e(f"truncated: channel 2 needs {need} bytes at offset {hd['factors'][2]['S']}, "
                                     f"file has {len(data) - 100}")),
        "short.btf": (data[:300], r"truncated while reading .* \(needs \d+ bytes at offset \d+, file has 300\)"),
        "extra.btf": (data + b"\0" * 8, e("8 bytes after the last factor")),
        "model5.btf": (data[:model_at] + struct.pack("<i", 5) + data[model_at + 4:],
                       e("colour model 5 is not supported (0 = RGB, 11 = log-Y, U/Y, V/Y)")),
        "empty.btf": (b"", e("empty file")),
    }
    # a view count claiming 2^31 views must fail on the count, not allocate
    at = 10 + int.from_bytes(data[10:14], "little")
    cases["huge.btf"] = (data[:at] + (1 << 31).to_bytes(4, "little") + data[at + 4:],
                         e("the view count is 2147483648, outside [3, 65536]"))
    for name, (blob, msg) in cases.items():
        (tmp_path / name).write_bytes(blob)
        with pytest.raises(FormatError, match=file_then(tmp_path / name, msg) + "$"):
            read_bonn_btf(tmp_path / name, tmp_path / "o.raw", progress=False)
        assert not (tmp_path / "o.raw").exists()
    (tmp_path / "fmf.btf").write_bytes(b"!FMF12FCER" + b"\0" * 100)
    with pytest.raises(FormatError, match="not supported"):
        detect(tmp_path / "fmf.btf")


def test_import_export_cli(small_raw, tmp_path, capsys):
    """export and import as a user runs them: each option reaches the file, one line each."""
    from mi_btf.cli import main
    c, z = tmp_path / "c.btf", tmp_path / "z.zip"
    assert main(["export", str(small_raw), "--to", "dfmf", "-o", str(c), "-C", "8", "--colour-model", "11",
                 "--fit-iters", "0", "-q"]) == 0
    assert main(["export", str(small_raw), "--to", "ubo2003", "-o", str(z), "--gamma", "1.8", "--order", "bgr",
                 "-q"]) == 0
    assert capsys.readouterr().out.splitlines() == [f"wrote {c} ({c.stat().st_size / 1e6:.2f} MB)",
                                                    f"wrote {z} ({z.stat().st_size / 1e6:.2f} MB)"]
    hd = read_header(c)
    assert hd["colour_model"] == 11 and [f["k"] for f in hd["factors"]] == [8, 8, 8]
    with zipfile.ZipFile(z) as zf:
        assert {k: v for k, v in json.loads(zf.read("mi-btf.json")).items() if k != "scale"} == {
            "gamma": 1.8, "order": "bgr"}
    assert main(["import", str(c), "-o", str(tmp_path / "c.raw"), "-q"]) == 0
    assert main(["import", str(z), "-o", str(tmp_path / "z.raw"), "--gamma", "1.8", "--order", "bgr",
                 "--store", "npy", "-q"]) == 0
    assert capsys.readouterr().out.splitlines() == [f"wrote {tmp_path / 'c.raw'}: 81 views x 81 lights, 5x6 texels",
                                                    f"wrote {tmp_path / 'z.raw'}: 81 views x 81 lights, 5x6 texels"]
    back = rawm.open_raw(tmp_path / "z.raw")
    assert back.meta["source"]["gamma"] == 1.8 and back.meta["source"]["order"] == "bgr"
    assert (tmp_path / "z.raw" / "values.npy").is_file()
    src = rawm.open_raw(small_raw).array()
    assert np.abs(back.array() - src).max() < 0.06 * src.max()         # the same gamma and order both ways
    assert main(["import", str(tmp_path / "nope.btf"), "-o", str(tmp_path / "n.raw")]) == 2
    # the smallest rank the option takes: one component per channel
    assert main(["export", str(small_raw), "--to", "dfmf", "-o", str(tmp_path / "k1.btf"), "-C", "1", "-q"]) == 0
    assert [f["k"] for f in read_header(tmp_path / "k1.btf")["factors"]] == [1, 1, 1]


def test_bad_reader_and_writer_options_are_refused_word_for_word(small_raw, tmp_path):
    """Options outside what the formats define: one ValueError each, before anything is read
    or written."""
    z = write_ubo2003(small_raw, tmp_path / "m.zip", progress=False)
    cases = [
        (lambda: read_ubo2003(z, tmp_path / "o.raw", order="grb", progress=False),
         "channel order must be 'rgb' or 'bgr', not 'grb'"),
        (lambda: read_ubo2003(z, tmp_path / "o.raw", gamma=0.0, progress=False), "gamma must be a number in (0, 10], not 0.0"),
        (lambda: read_ubo2003(z, tmp_path / "o.raw", gamma=float("nan"), progress=False),
         "gamma must be a number in (0, 10], not nan"),
        (lambda: read_ubo2003(z, tmp_path / "o.raw", gamma=10.5, progress=False), "gamma must be a number in (0, 10], not 10.5"),
        (lambda: read_ubo2003(z, tmp_path / "o.raw", scale=-1.0, progress=False), "scale must be a finite number > 0, not -1.0"),
        (lambda: read_ubo2003(z, tmp_path / "o.raw", scale=float("inf"), progress=False),
         "scale must be a finite number > 0, not inf"),
        (lambda: write_bonn_btf(small_raw, tmp_path / "o.btf", scalar_size=3, progress=False),
         "scalar_size must be 2, 4 or 8"),
        (lambda: write_bonn_btf(small_raw, tmp_path / "o.btf", colour_model=3, progress=False),
         "colour model must be 0 (RGB) or 11 (log-Y, U/Y, V/Y)"),
        (lambda: write_bonn_btf(small_raw, tmp_path / "o.btf", colour_model=11, refine_iters=-1, progress=False),
         "refine_iters must be >= 0"),
    ]
    for call, message in cases:
        with pytest.raises(ValueError, match=exactly(message)):
            call()
    assert not (tmp_path / "o.raw").exists() and not (tmp_path / "o.btf").exists()
    # the boundary values are taken
    assert rawm.open_raw(read_ubo2003(z, tmp_path / "g10.raw", gamma=10.0, progress=False)).shape[0] == 81


def test_import_and_export_show_progress_unless_quiet(small_raw, tmp_path, capsys, finished_bars):
    """Without -q the conversions show their bars (the model-11 fit one per channel, counting
    its iterations); with -q nothing is written to stderr."""
    from mi_btf.cli import main
    c = tmp_path / "c.btf"
    assert main(["export", str(small_raw), "--to", "dfmf", "-o", str(c), "-C", "4", "--colour-model", "11",
                 "--fit-iters", "3"]) == 0
    assert main(["import", str(c), "-o", str(tmp_path / "c.raw")]) == 0
    assert f"import {c.name}" in capsys.readouterr().err
    fits = [b for b in finished_bars if b[0] and "linear-domain fit" in b[0]]
    assert [b[0] for b in fits] == [f"  model 11 {ch}: linear-domain fit" for ch in "YUV"], finished_bars
    assert all(1 <= n <= total == 3 for _, n, total in fits), fits
    assert ("import c.btf", 81, 81) in finished_bars
    assert main(["import", str(c), "-o", str(tmp_path / "q.raw"), "-q"]) == 0
    assert capsys.readouterr().err == ""
