"""Mutation testing of the core modules with mutmut: the share of planted bugs the suite kills.

    .venv/bin/python benchmarks/mutation_bench.py [--modules interp packed ...] [--sample N | --sample 0]
    .venv/bin/python benchmarks/mutation_bench.py --rerun        # the survivors again, with today's tests
    .venv/bin/python benchmarks/mutation_bench.py --modules bsdf --sample 30 --seed 4 --tag seed4
    .venv/bin/python benchmarks/mutation_bench.py --summary      # each module's latest seeded sample

mutmut (3.10) makes every mutant of every function of the listed modules (an operator, a
constant, a comparison, a call argument changed or dropped...; 11 700 of them in the nine
modules) and a trampoline in each function that runs the mutant ``MUTANT_UNDER_TEST`` names.
The bench then runs the module's test files (``MODULES``, ``pytest -x``) against each mutant
in a fresh interpreter, ``--jobs`` at a time, and counts it *killed* when a test fails or the
run takes over 3× the clean run + 30 s. (mutmut's own runner runs only the tests it saw call
the function, and it credits a module-scoped fixture's calls to the first test that used it,
so it misses the kills of every later test.) Before the mutants, the tests must pass clean and
fail when every trampoline raises. Each module runs in its own copy of the working tree under
``out/mutation/`` and never touches the checkout. One mutant takes 4–10 s on one core, so a
seeded random sample of ``--sample`` mutants per module is run and the score comes with its
95 % Wilson interval; ``--sample 0`` runs them all (hours).

An *equivalent* mutant is one no test can kill because the program behaves the same: each
is listed in ``benchmarks/mutation_equivalent.json`` with the function, the line it changes
(before and after) and the reason. An entry that no mutant of today's code matches is
reported as stale and counts for nothing. The score is

.. math::  \\text{score} = \\frac{\\text{killed}}{\\text{run} - \\text{equivalent}},

so a mutant no test reaches counts against it. Goal: >= 90 % in every module. Results go to
``benchmarks/results/mutation.{json,md}`` with every surviving, non-equivalent mutant's change,
which is the list of tests still to write. The browser tests (``test_site``, ``test_web``) are
left out: they cover the GLSL and JS, which mutmut does not mutate.
"""
from __future__ import annotations

import argparse
import ast
import difflib
import json
import os
import random
import shutil
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, parse_args, save, table  # noqa: E402

def _glob(folder: str) -> list[str]:
    return [str(p.relative_to(ROOT)) for p in sorted((ROOT / folder).glob("*.py")) if p.name != "__init__.py"]


#: module -> (files mutated, test files that may kill them). The issue's list: interp,
#: decode, drdecode, packed, compress/*, bsdf, server, formats/*, synth/render. mutmut
#: runs, per mutant, only those of the tests that call the mutated function; the browser
#: tests (test_site, test_web) are left out: they cover the GLSL and JS, which mutmut
#: does not mutate.
MODULES = {
    "interp": (["mi_btf/interp.py"], ["test_interp", "test_horizon", "test_packed"]),
    "decode": (["mi_btf/decode.py"], ["test_packed", "test_bsdf", "test_horizon"]),
    "drdecode": (["mi_btf/drdecode.py"], ["test_drdecode", "test_kernel", "test_bsdf", "test_horizon"]),
    "packed": (["mi_btf/packed.py"], ["test_packed", "test_fuzz"]),
    "compress": (_glob("compress"), ["test_packed", "test_rate", "test_store", "test_dask", "test_dfmf_direct"]),
    "bsdf": (["mi_btf/bsdf.py"], ["test_bsdf", "test_horizon", "test_sampling", "test_kernel"]),
    "server": (["mi_btf/server.py"], ["test_server", "test_cli"]),
    "formats": (["mi_btf/formats/__init__.py"] + _glob("mi_btf/formats"),
                ["test_formats", "test_fuzz", "test_dfmf_direct", "test_cli"]),
    "synth/render": (["mi_btf/synth/render.py"], ["test_synth", "test_render"]),
}
EQUIVALENT = ROOT / "benchmarks" / "mutation_equivalent.json"
WORK = ROOT / "out" / "mutation"
KILLED = {"killed", "timeout", "segfault", "caught by type check"}


def _worktree(work: Path, files: list[str]) -> Path:
    """A copy of the tracked files (plus uncommitted edits) in `work` with mutmut's configuration."""
    if work.exists():
        shutil.rmtree(work)
    _sync(work, everything=True)
    conf = {"source_paths": ["mi_btf", "compress"], "only_mutate": files,
            "also_copy": ["scenes/", "docs/", "benchmarks/", "README.md"]}
    lines = ["", "[tool.mutmut]"] + [f"{k} = {json.dumps(v)}" for k, v in conf.items()]
    with open(work / "pyproject.toml", "a") as f:
        f.write("\n".join(lines) + "\n")
    (work / "mutants").mkdir()
    if (ROOT / "node_modules").is_dir():
        (work / "mutants" / "node_modules").symlink_to(ROOT / "node_modules")
    return work


def _sync(work: Path, everything: bool = False, mutated: tuple = ()):
    """Copy the tracked files into `work`; for a rerun, every one but the `mutated` files
    (whose copies in mutants/ hold the mutants) into `work` and its mutants/, so that the
    survivors meet today's tests and today's other modules."""
    tracked = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, capture_output=True,
                             text=True, check=True).stdout.split()
    for rel in tracked:
        src = ROOT / rel
        if not src.is_file() or rel.startswith(("out/", "renders/")) or rel in mutated or (
                not everything and rel == "pyproject.toml"):           # the copy's own holds mutmut's configuration
            continue
        for dst in [work / rel] + ([] if everything else [work / "mutants" / rel]):
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst)


def generate(work: Path) -> list[str]:
    """mutmut's mutants of the configured files, written under work/mutants/ (every function
    gets a trampoline that runs the mutant named by ``MUTANT_UNDER_TEST``); returns their
    names (``pkg.mod.x_f__mutmut_3``) in file order. These are the steps of ``mutmut run``
    before it runs anything (mutmut's internals: pyproject.toml pins mutmut 3.10.0)."""
    code = ("import json, os\nimport mutmut.__main__ as m\n"
            "m.set_mutant_under_test('mutant_generation')\nm.config()\n"
            "os.makedirs(m.get_mutants_dir(), exist_ok=True)\n"
            "m.copy_src_dir(); m.copy_also_copy_files(); m.setup_source_paths(); m.create_mutants(2)\n")
    subprocess.run([sys.executable, "-c", code], cwd=work, check=True, capture_output=True, text=True)
    names = []
    for meta in sorted((work / "mutants").rglob("*.py.meta")):
        names += list(json.loads(meta.read_text())["exit_code_by_key"])
    return names


def _pytest(work: Path, tests: list[str], mutant: str, timeout: float, show: bool = False) -> tuple[int, float]:
    """Exit code of the module's test files (``-x``: up to the first failure) with `mutant`
    active, and the seconds taken; 36 for a run past `timeout` (mutmut's code for a timeout).
    `show`: print the end of pytest's output when the run fails."""
    env = {**os.environ, "PYTHONPATH": str(work / "mutants"), "MUTANT_UNDER_TEST": mutant}
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "-o", "addopts=",
           *[f"tests/{t}.py" for t in tests]]
    t0 = time.time()
    try:
        out = subprocess.run(cmd, cwd=work / "mutants", env=env, capture_output=True, text=True, timeout=timeout)
        rc = out.returncode
        if show and rc != 0:
            print((out.stdout + out.stderr)[-4000:], file=sys.stderr)
    except subprocess.TimeoutExpired:
        rc = 36
    return rc, time.time() - t0


def _codes(work: Path) -> dict[str, int]:
    """Exit code per mutant run so far in `work` (work/results.json)."""
    f = work / "results.json"
    return json.loads(f.read_text()) if f.is_file() else {}


def run_mutants(work: Path, tests: list[str], names: list[str], jobs: int):
    """Run `names` against the tests, `jobs` at a time, after checking that the tests pass
    clean and fail when every trampoline raises; exit codes go to work/results.json."""
    from concurrent.futures import ThreadPoolExecutor
    from tqdm import tqdm
    rc, clean = _pytest(work, tests, "", 3600, show=True)
    if rc != 0:
        raise SystemExit(f"{work.name}: the tests fail without a mutant (exit {rc})")
    if _pytest(work, tests, "fail", 3600)[0] == 0:
        raise SystemExit(f"{work.name}: the tests pass with every function failing: they do not reach the mutants")
    done = _codes(work)
    with ThreadPoolExecutor(jobs) as pool, tqdm(total=len(names), desc=work.name, unit="mutant") as bar:
        for name, (code, _) in zip(names, pool.map(lambda n: _pytest(work, tests, n, 3 * clean + 30), names)):
            done[name] = code
            bar.update()
            (work / "results.json").write_text(json.dumps(done, indent=0))


def _functions(path: Path) -> dict[str, str]:
    """name -> source of every function in a mutated module (trampolined copies included)."""
    text = path.read_text()
    lines = text.splitlines()
    out = {}
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            out[node.name] = "\n".join(lines[node.lineno - 1:node.end_lineno])
    return out


def change(funcs: dict[str, str], key: str) -> dict:
    """The lines mutant ``key`` (``pkg.mod.x_f__mutmut_3``) changes: {'function', 'minus', 'plus'}."""
    local = key.rsplit(".", 1)[1]
    base, _ = local.rsplit("__mutmut_", 1)
    orig = funcs.get(base + "__mutmut_orig", "")
    mutant = funcs.get(local, "")
    mutant = mutant.replace(local, base + "__mutmut_orig", 1)
    a, b = orig.splitlines(), mutant.splitlines()
    minus, plus = [], []
    for op, i0, i1, j0, j1 in difflib.SequenceMatcher(None, a, b, autojunk=False).get_opcodes():
        if op != "equal":
            minus += [x.strip() for x in a[i0:i1]]
            plus += [x.strip() for x in b[j0:j1]]
    return {"function": base[2:].replace("ǁ", "."), "minus": " / ".join(minus), "plus": " / ".join(plus)}


def _module_name(rel: str) -> str:
    """Dotted module name of a source file path (``mi_btf/formats/__init__.py`` -> ``mi_btf.formats``)."""
    return rel[:-3].replace("/", ".").removesuffix(".__init__")


def _score(row: dict) -> dict:
    """Set the row's score, killed / (run − equivalent) in % (nan where nothing is left to
    kill), and its 95 % Wilson interval."""
    live = row["mutants"] - row["equivalent"]
    row["score"] = 100.0 * row["killed"] / live if live else float("nan")
    lo, hi = wilson(row["killed"], live)
    row["interval"] = f"{100 * lo:.0f}–{100 * hi:.0f}"
    return row


def _match(equivalent: list[dict], c: dict, skip=()) -> int | None:
    return next((i for i, e in enumerate(equivalent) if i not in skip and e["module"] == c["module"]
                 and e["function"] == c["function"] and e["minus"] == c["minus"] and e["plus"] == c["plus"]), None)


def results(work: Path, name: str, files: list[str], equivalent: list[dict], used: set,
            present: set | None = None) -> tuple[dict, list]:
    """The row of module `name` and its surviving mutants (with their changes). Marks in
    `used` the equivalence entries that matched a surviving mutant, and in `present` those
    that match any mutant of the module (checked or outside the sample)."""
    from mutmut.stats import status_by_exit_code
    row = {"module": name, "of": 0, "mutants": 0, "killed": 0, "survived": 0, "equivalent": 0, "no_tests": 0}
    survivors = []
    codes = _codes(work)
    for rel in files:
        meta = work / "mutants" / (rel + ".meta")
        if not meta.is_file():
            continue
        funcs = _functions(work / "mutants" / rel)
        modname = _module_name(rel)
        for key in json.loads(meta.read_text())["exit_code_by_key"]:
            status = status_by_exit_code[codes.get(key)]
            c = {"module": modname, **change(funcs, key), "mutant": key, "status": status}
            if present is not None:
                hit = _match(equivalent, c, present)
                if hit is not None:
                    present.add(hit)
            row["of"] += 1
            if status == "not checked":                     # outside the sample
                continue
            row["mutants"] += 1
            if status in KILLED:
                row["killed"] += 1
                continue
            hit = _match(equivalent, c, used)
            if hit is not None:
                used.add(hit)
                row["equivalent"] += 1
                continue
            row["no_tests" if status == "no tests" else "survived"] += 1
            survivors.append(c)
    return _score(row), survivors


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a proportion k / n (the score of a sample of mutants)."""
    if n == 0:
        return float("nan"), float("nan")
    p = k / n
    mid, half = p + z * z / (2 * n), z * (p * (1 - p) / n + z * z / (4 * n * n)) ** 0.5
    return (mid - half) / (1 + z * z / n), (mid + half) / (1 + z * z / n)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--modules", nargs="+", choices=list(MODULES), default=list(MODULES))
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 2, help="mutants run at a time")
    ap.add_argument("--sample", type=int, default=150,
                    help="mutants drawn at random per module (0: every mutant)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the sample")
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--rerun", action="store_true",
                      help="keep the last run's mutants, take the current tests and other files and rerun "
                           "its survivors")
    mode.add_argument("--report-only", action="store_true", help="re-read the last run in out/mutation/")
    mode.add_argument("--summary", action="store_true",
                      help="one table of every module's latest seeded sample in benchmarks/results/ "
                           "(mutation_MODULE_seedN.json) -> mutation_summary.{json,md}")
    ap.add_argument("--tag", default="", help="suffix of the results' name (e.g. seed4)")
    args = parse_args(ap)
    if args.summary:
        return summary()
    equivalent = json.loads(EQUIVALENT.read_text()) if EQUIVALENT.is_file() else []
    used, present, rows, survivors = set(), set(), [], []
    for name in args.modules:
        files, tests = MODULES[name]
        work = WORK / name.replace("/", "_")
        if args.rerun:
            _sync(work, mutated=tuple(files))
            _, left = results(work, name, files, equivalent, set())
            if left:
                run_mutants(work, tests, [s["mutant"] for s in left], args.jobs)
        elif not args.report_only:
            _worktree(work, files)
            names = generate(work)
            if args.sample and len(names) > args.sample:
                names = sorted(random.Random(args.seed).sample(names, args.sample))
            (work / "sample.json").write_text(json.dumps({"sample": args.sample, "seed": args.seed}))
            run_mutants(work, tests, names, args.jobs)
        sys.path.insert(0, str(work))
        row, left = results(work, name, files, equivalent, used, present)
        row["tests"] = ", ".join(tests)
        rows.append(row)
        survivors += left
    total = {k: sum(r[k] for r in rows) for k in ("of", "mutants", "killed", "survived", "equivalent", "no_tests")}
    rows.append({"module": "**all**", **_score(total)})
    checked = {_module_name(f) for m in args.modules for f in MODULES[m][0]}
    stale = [e for i, e in enumerate(equivalent) if i not in present and e["module"] in checked]
    cols = [("module", "module", ""), ("of", "mutants made", "d"), ("mutants", "run", "d"), ("killed", "killed", "d"),
            ("survived", "survived", "d"), ("no_tests", "not covered", "d"),
            ("equivalent", "equivalent", "d"), ("score", "score (%)", ".1f"), ("interval", "95 % interval", ""),
            ("tests", "tests run", "")]
    drawn = [json.loads((WORK / m.replace("/", "_") / "sample.json").read_text())
             for m in args.modules if (WORK / m.replace("/", "_") / "sample.json").is_file()]
    samples = sorted({d["sample"] for d in drawn})
    seeds = sorted({d["seed"] for d in drawn})
    drawn = ("every mutant" if samples == [0] else
             f"a seeded random sample of mutants per module (`run`; --sample {', '.join(map(str, samples))}, "
             f"--seed {', '.join(map(str, seeds))}), the interval is the score's 95 % Wilson interval")
    text = [f"Mutation score (`benchmarks/mutation_bench.py`, mutmut {_version()}, {os.cpu_count()} cores), "
            f"{drawn}. score = killed / (run − equivalent); a mutant no test reaches counts as not killed.", "",
            table(rows, cols), ""]
    mine = [e for e in equivalent if e["module"] in checked]
    if mine:
        text += ["Equivalent mutants (`benchmarks/mutation_equivalent.json`):", ""]
        text += [f"- `{e['module']}.{e['function']}`: `{e['minus']}` → `{e['plus']}`: {e['reason']}" for e in mine]
        text.append("")
    if stale:
        text += ["Stale equivalence entries (no mutant of today's code matches them):", ""]
        text += [f"- `{e['module']}.{e['function']}`: `{e['minus']}` → `{e['plus']}`" for e in stale]
        text.append("")
    if survivors:
        text += ["Surviving mutants:", ""]
        text += [f"- `{s['module']}.{s['function']}` ({s['status']}): `{s['minus']}` → `{s['plus']}`"
                 for s in survivors]
    name = "mutation" if args.modules == list(MODULES) else "mutation_" + "_".join(
        m.replace("/", "_") for m in args.modules)
    name += f"_{args.tag}" if args.tag else ""
    save(name, rows + [{"survivors": survivors, "stale": stale}], "\n".join(text))


def summary():
    """mutation_summary.{json,md}: per module the row of its latest seeded sample
    (any ``mutation_*_seedN.json`` holding it, the highest N) and the survivors those samples
    left; a survivor found equivalent after its run (``mutation_equivalent.json``) counts as
    equivalent."""
    import re
    results = ROOT / "benchmarks" / "results"
    equivalent = json.loads(EQUIVALENT.read_text()) if EQUIVALENT.is_file() else []
    rows, left = [], []
    runs = [(int(m.group(1)), f, json.loads(f.read_text())) for f in sorted(results.glob("mutation_*.json"))
            if (m := re.search(r"_seed(\d+)\.json$", f.name))]
    for name in MODULES:
        found = [(seed, f, data) for seed, f, data in runs if any(r.get("module") == name for r in data)]
        if not found:
            rows.append({"module": name, "seed": None})
            continue
        seed, f, data = max(found, key=lambda x: x[0])
        row = dict(next(r for r in data if r.get("module") == name))
        mod = {_module_name(x) for x in MODULES[name][0]}
        mine = [s for s in data[-1]["survivors"] if s["module"] in mod]
        late = [s for s in mine if _match(equivalent, s) is not None]    # found equivalent after the run
        row["equivalent"] += len(late)
        for s in late:
            row["survived" if s["status"] == "survived" else "no_tests"] -= 1
        rows.append({**_score(row), "seed": seed, "file": f"[{f.stem}.md]({f.stem}.md)"})
        left += [s for s in mine if s not in late]
    done = [r for r in rows if r["seed"] is not None]
    total = {k: sum(r[k] for r in done) for k in ("mutants", "killed", "survived", "equivalent", "no_tests")}
    rows.append({"module": "**all**", "seed": "", "file": "", **_score(total)})
    cols = [("module", "module", ""), ("seed", "seed", ""), ("mutants", "run", "d"), ("killed", "killed", "d"),
            ("survived", "survived", "d"), ("equivalent", "equivalent", "d"), ("score", "score (%)", ".1f"),
            ("interval", "95 % interval", ""), ("file", "sample", "")]
    below = [r["module"] for r in done if r["score"] < 90]
    sizes = ", ".join(str(n) for n in sorted({r["mutants"] for r in done}))
    text = [f"Mutation score per module, each from its latest seeded sample (`benchmarks/mutation_bench.py "
            f"--summary`; {sizes} mutants drawn per module after its tests were written, mutmut {_version()}). "
            "score = killed / (run − equivalent); the interval is the 95 % Wilson interval. Goal: >= 90 % in "
            "every module; " + (f"below it: {', '.join(below)}." if below else "every module meets it."), "",
            table(rows, cols), ""]
    if left:
        text += ["Survivors of these samples:", ""]
        text += [f"- `{s['module']}.{s['function']}` ({s['status']}): `{s['minus']}` → `{s['plus']}`" for s in left]
    save("mutation_summary", rows + [{"survivors": left}], "\n".join(text))


def _version() -> str:
    from importlib.metadata import version
    return version("mutmut")


if __name__ == "__main__":
    main()
