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
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import run_measured, save, table  # noqa: E402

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


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=10_000, help="cases per reader (default 10000)")
    ap.add_argument("--update-readme", action="store_true", help="also write the table into README.md")
    a = ap.parse_args()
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
    names = {"packed": "packed `.btfz` v1", "packed2": "packed `.btfz` v2", "packed2w": "packed `.btfz` v2, wavelet layers",
             "dfmf": "DFMF `.btf`", "zip": "UBO2003 zip"}
    for r in rows:
        r["name"] = names[r["reader"]]
    cols = [("name", "reader", "s"), ("cases", "cases", "d")] + [(o, o, "d") for o in OUTCOMES] + [
        ("peak_rss_mb", "peak RSS (MB)", ".0f"), ("slowest_s", "slowest case (s)", ".3f"),
        ("seconds", "total (s)", ".0f")]
    text = (f"Mutated files per reader (`benchmarks/fuzz_bench.py`, seeds 0..{a.cases - 1} of "
            "`tests/fuzzing.py`), each reader in a fresh interpreter under a 4 GiB address-space limit:\n\n"
            + table(rows, cols))
    save("fuzz", rows, text)


if __name__ == "__main__":
    main()
