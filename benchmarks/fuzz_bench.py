"""Fuzzing the readers: >= 10 000 mutated files per reader, counted by outcome.

    .venv/bin/python benchmarks/fuzz_bench.py [--cases N] [--update-readme]

Each reader runs in a fresh interpreter (its peak memory is its own, read from
``VmHWM``) under an address-space limit of 4 GiB. Outcomes per case:

- clean error: one ``FormatError`` naming the file (correct for a bad file);
- accepted: read without error (and, for the importers, the raw BTF written opens);
- other exception: anything else (a bug);
- left behind: a refused file left its output or a temporary file beside it;
- hang: more than 10 s;
- over-allocation: ``MemoryError``, or the peak resident memory grew by more than
  256 MB during the case.

The mutations are those of ``tests/fuzzing.py`` (seeds 0 .. N-1), so every
reported case can be replayed with ``fuzzing.mutate(reader, seed)``.

The browser's reader (``mi_btf/web/check.js`` through ``packed.js``) reads the same packed
files under Node (``tests/js/read_packed.mjs``; its peak memory is the Node process's), counted
the same way (a clean error is one ``BTFFormatError``), and each file's answer is compared
with the Python reader's (:func:`browser_row`).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, parse_args, run_measured, save, table  # noqa: E402

CHILD = r'''
import collections, json, resource, signal, sys, time
sys.path.insert(0, "tests")
import fuzzing
reader, n = {reader!r}, {cases}
resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))

class Hang(Exception):
    pass

def alarm(*_):
    raise Hang()

signal.signal(signal.SIGALRM, alarm)
wd = fuzzing.workdir()
counts = collections.Counter()
examples = collections.defaultdict(list)
slowest = (0.0, None)
t_all = time.perf_counter()
for seed in range(n):
    data = fuzzing.mutate(reader, seed)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t = time.perf_counter()
    signal.alarm(10)
    try:
        outcome, detail = fuzzing.run_case(reader, data, wd)
    except Hang:
        outcome, detail = "hang", ""
    except MemoryError:
        outcome, detail = "over-allocation", "MemoryError"
    finally:
        signal.alarm(0)
    dt = time.perf_counter() - t
    if outcome == "other exception" and detail.startswith("MemoryError"):
        outcome = "over-allocation"
    if resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before > 256 * 1024:
        outcome, detail = "over-allocation", f"peak RSS +{{(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) // 1024}} MB"
    counts[outcome] += 1
    if outcome not in ("clean error", "accepted") and len(examples[outcome]) < 5:
        examples[outcome].append([seed, detail])
    if dt > slowest[0]:
        slowest = (dt, seed)
hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM")][0].split()[1]
print(json.dumps({{"reader": reader, "cases": n, "counts": counts, "examples": examples,
                  "slowest_s": slowest[0], "slowest_seed": slowest[1], "peak_rss_mb": int(hwm) / 1024,
                  "seconds": time.perf_counter() - t_all}}))
'''

OUTCOMES = ("clean error", "accepted", "other exception", "left behind", "hang", "over-allocation")
BATCH = 2000                     #: mutated files per Node process (browser reader)


def browser_row(reader: str, cases: int) -> dict:
    """The browser's reader (mi_btf/web/check.js through packed.js, under Node,
    tests/js/read_packed.mjs) on the same mutated files as the Python row of `reader`,
    counted by outcome, and the files where its answer differs from the Python reader's
    (``fuzzing.web_agrees``: accepted by one only, or refused naming another field; a
    metadata integer written as 8.0, which only the Python reader refuses, agrees either way:
    docs/format.md §3.7)."""
    import shutil
    import subprocess
    import tempfile
    sys.path.insert(0, str(ROOT / "tests"))
    import fuzzing
    counts = {o: 0 for o in OUTCOMES}
    differs, examples, slowest, peak, seconds = {"one_only": 0, "other_field": 0}, [], (0.0, None), 0.0, 0.0
    for lo in range(0, cases, BATCH):
        with tempfile.TemporaryDirectory() as d:
            paths = {}
            for seed in range(lo, min(cases, lo + BATCH)):
                paths[seed] = Path(d) / f"case{seed}.btfz"
                paths[seed].write_bytes(fuzzing.mutate(reader, seed))
            (Path(d) / "list.json").write_text(json.dumps([str(p) for p in paths.values()]))
            t = time.perf_counter()
            run = subprocess.run([shutil.which("node"), str(ROOT / "tests/js/read_packed.mjs"), str(Path(d) / "list.json")],
                                 capture_output=True, text=True, timeout=3600)
            seconds += time.perf_counter() - t
            if run.returncode:
                raise RuntimeError(run.stderr)
            web = json.loads(run.stdout)
            peak = max(peak, web["__process__"]["peak_rss_mb"])
            for seed, path in paths.items():
                js = web[str(path)]
                outcome = ("hang" if js["ms"] > 10_000 else "accepted" if js["outcome"] == "accepted"
                           else "clean error" if js["outcome"] == "BTFFormatError" else "other exception")
                counts[outcome] += 1
                if js["ms"] / 1e3 > slowest[0]:
                    slowest = (js["ms"] / 1e3, seed)
                error = fuzzing.python_answer(path)[0]
                if not fuzzing.web_agrees(path.name, error, js):
                    one = (error is None) != (js["outcome"] == "accepted")      # read by one reader only
                    differs["one_only" if one else "other_field"] += 1
                    if len(examples) < 5:
                        examples.append([seed, f"Python: {error or 'read'}; browser: {js.get('message', 'read')}"])
    return {"reader": reader + "_web", "cases": cases, **counts, **differs, "peak_rss_mb": peak,
            "slowest_s": slowest[0], "slowest_seed": slowest[1], "seconds": seconds, "examples": examples}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=10_000, help="cases per reader (default 10000)")
    ap.add_argument("--update-readme", action="store_true", help="also write the table into README.md")
    a = parse_args(ap)
    rows = []
    for reader in ("packed", "packed2", "packed2w", "dfmf", "zip"):
        r = run_measured(CHILD.format(reader=reader, cases=a.cases))
        row = {"reader": reader, "cases": r["cases"], **{o: r["counts"].get(o, 0) for o in OUTCOMES},
               "peak_rss_mb": r["peak_rss_mb"], "slowest_s": r["slowest_s"], "slowest_seed": r["slowest_seed"],
               "seconds": r["seconds"], "examples": r["examples"]}
        rows.append(row)
        print(f"{reader}: {json.dumps(r['counts'])}, {r['seconds']:.0f} s", file=sys.stderr)
        for o, ex in r["examples"].items():
            for seed, detail in ex:
                print(f"  {o} seed {seed}: {detail}", file=sys.stderr)
    for reader in ("packed", "packed2", "packed2w"):
        rows.append(browser_row(reader, a.cases))
        print(f"{reader}, browser: read by one reader only {rows[-1]['one_only']}, refused naming another field "
              f"{rows[-1]['other_field']}, {rows[-1]['seconds']:.0f} s", file=sys.stderr)
        for seed, detail in rows[-1]["examples"]:
            print(f"  seed {seed}: {detail}", file=sys.stderr)
    names = {"packed": "packed `.btfz` v1", "packed2": "packed `.btfz` v2", "packed2w": "packed `.btfz` v2, wavelet layers",
             "dfmf": "DFMF `.btf`", "zip": "UBO2003 zip"}
    names.update({f"{k}_web": f"{names[k]}, browser (`check.js`, Node)" for k in ("packed", "packed2", "packed2w")})
    for r in rows:
        r["name"] = names[r["reader"]]
    cols = [("name", "reader", "s"), ("cases", "cases", "d")] + [(o, o, "d") for o in OUTCOMES] + [
        ("one_only", "read by one reader only", "d"), ("other_field", "refused naming another field", "d"),
        ("peak_rss_mb", "peak RSS (MB)", ".0f"), ("slowest_s", "slowest case (s)", ".3f"),
        ("seconds", "total (s)", ".0f")]
    text = (f"Mutated files per reader (`benchmarks/fuzz_bench.py`, seeds 0..{a.cases - 1} of "
            "`tests/fuzzing.py`), each Python reader in a fresh interpreter under a 4 GiB address-space limit; "
            f"the browser's reader on the same packed files under Node ({BATCH} files per process; \"hang\": "
            "a file over 10 s), each file's answer compared with the Python reader's (a metadata integer written as "
            "8.0, which only the Python reader refuses, counted as agreeing, docs/format.md §3.7):\n\n"
            + table(rows, cols))
    save("fuzz", rows, text)


if __name__ == "__main__":
    main()
