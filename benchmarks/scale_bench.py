"""Scale: BTFs of UBO2003 and UBO2014 size, larger than memory, on one machine and on Dask workers.

Cases (each step in a fresh interpreter, so its memory is its own):

- ``ubo2003``: 81 × 81 directions, 256² texels (5.2 GB float32), written by ``mi-btf generate``
  (rank 8 plus noise σ = 0.01, a Zarr store) and compressed with all views in one PCA at
  C = 32, ``--repeats`` times: median and range.
- ``workers``: the same file and options on a dask.distributed cluster on loopback
  (``dask scheduler`` + ``dask worker --nthreads 1``) with 1 and 2 worker processes; the
  per-task compute times from the scheduler's task stream give the cost per view read, and
  with it the time on N workers estimated on paper.
- ``ubo2014``: 151 × 151 directions, 400² texels (43.8 GB, twice this machine's memory),
  generated the same way and compressed all-view at C = 32, once.
- ``dfmf``: a UBO2014-size DFMF file (a known rank-4 factorisation per channel) converted
  straight from its factors (``mi-btf compress FILE.btf``) against ``mi-btf import`` into a
  Zarr store followed by ``mi-btf compress`` of it, both with subsets of 3 views at C = 12.

Reported: wall time, peak anonymous and peak file-mapped resident memory (sampled every
50 ms; a memory-mapped raw counts in RSS but is reclaimable) and VmHWM, PSNR and RMSE
against the raw, and for generated files the RMSE the noise alone predicts,
σ·sqrt(1 − (C+1)/texels). Needs about 50 GB free under --dir.

Usage: python benchmarks/scale_bench.py [--cases ubo2003,workers,ubo2014,dfmf] [--repeats 3]
       [--dir DIR] [--update-readme]
"""
import argparse
import json
import math
import os
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, parse_args, run_measured, save, table  # noqa: E402

RANK, NOISE, C_ALL = 8, 0.01, 32

GEN = """
import json, time
from mi_btf.synth.lowrank import lowrank_raw
t = time.perf_counter()
lowrank_raw({path!r}, {sampling!r}, {res}, {rank}, {noise}, progress=False)
print(json.dumps({{"wall_s": time.perf_counter() - t, "peak_rss_mb": _peak(), **_maxmem}}))
"""

#: a raw folder (compress.compress_file) or a DFMF file (compress.dfmf.compress_dfmf_file) to a packed file
COMPRESS = """
import json, time
from {module} import {fn} as convert
t = time.perf_counter()
meta = convert({src!r}, {out!r}, subset_size={subset}, components={c}, progress=False)
rep = meta["error_report"]
print(json.dumps({{"wall_s": time.perf_counter() - t, "peak_rss_mb": _peak(), **_maxmem,
                   "rmse": rep["rmse"], "psnr_db": rep["psnr_db"], "rel_rmse_pct": rep["rel_rmse_pct"]}}))
"""

ON_CLUSTER = """
import json, time
from distributed import Client, get_task_stream
from compress import compress_file
with Client({addr!r}) as client:
    with get_task_stream(client) as ts:
        t = time.perf_counter()
        meta = compress_file({src!r}, {out!r}, subset_size={subset}, components={c}, progress=False)
        wall = time.perf_counter() - t
    reads = [sum(s["stop"] - s["start"] for s in d["startstops"] if s["action"] == "compute")
             for d in ts.data if str(d["key"]).startswith("mi-btf-read")]
print(json.dumps({{"wall_s": wall, "client_peak_rss_mb": _peak(), "reads": len(reads), "read_compute_s": sum(reads),
                   "psnr_db": meta["error_report"]["psnr_db"], "rmse": meta["error_report"]["rmse"]}}))
"""

IMPORT = """
import json, time
from mi_btf.formats import import_btf
t = time.perf_counter()
import_btf({src!r}, {out!r}, progress=False)
print(json.dumps({{"wall_s": time.perf_counter() - t, "peak_rss_mb": _peak(), **_maxmem}}))
"""

def log(*a):
    print(*a, file=sys.stderr, flush=True)


def gb(n_dirs: int, res: int) -> float:
    return n_dirs * n_dirs * res * res * 12 / 1e9


def expected_rmse(res: int, c: int) -> float:
    return NOISE * math.sqrt(1 - (c + 1) / (res * res))


def spread(runs: list[dict], key: str) -> dict:
    xs = [r[key] for r in runs]
    return {key: statistics.median(xs), f"{key}_min": min(xs), f"{key}_max": max(xs)}


def generated(tmp: Path, name: str, sampling: str, res: int) -> tuple[Path, dict]:
    path = tmp / f"{name}.raw"
    r = run_measured(GEN.format(path=str(path), sampling=sampling, res=res, rank=RANK, noise=NOISE), sample=True)
    log(f"  generate {name}: {r}")
    return path, r


def case_store(tmp: Path, name: str, sampling: str, res: int, repeats: int, keep: bool = False) -> list[dict]:
    n = 81 if sampling == "ubo2003" else 151
    raw, g = generated(tmp, name, sampling, res)
    runs = []
    for i in range(repeats):
        r = run_measured(COMPRESS.format(module="compress", fn="compress_file", src=str(raw),
                                         out=str(tmp / f"{name}.btfz"), subset=n, c=C_ALL),
                         sample=True)
        log(f"  compress {name} #{i}: {r}")
        runs.append(r)
    row = {"case": f"{name} store, all views, C = {C_ALL}", "directions": f"{n} x {n}", "texels": f"{res}²",
           "raw_gb": gb(n, res), "generate_s": g["wall_s"], "write_gbps": gb(n, res) / g["wall_s"],
           "repeats": repeats, **spread(runs, "wall_s"),
           "anon_mb": max(r["anon_mb"] for r in runs), "mapped_mb": max(r["mapped_mb"] for r in runs),
           "peak_rss_mb": max(r["peak_rss_mb"] for r in runs), "psnr_db": runs[0]["psnr_db"],
           "rmse": runs[0]["rmse"], "noise_rmse": expected_rmse(res, C_ALL),
           "packed_mb": (tmp / f"{name}.btfz").stat().st_size / 1e6}
    if not keep:
        shutil.rmtree(raw)
    return [row], raw


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _proc_mem(pid: int) -> dict:
    out = {}
    try:
        for line in open(f"/proc/{pid}/status"):
            if line.startswith(("RssAnon:", "RssFile:")):
                out[line.split(":")[0]] = int(line.split()[1]) / 1024
    except OSError:
        pass
    return out


def case_workers(tmp: Path, raw: Path, res: int, base_s: float) -> list[dict]:
    """The ubo2003 compression on 1 and 2 loopback workers; worker memory sampled from here."""
    import psutil
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    dask_cli = str(Path(sys.executable).parent / "dask")
    rows = []
    for n in (1, 2):
        port = _free_port()
        addr = f"tcp://127.0.0.1:{port}"
        sched = subprocess.Popen([dask_cli, "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                  "--no-dashboard"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        work = subprocess.Popen([dask_cli, "worker", addr, "--nworkers", str(n), "--nthreads", "1",
                                 "--no-dashboard", "--memory-limit", "0"], env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        peak, stop = {"anon": 0.0, "mapped": 0.0}, threading.Event()

        def sample():
            while not stop.is_set():
                try:
                    kids = psutil.Process(work.pid).children(recursive=True)
                except psutil.Error:
                    kids = []
                for k in kids:
                    m = _proc_mem(k.pid)
                    peak["anon"] = max(peak["anon"], m.get("RssAnon", 0))
                    peak["mapped"] = max(peak["mapped"], m.get("RssFile", 0))
                time.sleep(0.05)
        th = threading.Thread(target=sample, daemon=True)
        try:
            from distributed import Client
            with Client(addr, timeout="60s") as c:
                c.wait_for_workers(n, timeout=120)
            th.start()
            r = run_measured(ON_CLUSTER.format(addr=addr, src=str(raw), out=str(tmp / f"w{n}.btfz"), subset=81,
                                               c=C_ALL))
        finally:
            stop.set()
            work.terminate()
            sched.terminate()
            work.wait(30)
            sched.wait(30)
        per_read = r["read_compute_s"] / r["reads"]
        fixed = max(r["wall_s"] - r["read_compute_s"] / n, 0.0)
        log(f"  {n} worker(s): {r}, worker peak anon {peak['anon']:.0f} MB")
        rows.append({"workers": n, "wall_s": r["wall_s"], "reads": r["reads"], "per_read_s": per_read,
                     "fixed_s": fixed, "worker_anon_mb": peak["anon"], "worker_mapped_mb": peak["mapped"],
                     "psnr_db": r["psnr_db"], "rmse": r["rmse"], "local_s": base_s})
    # On paper: T(N) = fixed + reads · per_read / N, from the 2-worker run's split (its fixed part holds
    # the client's QR / SVD steps between passes and the scheduling), while the shared disk allows it.
    two = rows[-1]
    for n in (4, 8, 16):
        rows.append({"workers": n, "estimate": "on paper",
                     "wall_s": two["fixed_s"] + two["reads"] * two["per_read_s"] / n})
    return rows


def dfmf_file(path: Path, rank: int = 4, seed: int = 0) -> Path:
    """A UBO2014-size DFMF file of rank `rank` per channel (random positive factors)."""
    import numpy as np
    from mi_btf import sampling
    from mi_btf.formats.bonn_btf import write_dfmf
    d = sampling.directions("ubo2014")
    rng = np.random.default_rng(seed)

    def channels():
        for _ in range(3):
            u = rng.random((len(d) * len(d), rank)).astype(np.float32) / rank
            sv = rng.random((400 * 400, rank)).astype(np.float32)
            yield u, np.ones(rank, np.float32), sv
    return write_dfmf(path, d, d, 400, 400, channels(), scalar_size=4)


def case_dfmf(tmp: Path) -> list[dict]:
    btf = dfmf_file(tmp / "ubo2014.btf")
    direct = run_measured(COMPRESS.format(module="compress.dfmf", fn="compress_dfmf_file", src=str(btf),
                                         out=str(tmp / "direct.btfz"), subset=3, c=12), sample=True)
    log(f"  direct: {direct}")
    imp = run_measured(IMPORT.format(src=str(btf), out=str(tmp / "imported.raw")), sample=True)
    log(f"  import: {imp}")
    comp = run_measured(COMPRESS.format(module="compress", fn="compress_file", src=str(tmp / "imported.raw"),
                                       out=str(tmp / "via.btfz"), subset=3, c=12),
                        sample=True)
    log(f"  compress imported: {comp}")
    shutil.rmtree(tmp / "imported.raw")
    via_s = imp["wall_s"] + comp["wall_s"]
    return [{"path": "DFMF direct (from the factors)", "wall_s": direct["wall_s"], "anon_mb": direct["anon_mb"],
             "mapped_mb": direct["mapped_mb"], "psnr_db": direct["psnr_db"], "rel_rmse_pct": direct["rel_rmse_pct"],
             "file_mb": btf.stat().st_size / 1e6},
            {"path": "import (Zarr store, 43.8 GB) + compress", "wall_s": via_s, "import_s": imp["wall_s"],
             "compress_s": comp["wall_s"], "anon_mb": max(imp["anon_mb"], comp["anon_mb"]),
             "mapped_mb": max(imp["mapped_mb"], comp["mapped_mb"]), "psnr_db": comp["psnr_db"],
             "rel_rmse_pct": comp["rel_rmse_pct"], "speedup": via_s / direct["wall_s"]}]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="ubo2003,workers,ubo2014,dfmf", help="comma-separated cases to run")
    ap.add_argument("--repeats", type=int, default=3, help="fresh-process compressions of the ubo2003 case")
    ap.add_argument("--dir", default=str(ROOT / "out"), help="where the temporary files go (~50 GB)")
    ap.add_argument("--update-readme", action="store_true", help="also write the tables into README.md")
    ap.add_argument("--report-only", action="store_true", help="run nothing; write the tables from the last results")
    a = parse_args(ap)
    cases = [] if a.report_only else a.cases.split(",")
    Path(a.dir).mkdir(parents=True, exist_ok=True)
    results = {"stores": [], "workers": [], "dfmf": []}
    old = ROOT / "benchmarks" / "results" / "scale.json"
    if old.is_file():
        prev = json.loads(old.read_text())
        if isinstance(prev, dict):
            results.update({k: v for k, v in prev.items() if k in results})
    for r in results["workers"]:
        if r.get("estimate") is True:                   # results written before the label
            r["estimate"] = "on paper"
    tmp = Path(tempfile.mkdtemp(prefix="scale-", dir=a.dir))
    try:
        if "ubo2003" in cases or "workers" in cases:
            log("ubo2003")
            rows, raw = case_store(tmp, "ubo2003", "ubo2003", 256, a.repeats if "ubo2003" in cases else 1,
                                   keep="workers" in cases)
            if "ubo2003" in cases:
                results["stores"] = [r for r in results["stores"] if not r["case"].startswith("ubo2003")] + rows
            if "workers" in cases:
                log("workers")
                results["workers"] = case_workers(tmp, raw, 256, rows[0]["wall_s"])
                shutil.rmtree(raw)
        if "ubo2014" in cases:
            log("ubo2014")
            rows, _ = case_store(tmp, "ubo2014", "ubo2014", 400, 1)
            results["stores"] = [r for r in results["stores"] if not r["case"].startswith("ubo2014")] + rows
        if "dfmf" in cases:
            log("dfmf")
            results["dfmf"] = case_dfmf(tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    text = (f"Generated stores (`mi-btf generate`, rank {RANK} plus noise σ = {NOISE}, Zarr), compressed with all "
            f"views in one PCA at C = {C_ALL}, 8-bit, local threaded scheduler, 2 cores; each step a fresh "
            "interpreter. Memory: the largest anonymous and file-mapped resident sizes sampled every 50 ms. "
            "\"noise RMSE\" is what the generator's noise alone leaves, σ·sqrt(1 − (C+1)/texels).\n\n"
            + table(results["stores"], [
                ("case", "case", "s"), ("directions", "directions", "s"), ("texels", "texels", "s"),
                ("raw_gb", "values (GB)", ".1f"), ("generate_s", "generate (s)", ".0f"),
                ("write_gbps", "write (GB/s)", ".2f"), ("repeats", "runs", "d"),
                ("wall_s", "compress (s, median)", ".1f"), ("wall_s_min", "min", ".1f"), ("wall_s_max", "max", ".1f"),
                ("anon_mb", "peak anon (MB)", ".0f"), ("mapped_mb", "peak mapped (MB)", ".0f"),
                ("packed_mb", "packed (MB)", ".1f"), ("rmse", "RMSE", ".5f"), ("noise_rmse", "noise RMSE", ".5f"),
                ("psnr_db", "PSNR (dB)", ".2f")])
            + "\n\nThe UBO2003-size compression on a dask.distributed cluster on loopback (`dask scheduler`, "
            "`dask worker --nthreads 1`), the same bytes as the local run; \"per read\" is the mean compute "
            "time of a view-read task from the scheduler's task stream, \"fixed\" the rest of the 2-worker "
            "wall time (the client's QR / SVD steps between passes, scheduling, transfers). Rows marked "
            "\"on paper\" are fixed + reads × per read / N, valid while the storage keeps up (each read "
            "is one 64 MB chunk).\n\n"
            + table(results["workers"], [
                ("workers", "workers", "d"), ("estimate", "estimate", "s"), ("wall_s", "wall (s)", ".1f"),
                ("local_s", "local scheduler (s)", ".1f"), ("reads", "reads", "d"), ("per_read_s", "per read (s)", ".3f"),
                ("fixed_s", "fixed (s)", ".1f"), ("worker_anon_mb", "worker peak anon (MB)", ".0f"),
                ("psnr_db", "PSNR (dB)", ".2f")])
            + "\n\nA UBO2014-size DFMF file (151 × 151, 400², rank 4 per channel), subsets of 3 views, C = 12: "
            "straight from the factors against import into a 43.8 GB Zarr store plus compress.\n\n"
            + table(results["dfmf"], [
                ("path", "path", "s"), ("wall_s", "wall (s)", ".1f"), ("import_s", "import (s)", ".1f"),
                ("compress_s", "compress (s)", ".1f"), ("anon_mb", "peak anon (MB)", ".0f"),
                ("mapped_mb", "peak mapped (MB)", ".0f"), ("psnr_db", "PSNR (dB)", ".2f"),
                ("rel_rmse_pct", "rel. RMSE (%)", ".3f"), ("speedup", "direct is faster by", ".1f")]))
    save("scale", results, text)


if __name__ == "__main__":
    main()
