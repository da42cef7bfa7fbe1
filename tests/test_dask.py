"""The compressor on Dask (compress.passes): a dask.distributed cluster of 2 worker processes
writes the same bytes as the local scheduler, batch conversion equals one file at a time, and
the passes agree with the serial driver."""
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from compress import compress_file
from compress.dfmf import compress_dfmf_file
from compress.encoder import compress, compress_files, reads_of
from mi_btf import raw as rawm
from mi_btf.formats import write_bonn_btf, write_ubo2003
from mi_btf.packed import read_packed

distributed = pytest.importorskip("distributed")


@pytest.fixture(scope="module")
def cluster():
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None, silence_logs=40) as c:
        yield c


@pytest.fixture(scope="module")
def inputs(tmp_path_factory, cloth_raw):
    """A raw folder, a DFMF file and a UBO2003 zip of the cloth sample."""
    root = tmp_path_factory.mktemp("batch")
    btf = write_bonn_btf(cloth_raw, root / "dfmf.btf", components=12, scalar_size=4, progress=False)
    z = write_ubo2003(cloth_raw, root / "jpegs.zip", progress=False)
    return [cloth_raw, btf, z]


#: What the schedulers are compared on is the passes, not the deflate coder: the fast one
#: (tests/test_packed.py compares the two).
FAST = {"deflate": "fast"}


def _psnr(path):
    return read_packed(path).meta["error_report"]["psnr_db"]


def test_cluster_writes_the_same_bytes_as_the_local_scheduler(tmp_path, cluster, cloth_raw):
    for method in ("randomized", "exact"):
        local, dist = tmp_path / f"local-{method}.btfz", tmp_path / f"dist-{method}.btfz"
        compress_file(cloth_raw, local, subset_size=3, components=8, method=method, progress=False, **FAST)
        compress_file(cloth_raw, dist, scheduler=cluster.scheduler_address, subset_size=3, components=8,
                      method=method, progress=False, **FAST)
        assert dist.read_bytes() == local.read_bytes(), method
        assert abs(_psnr(dist) - _psnr(local)) < 0.01


def test_batch_on_a_cluster_equals_one_file_at_a_time(tmp_path, cluster, inputs):
    raw, btf, z = inputs
    one = tmp_path / "one"
    one.mkdir()
    compress_file(raw, one / "raw.btfz", components=6, progress=False, **FAST)
    compress_dfmf_file(btf, one / "dfmf.btfz", components=6, progress=False, **FAST)
    from mi_btf.formats import read_ubo2003
    compress_file(read_ubo2003(z, tmp_path / "raw", progress=False), one / "zip.btfz", components=6,
                  progress=False, **FAST)
    outs = [tmp_path / "local" / n for n in ("raw.btfz", "dfmf.btfz", "zip.btfz")]
    compress_files(inputs, outs, components=6, progress=False, **FAST)
    assert outs[0].read_bytes() == (one / "raw.btfz").read_bytes()
    assert outs[1].read_bytes() == (one / "dfmf.btfz").read_bytes()
    a, b = read_packed(outs[2]), read_packed(one / "zip.btfz")          # same data; the source name differs
    for k in ("L", "L_range", "R"):
        assert np.array_equal(np.asarray(getattr(a, k)), np.asarray(getattr(b, k))), k
    assert [p.name for p in (tmp_path / "local").iterdir()] and not any(
        p.name.startswith(".") for p in (tmp_path / "local").iterdir())      # the zip's import is gone
    dist = [tmp_path / "dist" / p.name for p in outs]
    compress_files(inputs, dist, scheduler=cluster.scheduler_address, components=6, progress=False, **FAST)
    for o, d in zip(outs, dist):
        assert d.read_bytes() == o.read_bytes(), d.name


def test_cli_batch_on_a_cluster(tmp_path, cluster, inputs, capsys):
    from mi_btf.cli import main
    out = tmp_path / "out"
    assert main(["compress", *map(str, inputs), "-o", str(out), "-C", "4", "-q", "--deflate", "fast",
                 "--scheduler", cluster.scheduler_address]) == 0
    text = capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == ["cloth16.btfz", "dfmf.btfz", "jpegs.btfz"]
    for p in out.iterdir():
        assert f"wrote {p} " in text
        assert read_packed(p).meta["components"] == 4
    assert "3 file(s) in" in text and cluster.scheduler_address in text


@pytest.mark.parametrize("argv,message", [
    (["--scheduler", "tcp://127.0.0.1:9"], "--scheduler tcp://127.0.0.1:9: no Dask scheduler answers there"),
    (["-o", "{dup}"], "would write the same"),
])
def test_cli_batch_errors(tmp_path, inputs, capsys, argv, message):
    from mi_btf.cli import main
    srcs = [str(inputs[0])] * (2 if "{dup}" in argv else 1)
    argv = [a.replace("{dup}", str(tmp_path / "o")) for a in argv]
    if "-o" not in argv:
        argv += ["-o", str(tmp_path / "x.btfz")]
    assert main(["compress", *srcs, "-q", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and "Traceback" not in err[0], err


def test_progress_counts_every_view_read(cloth_raw, monkeypatch):
    """The bar's ticks on the local scheduler are the reads of compress_job: V per pass."""
    from compress import passes
    ticks = []
    monkeypatch.setattr(passes.Progress, "tick", lambda self, n: ticks.append(n))
    raw = rawm.open_raw(cloth_raw)
    for method, iters in (("randomized", 2), ("randomized", 0), ("exact", 2)):
        ticks.clear()
        compress(raw, subset_size=9, components=4, method=method, power_iters=iters, progress=True)
        assert sum(ticks) == reads_of(raw, method, iters) == 81 * (1 + (1 if method == "exact" else iters + 2))


def test_views_in_flight_follow_the_schedulers_threads(monkeypatch):
    """wave_views: 4 views per thread of the active scheduler (a cluster's, else this
    machine's), at least 16."""
    from compress import passes

    class Cluster:
        def nthreads(self):
            return {"tcp://a": 8, "tcp://b": 12}
    monkeypatch.setattr(passes.os, "cpu_count", lambda: 6)
    monkeypatch.setattr(passes, "_client", lambda: Cluster())
    assert passes.wave_views() == 80
    monkeypatch.setattr(passes, "_client", lambda: None)
    assert passes.wave_views() == 24
    monkeypatch.setattr(passes.os, "cpu_count", lambda: 2)
    assert passes.wave_views() == 16


def test_dask_passes_agree_with_the_serial_driver(cloth_raw):
    """randomized_job on Dask (tree reduction) and in process (running sums): the same PCA
    up to float rounding."""
    from compress.passes import ViewReader, run, run_serial
    from compress.pca import randomized_job
    raw = rawm.open_raw(cloth_raw)
    views = list(range(10, 19))
    a = run(randomized_job(ViewReader(raw), views, 256, 243, 6, seed=3))
    b = run_serial(randomized_job(ViewReader(raw), views, 256, 243, 6, seed=3))
    for x, y in zip(a, b):
        assert np.allclose(x, y, rtol=1e-5, atol=1e-7 * np.abs(y).max())
    recon = a[0][:, None] + a[1] @ a[2]
    block = np.hstack([raw.view_block(v) for v in views])
    exact = np.linalg.svd(block - block.mean(1, keepdims=True), compute_uv=False)
    err = np.linalg.norm(block - recon) / np.linalg.norm(block - block.mean(1, keepdims=True))
    assert err < 1.02 * np.sqrt(np.sum(exact[6:] ** 2) / np.sum(exact ** 2))   # near the optimal rank-6 error


@given(st.lists(st.integers(1, 40), max_size=30), st.integers(1, 60))
def test_waves_are_greedy_consecutive_groups_within_the_limit(sizes, limit):
    """waves(sizes, limit) cuts 0 .. n−1 into consecutive groups, each summing to at most
    `limit` unless it is a single item, each as long as it can be (the next item would not fit)."""
    from compress.passes import waves
    groups = waves(sizes, limit)
    assert [i for g in groups for i in g] == list(range(len(sizes))) and all(groups)
    for a, g in enumerate(groups):
        total = sum(sizes[i] for i in g)
        assert total <= limit or len(g) == 1
        if a + 1 < len(groups):
            assert total + sizes[groups[a + 1][0]] > limit


def test_lockstep_runs_jobs_side_by_side_and_closes_them():
    """lockstep yields every job's passes of a round together, in job order, hands each job
    its own results and returns their values in order; on a failure every job is closed."""
    from compress.passes import lockstep
    closed = []

    def job(name, rounds):
        try:
            total = 0
            for r in range(rounds):
                got = yield [f"{name}{r}a", f"{name}{r}b"]
                assert got == [f"{name}{r}a!", f"{name}{r}b!"]
                total += 1
            return (name, total)
        finally:
            closed.append(name)

    lk = lockstep([job("x", 2), job("y", 1), job("z", 0)])
    assert next(lk) == ["x0a", "x0b", "y0a", "y0b"]
    assert lk.send(["x0a!", "x0b!", "y0a!", "y0b!"]) == ["x1a", "x1b"]
    with pytest.raises(StopIteration) as e:
        lk.send(["x1a!", "x1b!"])
    assert e.value.value == [("x", 2), ("y", 1), ("z", 0)]
    closed.clear()
    lk = lockstep([job("p", 3), job("q", 3)])
    next(lk)
    with pytest.raises(ValueError):
        lk.throw(ValueError("a worker died"))
    assert sorted(closed) == ["p", "q"]


def test_a_cluster_feeds_the_progress_bar(tmp_path, cluster, cloth_raw, finished_bars):
    """On a cluster the workers report each view read (events on the progress topic) and the
    client's bar counts them: it ends with every read counted."""
    compress_file(cloth_raw, tmp_path / "c.btfz", scheduler=cluster.scheduler_address, subset_size=9, components=4,
                  progress=True)
    bars = [b for b in finished_bars if b[0] == "compress"]
    assert len(bars) == 1 and bars[0][1] == bars[0][2] == reads_of(rawm.open_raw(cloth_raw)), finished_bars
