"""Rate control (compress/rate.py, docs/format.md §3.8): byte and PSNR targets, the predicted
error against the measured one, the layout of subsets with fewer components."""
import numpy as np
import pytest

from compress import compress_file
from compress.encoder import compress
from compress.quantize import quantize_step
from mi_btf import decode, packed, raw as rawm

from conftest import exactly, low_rank_values


#: Rate control's choices do not depend on the deflate coder (only its byte counts do): these
#: tests use the fast one; test_bytes_target_fits_and_beats_the_seed_configuration keeps the
#: default (zopfli), and tests/test_packed.py compares the two.
FAST = {"deflate": "fast"}


def _noisy(path, ubo, side: int, noise_seed: int, seed: int):
    """A raw folder at path: rank-12 values (side² texels) times 1 + 2 % Gaussian noise."""
    rng = np.random.default_rng(noise_seed)
    vals = low_rank_values(12, 81, 81, side, side, seed=seed)
    vals = (vals * (1 + 0.02 * rng.standard_normal(vals.shape))).astype(np.float32)
    rawm.write_raw(path, vals, ubo, ubo)
    return path


@pytest.fixture(scope="module")
def noisy_raw(tmp_path_factory, ubo):
    """A BTF of rank 12 per subset-ish structure plus 2 % noise, 16² texels: compressible, not exactly."""
    return _noisy(tmp_path_factory.mktemp("rate") / "noisy.raw", ubo, 16, 3, 11)


def _seed_file(raw, out):
    meta = compress_file(raw, out, subset_size=3, components=8, method="exact", quant="seed", version=1,
                         progress=False)
    return out.stat().st_size, meta["error_report"]["psnr_db"]


@pytest.mark.parametrize("version", [1, 2])
def test_seed_quantization_is_the_documented_fixed_range(low_rank_raw, tmp_path, version):
    """quantization "seed" (docs/format.md §3): the mean layer over [0, 1] and 10·U over
    [−1, 1] in every subset, i.e. L_range (offset, scale) = (0, 1), then (−0.1, 0.2); the
    stored codes decode to those ranges."""
    from mi_btf.packed import read_packed
    compress_file(low_rank_raw, tmp_path / "s.btfz", subset_size=3, components=4, quant="seed", version=version,
                  progress=False)
    p = read_packed(tmp_path / "s.btfz")
    assert p.meta["quantization"] == "seed"
    want = np.broadcast_to(np.array([[0.0, 1.0]] + [[-0.1, 0.2]] * 4, np.float32)[:, None], p.L_range.shape)
    assert np.array_equal(p.L_range, want)
    lay = p.layers()
    assert lay[0].min() >= 0 and lay[0].max() <= 1 and lay[1:].min() >= -0.1 - 1e-7 and lay[1:].max() <= 0.1 + 1e-7


def test_bytes_target_fits_and_beats_the_seed_configuration(noisy_raw, tmp_path):
    """--bytes N: a file of at most N bytes that uses most of them, with a clearly better PSNR
    than the seed configuration's file of N bytes (the independent reference). Zlib level 9
    (--deflate fast) here; the default coder (zopfli) meets a byte target in
    test_cli_notes_a_target_the_component_cap_keeps_it_from."""
    n, seed_db = _seed_file(noisy_raw, tmp_path / "seed.btfz")
    meta = compress_file(noisy_raw, tmp_path / "r.btfz", target_bytes=n, progress=False, **FAST)
    size = (tmp_path / "r.btfz").stat().st_size
    assert 0.95 * n <= size <= n, (size, n)
    assert meta["error_report"]["psnr_db"] > seed_db + 1.0, (meta["error_report"]["psnr_db"], seed_db)
    rate = meta["encoder"]["rate"]
    assert rate["target_bytes"] == n and rate["target_psnr"] is None
    assert max(rate["subset_components"]) == meta["components"]
    from compress.rate import R_SCALE
    assert rate["r_scale"] == R_SCALE and rate["lambda"] > 0 and rate["step"] > 0
    p = packed.read_packed(tmp_path / "r.btfz")                       # the recorded step is the one used:
    cols = np.bincount(p.view_subset) * p.meta["lights"] * 3            # Δ for the components, Δ / √cols
    steps = np.ones(p.L_range.shape[:2]) * rate["step"]                 # for the means (docs/format.md §3.8)
    steps[0] /= np.sqrt(cols)
    sc = p.L_range[..., 1].astype(np.float64)
    offs = p.L_range[..., 0].astype(np.float64)
    used = sc == (steps * 255).astype(np.float32)                      # the rest: spans beyond 255 steps
    assert used[1:][sc[1:] > 0].mean() > 0.3 and (sc[sc > 0] >= (steps * 255).astype(np.float32)[sc > 0]).all()
    assert np.allclose(offs[used] / steps[used], np.round(offs[used] / steps[used]), atol=1e-3)


@pytest.mark.parametrize("scale", [0.3, 1.5])
def test_prediction_matches_the_measured_error(noisy_raw, tmp_path, scale):
    """The plan's predicted PSNR (from the PCA's energies and the quantization noise model) is
    within 0.5 dB of the error report, measured against the raw; smaller targets, lower PSNR."""
    from compress import rate
    n, _ = _seed_file(noisy_raw, tmp_path / "seed.btfz")
    seen = {}
    real_plan = rate.plan

    def spy(*a, **kw):
        seen["plan"] = real_plan(*a, **kw)
        return seen["plan"]
    rate.plan = spy
    try:
        meta = compress_file(noisy_raw, tmp_path / "r.btfz", target_bytes=int(n * scale), progress=False, **FAST)
    finally:
        rate.plan = real_plan
    assert seen["plan"]["psnr"] == pytest.approx(meta["error_report"]["psnr_db"], abs=0.5)


def test_psnr_target_is_reached_with_few_bytes(noisy_raw, tmp_path):
    """--psnr X: the measured PSNR reaches X (within 0.05 dB); a file 20 % smaller, chosen for
    its byte count, does not."""
    meta = compress_file(noisy_raw, tmp_path / "p.btfz", target_psnr=40.0, progress=False, **FAST)
    assert meta["error_report"]["psnr_db"] >= 40.0 - 0.05
    size = (tmp_path / "p.btfz").stat().st_size
    small = compress_file(noisy_raw, tmp_path / "s.btfz", target_bytes=int(0.8 * size), progress=False, **FAST)
    assert small["error_report"]["psnr_db"] < 40.0


def test_a_psnr_target_out_of_reach_gives_the_best_file_there_is(noisy_raw, tmp_path):
    """--psnr beyond what C_max components can reach: the highest PSNR any configuration
    gives (as a byte budget without limit finds it), not the smallest of the failing files."""
    meta = compress_file(noisy_raw, tmp_path / "p.btfz", target_psnr=150.0, components=16, progress=False, **FAST)
    best = compress_file(noisy_raw, tmp_path / "b.btfz", target_bytes=2 ** 40, components=16, progress=False, **FAST)
    assert meta["error_report"]["psnr_db"] == pytest.approx(best["error_report"]["psnr_db"], abs=0.05)
    assert meta["error_report"]["psnr_db"] < 150.0
    assert meta["encoder"]["rate"]["subset_components"] == [16] * meta["subsets"]


def test_subsets_with_fewer_components_are_zero_beyond(noisy_raw, tmp_path):
    """A subset with k_s < C components holds zero layers beyond k_s (scale 0, R = 0), so a
    decode of the whole file equals a decode of its first k_s components for that subset."""
    n, _ = _seed_file(noisy_raw, tmp_path / "seed.btfz")
    meta = compress_file(noisy_raw, tmp_path / "r.btfz", target_bytes=n // 2, progress=False, **FAST)
    p = packed.read_packed(tmp_path / "r.btfz")
    ks = meta["encoder"]["rate"]["subset_components"]
    assert min(ks) < max(ks)                    # the allocation differs between subsets
    for s, k in enumerate(ks):
        assert np.all(p.L_range[k + 1:, s, 1] == 0)
        views = np.flatnonzero(p.view_subset == s)
        assert np.all(np.asarray(p.R[k + 1:, views]) == 0)
        v = int(views[0])
        np.testing.assert_array_equal(decode.decode_image(p, v, 7), decode.decode_image(p, v, 7, components=k))


def test_quantize_step_uses_one_step_from_a_multiple():
    """quantize_step: offsets are multiples of the step, every value within half a step, a
    layer whose span needs more levels than 2^bits falls back to its own range."""
    rng = np.random.default_rng(0)
    layers = np.vstack([rng.random(500) * 0.2, rng.standard_normal(500) * 0.01, rng.standard_normal(500) * 5])
    step = 0.002
    q, rng_ = quantize_step(layers, step, 8)
    off, scale = rng_[:, 0].astype(np.float64), rng_[:, 1].astype(np.float64)
    for j in (0, 1):
        assert off[j] / step == pytest.approx(round(off[j] / step), abs=1e-3)
        assert scale[j] == pytest.approx(step * 255, rel=1e-6)
        back = off[j] + scale[j] * q[j] / 255.0
        assert np.abs(back - layers[j]).max() <= step / 2 * (1 + 1e-4)
    assert scale[2] == pytest.approx(np.ptp(layers[2]), rel=1e-6)       # 30 / 0.002 levels: its own range


@pytest.mark.parametrize("bits", [8, 16])
def test_quantize_layers_within_half_a_level(bits):
    """Per-layer ranges: offset = min, scale = max − min; every value decodes (the decoders'
    formula, dequantize_layers) within half a level, scale / (2 (2^bits − 1)), the extremes
    exactly to the codes 0 and 2^bits − 1; a constant layer gets scale 0 and decodes exactly.
    Fixed ranges clamp what lies outside them."""
    from compress.quantize import dequantize_layers, quantize_layers
    qmax = (1 << bits) - 1
    x = np.random.default_rng(bits).normal(size=(3, 4000)) * [[1.0], [0.01], [0.0]] + [[0.5], [-2.0], [0.3]]
    q, rng = quantize_layers(x, bits)
    assert q.dtype == (np.uint8 if bits == 8 else np.uint16) and rng.dtype == np.float32
    np.testing.assert_array_equal(rng, np.stack([x.min(1), np.ptp(x, 1)], 1).astype(np.float32))
    assert (q[:2].min(1) == 0).all() and (q[:2].max(1) == qmax).all() and not q[2].any()
    back = dequantize_layers(q, rng, bits).astype(np.float64)
    half = rng[:, 1].astype(np.float64) / (2 * qmax)
    assert (np.abs(back - x).max(1) <= half * (1 + 1e-3) + 1e-6 * np.abs(x).max(1)).all()
    assert np.array_equal(back[2], np.full(4000, np.float32(0.3)))
    fixed = np.array([[0.0, 1.0]] * 3, np.float32)
    qf, _ = quantize_layers(np.array([[-0.5, 0.25, 2.0]] * 3), bits, fixed)
    assert qf[0].tolist() == [0, round(0.25 * qmax), qmax]


def test_quantize_r_per_slice_and_with_a_step():
    """R rows per (component, view) slice: 256 levels over [min, max] (or `levels` + 1 of them,
    codes 0 .. levels), within half a level; with a step, that step where 255 levels of it
    cover the slice, else the slice's own range; a constant slice gets scale 0."""
    from compress.quantize import quantize_r
    from mi_btf.packed import dequantize_r
    r = np.random.default_rng(4).normal(size=(3, 5, 60)) * np.array([1.0, 0.1, 0.0])[:, None, None]
    q, rr = quantize_r(r)
    assert q.dtype == np.uint8 and rr.shape == (3, 5, 2)
    np.testing.assert_array_equal(rr[..., 0], r.min(2).astype(np.float32))
    np.testing.assert_allclose(rr[..., 1], np.ptp(r, 2), rtol=1e-6)
    back = dequantize_r(q.reshape(3, 5, 20, 3), rr).astype(np.float64).reshape(r.shape)
    tol = (np.ptp(r, 2) / 510)[..., None] * 1.01 + 2e-3 * np.abs(r).max()          # + float16 rounding
    assert (np.abs(back - r) <= tol).all()
    q15, rr15 = quantize_r(r, levels=15)                                          # codes 0 .. 15 of span / 15
    assert q15[:2].max() == 15 and q15[:2].min() == 0
    np.testing.assert_allclose(rr15[..., 1], rr[..., 1] * 17, rtol=1e-6)
    back15 = dequantize_r(q15.reshape(3, 5, 20, 3), rr15).astype(np.float64).reshape(r.shape)
    assert (np.abs(back15 - r) <= (np.ptp(r, 2) / 30)[..., None] * 1.01 + 2e-3 * np.abs(r).max()).all()
    qs, rs = quantize_r(r, step=np.array([1e-3, 0.05, 0.1]))
    np.testing.assert_allclose(rs[0, :, 1], np.ptp(r[0], 1), rtol=1e-6)            # 1e-3 · 255 < span
    np.testing.assert_allclose(rs[1, :, 1], 255 * 0.05, rtol=1e-6)                 # the step, 255 of it
    assert not rs[2, :, 1].any() and not qs[2].any()                               # a constant slice


def test_split_seed_moves_sigma_into_r():
    """The seed's split: L = [m | U] with unit columns, R = [1; ΣVᵀ]; the product is kept."""
    from compress.quantize import split_seed
    rng = np.random.default_rng(5)
    us, vt = rng.normal(size=(50, 4)) * [3.0, 1.0, 0.2, 0.0], rng.normal(size=(4, 30))
    u, svt = split_seed(None, us, vt)
    np.testing.assert_allclose(np.linalg.norm(u[:, :3], axis=0), 1.0)
    assert not u[:, 3].any() and not svt[3].any()
    np.testing.assert_allclose(u @ svt, us @ vt, atol=1e-12)


def test_cli_refuses_targets_it_cannot_honour(tmp_path, noisy_raw, capsys):
    from mi_btf.cli import main
    with pytest.raises(SystemExit) as e:
        main(["compress", str(noisy_raw), "-o", str(tmp_path / "a.btfz"), "--bytes", "5000", "--psnr", "30"])
    assert e.value.code == 2 and "not allowed with argument" in capsys.readouterr().err
    assert main(["compress", str(noisy_raw), "-o", str(tmp_path / "b.btfz"), "--bytes", "50000",
                 "--format-version", "1", "-q"]) == 2
    assert "write version-2 files" in capsys.readouterr().err
    assert not (tmp_path / "b.btfz").exists()


@pytest.fixture(scope="module")
def small_noisy_raw(tmp_path_factory, ubo):
    """As :func:`noisy_raw`, 4² texels: the rate control's choices in a few seconds."""
    return _noisy(tmp_path_factory.mktemp("rate") / "small.raw", ubo, 4, 4, 12)


def test_cli_notes_a_target_the_component_cap_keeps_it_from(tmp_path, small_noisy_raw, capsys):
    """compress --bytes N with more bytes than -C components fill, and --psnr X beyond their
    reach: one note on stderr each, naming the file, the bytes (or PSNR) the file has, as
    its size and error report give them, and the subsets at the cap; exit status 0. A target
    that is met gets none, a byte target also where subsets are at the cap; that one is coded
    by the default coder (zopfli) and fits its target."""
    from mi_btf.cli import main
    big, far = tmp_path / "big.btfz", tmp_path / "far.btfz"
    assert main(["compress", str(small_noisy_raw), "-o", str(big), "--bytes", "50000000", "-C", "4", "-q",
                 "--deflate", "fast"]) == 0
    subsets = packed.read_packed(big).meta["subsets"]
    assert capsys.readouterr().err == (
        f"mi-btf: note: {big}: --bytes 50000000: {big.stat().st_size} bytes used, {subsets} of {subsets} "
        "subsets hold all 4 components -C allows; a higher -C lets the rate control use more\n")
    assert main(["compress", str(small_noisy_raw), "-o", str(far), "--psnr", "150", "-C", "4", "-q",
                 "--deflate", "fast"]) == 0
    psnr = packed.read_packed(far).meta["error_report"]["psnr_db"]
    assert psnr < 150
    assert capsys.readouterr().err == (
        f"mi-btf: note: {far}: --psnr 150 not reached: {psnr:.2f} dB; {subsets} of {subsets} subsets hold "
        "all 4 components -C allows; a higher -C lets the rate control use more\n")
    size = big.stat().st_size
    for flags in (["--bytes", str(size // 2)], ["--psnr", f"{psnr - 3:.1f}", "--deflate", "fast"]):
        assert main(["compress", str(small_noisy_raw), "-o", str(tmp_path / "ok.btfz"), *flags, "-C", "4",
                     "-q"]) == 0
        assert capsys.readouterr().err == "", flags
        if flags[0] == "--bytes":
            ok = packed.read_packed(tmp_path / "ok.btfz").meta
            assert 4 in ok["encoder"]["rate"]["subset_components"]
            assert 0.99 * (size // 2) <= (tmp_path / "ok.btfz").stat().st_size <= size // 2


def test_options_a_packed_file_cannot_hold_are_refused(low_rank_raw, tmp_path):
    """Bit depths other than 8 / 16, an unknown quantization and a negative component count
    are refused before anything is read, by compress and by the tensors it fills alike."""
    from compress.encoder import Subsets
    for kw, message in (({"bits": 12}, "bits must be 8 or 16, not 12"),
                        ({"quant": "log"}, "quant must be one of ('layer', 'seed'), not 'log'"),
                        ({"components": -1}, "components must be >= 0")):
        with pytest.raises(ValueError, match=exactly(message)):
            compress_file(low_rank_raw, tmp_path / "x.btfz", progress=False, **kw)
        args = {"components": 2, "bits": 8, "quant": "layer", **kw}
        with pytest.raises(ValueError, match=exactly(message)):
            Subsets(args["components"], 3, 4, 4, 9, 9, args["bits"], args["quant"])
    with pytest.raises(ValueError, match="not None"):
        Subsets(2, 3, 4, 4, 9, 9, 8, None)
    assert not (tmp_path / "x.btfz").exists()


def test_targets_that_cannot_be_met_are_refused_word_for_word(low_rank_raw, tmp_path):
    """Both targets at once, a byte target below what the mean layers need, a target for a
    DFMF file (converted from its factors at a fixed C) and more views per subset than the
    input has: each one error, naming the input where there is one; nothing written."""
    from compress.encoder import compress_files
    from mi_btf.formats import write_bonn_btf
    btf = write_bonn_btf(low_rank_raw, tmp_path / "d.btf", components=2, progress=False)
    cases = [
        (lambda: compress_file(low_rank_raw, tmp_path / "x.btfz", target_bytes=10 ** 6, target_psnr=40,
                               progress=False), "give one of --bytes, --psnr and --snr"),
        (lambda: compress_file(low_rank_raw, tmp_path / "x.btfz", target_bytes=100, progress=False),
         "no configuration fits in 100 bytes: the mean layers alone need more"),
        (lambda: compress_files([btf], [tmp_path / "x.btfz"], target_psnr=40, progress=False),
         f"{btf}: --bytes, --psnr and --snr need a raw BTF; a DFMF file converts from its factors at a "
         "fixed --components (or import it with 'mi-btf import' first)"),
        (lambda: compress_files([low_rank_raw], [tmp_path / "x.btfz"], subset_size=82, progress=False),
         f"--subset 82: {low_rank_raw} has only 81 views (use 1..81 or 'all')"),
        (lambda: compress_files([btf], [tmp_path / "x.btfz"], subset_size=90, progress=False),
         f"--subset 90: {btf} has only 81 views (use 1..81 or 'all')"),
    ]
    for kw, message in (({"method": "svd"}, "method must be one of ('randomized', 'exact'), not 'svd'"),
                        ({"version": 3}, "format version must be one of (1, 2), not 3"),
                        ({"version": 1, "target_bytes": 10 ** 5},
                         "--bytes, --psnr and --snr write version-2 files with quant 'layer'"),
                        ({"quant": "seed", "target_snr": 30}, "--bytes, --psnr and --snr write version-2 files with "
                                                              "quant 'layer'")):
        cases.append((lambda kw=kw: compress_file(low_rank_raw, tmp_path / "x.btfz", progress=False, **kw), message))
    for call, message in cases:
        with pytest.raises(ValueError, match=exactly(message)):
            call()
        assert not (tmp_path / "x.btfz").exists()
    meta = compress_files([btf], [tmp_path / "all.btfz"], subset_size="all", components=2, progress=False)[0]
    assert meta["subset_size"] == 81 and packed.read_packed(tmp_path / "all.btfz").L.shape[1] == 1


def test_metadata_records_the_options(low_rank_raw, tmp_path):
    """docs/format.md §3: the metadata holds the sizes and the options the file was made
    with, and the error report's counts and ratios follow from the raw and the file."""
    meta = compress_file(low_rank_raw, tmp_path / "m.btfz", subset_size=7, components=3, bits=16, power_iters=3,
                         oversample=5, seed=11, progress=False)
    raw = rawm.open_raw(low_rank_raw)
    v, lt, h, w = raw.shape
    assert {k: meta[k] for k in ("version", "height", "width", "views", "lights", "components", "subsets",
                                 "subset_size", "bits", "quantization")} == {
        "version": 2, "height": h, "width": w, "views": v, "lights": lt, "components": 3, "subsets": -(-v // 7),
        "subset_size": 7, "bits": 16, "quantization": "layer"}
    assert meta["encoder"] == {"method": "randomized", "power_iters": 3, "oversample": 5, "seed": 11}
    assert meta["source"]["raw"] == low_rank_raw.name
    rep = meta["error_report"]
    assert rep["values"] == v * lt * h * w * 3 and rep["bytes"]["payload"] < (tmp_path / "m.btfz").stat().st_size
    assert rep["ratio_float32"] == pytest.approx(4 * rep["values"] / rep["bytes"]["payload"])
    assert rep["ratio_uint8"] == pytest.approx(rep["values"] / rep["bytes"]["payload"])
    assert rep["bytes"]["tables"] == rep["bytes"]["payload"] - rep["bytes"]["L"] - rep["bytes"]["R"] > 0
    assert packed.read_packed(tmp_path / "m.btfz").meta == meta


def test_entropy_bits_is_shannons():
    """Order-0 entropy in bits per value, against scipy's: a uniform 16-symbol source 4 bits,
    a constant one 0, a skewed one what scipy.stats.entropy says (base 2)."""
    from scipy.stats import entropy
    from compress.rate import entropy_bits
    rng = np.random.default_rng(2)
    q = rng.choice(40, size=(7, 999), p=np.arange(1, 41) / 820.0)
    assert entropy_bits(q) == pytest.approx(entropy(np.bincount(q.ravel()), base=2), rel=1e-12)
    assert entropy_bits(np.arange(16).repeat(3)) == pytest.approx(4.0) and entropy_bits(np.full(9, 3)) == 0.0


def test_r_steps_balance_r_against_l():
    """R step of component j = R_SCALE · Δ / σ_j (the rate model of compress.rate); σ_j = 0 stays finite."""
    from compress.rate import R_SCALE, r_steps
    sigma2 = np.array([0.0, 4.0, 0.25, 1e-310])
    got = r_steps(sigma2, 0.01)
    np.testing.assert_allclose(got[1:3], R_SCALE * 0.01 / np.array([2.0, 0.5]))
    assert np.isfinite(got).all() and got[3] == pytest.approx(R_SCALE * 0.01 / 1e-150)


def test_prefix_errors_equal_brute_force_reconstructions():
    """‖A − L̂[:, :k+1] R[:k+1]‖² for every prefix k, against the reconstructions formed
    explicitly, in both call forms (the block, or its Gram pieces); and the table made from
    them: RMSE, % of the raw RMS, PSNR against the peak, None for an exact prefix."""
    from compress.report import prefix_sq_errors, summarize
    rng = np.random.default_rng(6)
    a, lhat, r = rng.normal(size=(40, 12)), rng.normal(size=(40, 4)), rng.normal(size=(4, 12))
    want = [float(np.sum((a - lhat[:, :k + 1] @ r[:k + 1]) ** 2)) for k in range(4)]
    np.testing.assert_allclose(prefix_sq_errors(a, lhat, r), want, rtol=1e-10)
    np.testing.assert_allclose(prefix_sq_errors(None, None, r, gl=lhat.T @ lhat, x=lhat.T @ a @ r.T,
                                                a2=float(np.sum(a * a))), want, rtol=1e-10)
    exact = prefix_sq_errors(lhat @ r, lhat, r)
    assert exact[-1] == 0.0 and (exact >= 0).all()
    rows = summarize(np.array([want[0], 0.0]), a.size, float(np.sum(a * a)), 3.5)
    rmse = np.sqrt(want[0] / a.size)
    assert rows[0] == pytest.approx({"components": 0, "rmse": rmse,
                                     "rel_rmse_pct": 100 * rmse / np.sqrt(np.mean(a * a)),
                                     "psnr_db": 20 * np.log10(3.5 / rmse)})
    assert rows[1] == {"components": 1, "rmse": 0.0, "rel_rmse_pct": 0.0, "psnr_db": None}


def test_an_in_memory_raw_without_metadata_compresses_to_a_readable_file(low_rank_raw, tmp_path):
    """A RawBTF built from arrays (no btf.json: no sampling names, no source) compresses to a
    file every reader takes: `sampling` and `source` are objects (docs/format.md §3), empty
    but for the raw's missing name."""
    from mi_btf.raw import RawBTF
    src = rawm.open_raw(low_rank_raw)
    raw = RawBTF(np.asarray(src.array()), src.view_dirs, src.light_dirs)
    tensors, meta = compress(raw, subset_size=9, components=2, progress=False)
    packed.write_packed(tmp_path / "m.btfz", tensors, meta)
    p = packed.read_packed(tmp_path / "m.btfz")
    assert p.meta["sampling"] == {} and p.meta["source"] == {"raw": None}
    compress_file(low_rank_raw, tmp_path / "f.btfz", subset_size=9, components=2, progress=False)
    assert np.array_equal(p.layers(), packed.read_packed(tmp_path / "f.btfz").layers())      # the same data


def test_exact_pca_keeps_memory_to_the_block():
    """The exact PCA of a tall block (texels × a subset's columns) holds O(texels · columns):
    never the texels × texels basis a full SVD would make (64² texels: 128 MB; 256²: 32 GB).
    Its factors reproduce the block's best rank-k fit."""
    import tracemalloc
    from compress.pca import pca_exact
    rng = np.random.default_rng(8)
    blocks = [rng.normal(size=(6000, 10)).astype(np.float32) for _ in range(3)]
    tracemalloc.start()
    try:
        m, us, vt = pca_exact(blocks, 4)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 20 * 6000 * 30 * 8, peak                       # a few copies of the block, not 6000² (288 MB)
    a = np.hstack(blocks).astype(np.float64)
    c = a - a.mean(axis=1, keepdims=True)
    u, s, w = np.linalg.svd(c, full_matrices=False)
    np.testing.assert_allclose(m, a.mean(axis=1))
    np.testing.assert_allclose(us @ vt, (u[:, :4] * s[:4]) @ w[:4], atol=1e-9)


def _view_sq_errors(path, raw) -> np.ndarray:
    """(V,) Σ (decode − raw)² per measured view, by the numpy reference decoder."""
    p = packed.read_packed(path)
    return np.array([float(((np.stack([decode.decode_image(p, v, l) for l in range(raw.shape[1])])
                             - raw.view(v)) ** 2).sum()) for v in range(raw.shape[0])])


def test_view_weighting_trades_grazing_views_for_the_rest(noisy_raw, tmp_path):
    """--bytes N --weight views minimises Σ_v cos θ_v · SSE_v (docs/format.md §3.8), --weight
    values Σ_v SSE_v: at equal bytes each file is the better one under its own measure
    (measured by the numpy decoder against the raw): the views file's error is lower near the
    pole and higher on the 75° ring, and its layers use the step Δ / √w_s."""
    from compress.rate import subset_weights
    raw = rawm.open_raw(noisy_raw)
    n, _ = _seed_file(noisy_raw, tmp_path / "seed.btfz")
    # at the seed file's size; at half of it this 16² BTF's few layers make the choice too coarse
    # (measured: the views file then loses its own measure by 6 %, and wins it at a quarter)
    metas = {w: compress_file(noisy_raw, tmp_path / f"{w}.btfz", target_bytes=n, weighting=w, progress=False,
                              **FAST) for w in ("values", "views")}
    for w in metas:
        assert (tmp_path / f"{w}.btfz").stat().st_size <= n and metas[w]["encoder"]["rate"]["weighting"] == w
    cos = raw.view_dirs[:, 2].astype(np.float64)
    err = {w: _view_sq_errors(tmp_path / f"{w}.btfz", raw) for w in metas}
    assert err["values"].sum() < err["views"].sum() and (cos * err["views"]).sum() < (cos * err["values"]).sum()
    grazing, nadir = cos < 0.3, cos > 0.85                      # the 75° ring; the pole and the 15° ring
    assert err["views"][nadir].sum() < 0.9 * err["values"][nadir].sum()
    assert err["views"][grazing].sum() > 1.1 * err["values"][grazing].sum()
    ks = {w: np.array(m["encoder"]["rate"]["subset_components"]) for w, m in metas.items()}
    p = packed.read_packed(tmp_path / "views.btfz")
    groups = [np.flatnonzero(p.view_subset == s) for s in range(p.L.shape[1])]
    ring75 = [s for s, g in enumerate(groups) if cos[g].max() < 0.3]
    pole = [s for s, g in enumerate(groups) if cos[g].min() > 0.85]
    wts = subset_weights("views", raw.view_dirs, groups)
    np.testing.assert_allclose(wts, [cos[g].mean() / cos.mean() for g in groups])
    step = metas["views"]["encoder"]["rate"]["step"]
    for s in (ring75[0], pole[0]):                              # the layers' scales: 255 steps of Δ / √w_s
        sc = p.L_range[: ks["views"][s] + 1, s, 1]
        assert np.any(sc == np.float32(step / np.sqrt(wts[s]) * 255)), (s, sc, step / np.sqrt(wts[s]) * 255)


def test_view_weighting_needs_a_byte_or_snr_target(noisy_raw, tmp_path, capsys):
    """--weight views with neither --bytes nor --snr (here -C 8, which turns the default target
    off), and an unknown weighting: one error each, nothing written."""
    from mi_btf.cli import main
    assert main(["compress", str(noisy_raw), "-o", str(tmp_path / "a.btfz"), "--weight", "views", "-C", "8",
                 "-q"]) == 2
    assert capsys.readouterr().err == "mi-btf: error: --weight views applies to a byte or SNR target (--bytes, --snr)\n"
    for kw, message in (({"weighting": "views", "target_psnr": 30},
                         "--weight views applies to a byte or SNR target (--bytes, --snr)"),
                        ({"weighting": "lights", "target_bytes": 10 ** 5},
                         "weighting must be one of ('values', 'views'), not 'lights'")):
        with pytest.raises(ValueError, match=exactly(message)):
            compress_file(noisy_raw, tmp_path / "a.btfz", progress=False, **kw)
    assert not (tmp_path / "a.btfz").exists()


def test_wavelet_layers_buy_quality_where_the_layers_are_smooth(ubo, tmp_path, monkeypatch):
    """A BTF whose texel factors are smooth images (32², rank 6, 0.3 % noise): at one byte
    target, rate control with wavelet layers (docs/format.md §3.8) stores most layers as
    coefficients and reaches a higher PSNR than with every layer plain, both files within the
    target; the file reads back to the values its error report was measured on."""
    from compress import rate
    rng = np.random.default_rng(5)
    y, x = np.mgrid[0:32, 0:32] / 32
    u = np.stack([1 + 0 * x] + [np.sin(2 * np.pi * (f * x + g * y) + p) for f, g, p in
                                ((1, 0, 0), (0, 1, 1), (1, 1, 2), (2, 1, 0.5), (1, 2, 1.5))]).reshape(6, -1)
    r = rng.random((6, 81, 81, 3)) * np.array([0.3] + [0.05] * 5)[:, None, None, None]
    vals = np.einsum("kx,kvlc->vlxc", u, r).reshape(81, 81, 32, 32, 3) + 0.05
    vals = (vals * (1 + 0.003 * rng.standard_normal(vals.shape))).astype(np.float32)
    path = tmp_path / "smooth.raw"
    rawm.write_raw(path, vals, ubo, ubo)
    target = 150_000
    with_w = compress_file(path, tmp_path / "w.btfz", target_bytes=target, progress=False, **FAST)
    assert sum(1 for lev in with_w["coding"]["wavelet"] if lev) >= len(with_w["coding"]["wavelet"]) // 2
    monkeypatch.setattr(rate, "layer_levels", lambda L: [0] * len(L))
    monkeypatch.setattr(rate, "WAVELET_LEVELS", 0)
    plain = compress_file(path, tmp_path / "p.btfz", target_bytes=target, progress=False, **FAST)
    assert "wavelet" not in plain["coding"]
    for name in ("w", "p"):
        assert (tmp_path / f"{name}.btfz").stat().st_size <= target
    assert with_w["error_report"]["psnr_db"] > plain["error_report"]["psnr_db"] + 0.5, (
        with_w["error_report"]["psnr_db"], plain["error_report"]["psnr_db"])
    p = packed.read_packed(tmp_path / "w.btfz")
    err = sum(float(((np.einsum("khw,klc->lhwc", p.layers().astype(np.float64)[:, int(p.view_subset[v])],
                                np.asarray(p.R, np.float64)[:, v]).reshape(81, 32, 32, 3) - vals[v]) ** 2).sum())
              for v in range(81))
    assert err / vals.size == pytest.approx(with_w["error_report"]["rmse"] ** 2, rel=1e-3)


def test_default_cap_grows_while_the_target_needs_more(tmp_path, ubo, finished_bars):
    """compress --bytes N without -C: where the plan at the default cap (48) falls short of N
    with subsets holding all 48 components, those subsets' PCA is computed again with the cap
    doubled (docs/format.md §3.8), up to their rank (an 8² texel subset: 64). Against the same
    target with -C 48: more of the bytes used and a higher PSNR, both measured (the file's size,
    the numpy decoder against the raw); the bar counts the second PCA's reads and ends full."""
    from compress.encoder import RATE_COMPONENTS, passes, reads_of
    raw_path = _noisy(tmp_path / "n8.raw", ubo, 8, 5, 13)
    raw = rawm.open_raw(raw_path)
    target = 4_000_000
    capped, grown = tmp_path / "capped.btfz", tmp_path / "grown.btfz"
    opts = dict(target_bytes=target, subset_size=9, **FAST)
    m48 = compress_file(raw_path, capped, components=RATE_COMPONENTS, progress=False, **opts)
    mg = compress_file(raw_path, grown, progress=True, **opts)
    r48, rg = m48["encoder"]["rate"], mg["encoder"]["rate"]
    assert r48["cap"] == RATE_COMPONENTS and set(r48["subset_components"]) == {RATE_COMPONENTS}
    assert rg["cap"] == 2 * RATE_COMPONENTS and set(rg["subset_components"]) == {64}     # rank: 8² texels
    assert capped.stat().st_size * 1.2 < grown.stat().st_size <= target

    def measured_psnr(path):
        sse = _view_sq_errors(path, raw).sum()
        return 20 * np.log10(float(raw.array().max()) / np.sqrt(sse / raw.array().size))
    db48, dbg = measured_psnr(capped), measured_psnr(grown)
    assert dbg > db48 + 6.0, (dbg, db48)
    assert mg["error_report"]["psnr_db"] == pytest.approx(dbg, abs=0.01)
    bars = [b for b in finished_bars if b[0] == "compress"]
    n = reads_of(raw) + 81 * passes("randomized", 2)                  # every subset again
    assert bars == [("compress", n, n)], finished_bars


def _weighted_snr(path, raw_path, clean=None) -> float:
    """10 log10(Σ w x² / Σ w (decode − x)²) over every value of the file at `path` against
    the raw at `raw_path` (or, for the error, against the values `clean`), each view weighted
    by its subset's mean cos θ_view over the mean over all views (docs/format.md §3.8): numpy,
    the reference decoder's formula Σ_k L̂_k R_k."""
    p = packed.read_packed(path)
    raw = rawm.open_raw(raw_path)
    lay, r = p.layers().astype(np.float64), np.asarray(p.R, np.float64)
    cz = np.asarray(p.view_dirs, np.float64)[:, 2]
    sub = np.asarray(p.view_subset)
    w = np.array([cz[sub == sub[v]].mean() for v in range(len(cz))]) / cz.mean()
    sig = err = 0.0
    for v in range(len(cz)):
        x = raw.view(v).astype(np.float64)
        dec = np.einsum("khw,klc->lhwc", lay[:, sub[v]], r[:, v])
        sig += w[v] * float((x ** 2).sum())
        err += w[v] * float(((dec - (x if clean is None else clean[v])) ** 2).sum())
    return 10 * np.log10(sig / err)


def test_snr_target_is_reached_and_recorded(noisy_raw, tmp_path):
    """--snr X (views weighted by default in the CLI, here asked for): the file's SNR, measured
    by an independent numpy decode against the raw, reaches X within 0.05 dB and equals the
    recorded ``encoder.rate.snr_db``; a file 20 % smaller falls short of X. A raw without a
    noise field counts all of its error (``noise`` 0)."""
    meta = compress_file(noisy_raw, tmp_path / "s.btfz", target_snr=30.0, weighting="views", progress=False, **FAST)
    rate = meta["encoder"]["rate"]
    got = _weighted_snr(tmp_path / "s.btfz", noisy_raw)
    assert got >= 30.0 - 0.05 and rate["snr_db"] == pytest.approx(got, abs=1e-6)
    assert rate["target_snr"] == 30.0 and rate["noise"] == 0.0 and rate["weighting"] == "views"
    assert rate["target_bytes"] is None and rate["target_psnr"] is None
    size = (tmp_path / "s.btfz").stat().st_size
    compress_file(noisy_raw, tmp_path / "b.btfz", target_bytes=int(0.8 * size), weighting="views", progress=False,
                  **FAST)
    assert _weighted_snr(tmp_path / "b.btfz", noisy_raw) < 30.0


def test_snr_target_leaves_the_raws_own_noise_out(tmp_path):
    """A low-rank BTF plus Gaussian noise of known σ (`mi-btf generate`, whose btf.json records
    the noise energy σ² per value): under --snr X the file keeps the rank's components, not the
    noise, and its SNR against the noise-free values (an independent reference: the same BTF
    generated with σ = 0) reaches X within 0.3 dB; the same raw without its noise field
    falls short of X at the component cap, because no file reproduces the noise."""
    import json
    import shutil
    from mi_btf.synth.lowrank import lowrank_raw
    noisy, clean = tmp_path / "n.raw", tmp_path / "c.raw"
    lowrank_raw(noisy, res=16, rank=3, noise=0.02, seed=5, progress=False)
    lowrank_raw(clean, res=16, rank=3, noise=0.0, seed=5, progress=False)
    raw = rawm.open_raw(noisy)
    assert raw.noise == pytest.approx(np.full(81, 0.02 ** 2 * 81 * 16 * 16 * 3), rel=1e-12)
    clean_values = rawm.open_raw(clean).array().astype(np.float64)
    target = 28.0
    meta = compress_file(noisy, tmp_path / "n.btfz", target_snr=target, weighting="views", progress=False, **FAST)
    ks = meta["encoder"]["rate"]["subset_components"]
    assert max(ks) <= 4, ks                            # the mean and 3 components carry the rank-3 field
    assert _weighted_snr(tmp_path / "n.btfz", noisy, clean_values) >= target - 0.3
    blind = tmp_path / "blind.raw"
    shutil.copytree(noisy, blind)
    doc = json.loads((blind / "btf.json").read_text())
    del doc["noise"]
    (blind / "btf.json").write_text(json.dumps(doc))
    meta = compress_file(blind, tmp_path / "b.btfz", target_snr=target, weighting="views", components=8,
                         progress=False, **FAST)
    assert meta["encoder"]["rate"]["snr_db"] < target and min(meta["encoder"]["rate"]["subset_components"]) == 8


def test_snr_of_counts_the_error_against_the_noise_free_values():
    """rate.snr_of = 10 log10((S − N) / (SSE − N + 2F)) (docs/format.md §3.8), ∞ within the
    noise; rate.fitted_noise F = Σ_s N_s (n + k_s (n + m_s − k_s)) / (n m_s), and the
    per-component penalties rate control ranks components by add up to 2 (F(k) − F(0))."""
    from compress.rate import fitted_noise, noise_penalties, snr_of
    assert snr_of(1.5, 101.0, 1.0, 0.25) == pytest.approx(20.0)
    assert snr_of(1.0, 100.0) == pytest.approx(20.0)
    assert snr_of(1.0, 100.0, 1.0) == np.inf
    assert fitted_noise([1.0, 2.0], 4, [6, 6], [0, 2]) == pytest.approx(4 / 24 + 2 * (4 + 2 * 8) / 24)
    assert fitted_noise([0.0, 0.0], 4, [6, 6], [3, 2]) == 0.0
    pens = noise_penalties([1.0, 2.0], 4, [6, 9], [5, 7])
    for nz, m, pen in zip([1.0, 2.0], [6, 9], pens):
        for k in range(len(pen)):
            want = 2 * (fitted_noise([nz], 4, [m], [k]) - fitted_noise([nz], 4, [m], [0]))
            assert pen[:k + 1].sum() == pytest.approx(want)


def test_cli_default_is_the_snr_target(cloth_raw, low_rank_raw, tmp_path, capsys):
    """mi-btf compress with none of -C, --bytes, --psnr and --snr: rate control for
    --snr DEFAULT_SNR with views weighted, the raw's recorded noise left out (the synthesised
    cloth records it); what it reached is printed, with a note where it falls short. -C N,
    --format-version 1 and a DFMF input keep the fixed configuration (C = 8 by default)."""
    from compress.rate import DEFAULT_SNR
    from mi_btf.cli import main
    from mi_btf.formats import write_bonn_btf
    assert main(["compress", str(cloth_raw), "-o", str(tmp_path / "d.btfz"), "-q"]) == 0
    out = capsys.readouterr()
    p = packed.read_packed(tmp_path / "d.btfz")
    rate = p.meta["encoder"]["rate"]
    assert rate["target_snr"] == DEFAULT_SNR and rate["weighting"] == "views"
    assert rate["noise"] == pytest.approx(rawm.open_raw(cloth_raw).noise @ _view_weights(p), rel=1e-9)
    assert rate["snr_db"] == pytest.approx(_weighted_snr_less_noise(tmp_path / "d.btfz", cloth_raw, p), abs=1e-6)
    assert f"SNR {rate['snr_db']:.2f} dB (target {DEFAULT_SNR:g} dB, --weight views, the raw's noise not counted)" \
        in out.out
    assert (f"--snr {DEFAULT_SNR:g} not reached: {rate['snr_db']:.2f} dB" in out.err) == (rate["snr_db"] < DEFAULT_SNR)
    for flags in (["-C", "8"], ["--format-version", "1"]):
        assert main(["compress", str(cloth_raw), "-o", str(tmp_path / "f.btfz"), "-q", *flags]) == 0
        meta = packed.read_packed(tmp_path / "f.btfz").meta
        assert meta["components"] == 8 and "rate" not in meta["encoder"]
    btf = write_bonn_btf(low_rank_raw, tmp_path / "l.btf", components=2, progress=False)
    assert main(["compress", str(btf), "-o", str(tmp_path / "b.btfz"), "-q"]) == 0
    meta = packed.read_packed(tmp_path / "b.btfz").meta
    assert meta["components"] == 8 and "rate" not in meta["encoder"]


def _view_weights(p) -> np.ndarray:
    """(V,) each view's weight under --weight views: its subset's mean cos θ_view over the
    mean over all views."""
    cz = np.asarray(p.view_dirs, np.float64)[:, 2]
    sub = np.asarray(p.view_subset)
    return np.array([cz[sub == sub[v]].mean() for v in range(len(cz))]) / cz.mean()


def _weighted_snr_less_noise(path, raw_path, p) -> float:
    """docs/format.md §3.8's SNR of a file against a raw with recorded noise, from an
    independent numpy decode: 10 log10((S − N) / (SSE − N + 2F))."""
    raw = rawm.open_raw(raw_path)
    w = _view_weights(p)
    lay, r = p.layers().astype(np.float64), np.asarray(p.R, np.float64)
    sub = np.asarray(p.view_subset)
    sig = err = 0.0
    for v in range(len(w)):
        x = raw.view(v).astype(np.float64)
        dec = np.einsum("khw,klc->lhwc", lay[:, sub[v]], r[:, v])
        sig += w[v] * float((x ** 2).sum())
        err += w[v] * float(((dec - x) ** 2).sum())
    n, ks = p.meta["height"] * p.meta["width"], p.meta["encoder"]["rate"]["subset_components"]
    fitted = 0.0
    for s, k in enumerate(ks):
        views = np.flatnonzero(sub == s)
        m = len(views) * p.meta["lights"] * 3
        fitted += (w[views] * raw.noise[views]).sum() * (n + k * (n + m - k)) / (n * m)
    nz = float(raw.noise @ w)
    return 10 * np.log10((sig - nz) / (err - nz + 2 * fitted))


def test_row_stats_count_and_sort_agree(monkeypatch):
    """The table of counts (narrow value ranges) and the sorted runs (wide ones) give the same
    entropy and distinct values per row, for negative, narrow, wide and constant rows; and
    each equals Shannon's entropy of the row's histogram."""
    from scipy.stats import entropy
    from compress import rate
    rng = np.random.default_rng(4)
    for shape, lo, hi in [((27, 4096), 0, 256), ((5, 999), -300, 70000), ((3, 7), 0, 3), ((2, 500), 5, 6),
                          ((4, 64), -(1 << 40), 1 << 40)]:
        q = rng.integers(lo, hi, shape)
        counted = rate._row_stats(q)
        with monkeypatch.context() as m:
            m.setattr(rate, "COUNT_BINS", 0)
            sorted_ = rate._row_stats(q)
        assert np.allclose(counted[0], sorted_[0], rtol=1e-12, atol=1e-12)
        assert np.array_equal(counted[1], sorted_[1])
        for row, h, d in zip(q, *counted):
            _, n = np.unique(row, return_counts=True)
            assert h == pytest.approx(entropy(n, base=2), abs=1e-12) and d == len(n)
