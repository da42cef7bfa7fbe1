"""What the README and docs/api.md promise a new user, run as written from the repository root."""
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
#: the documents a user reads commands from: the README and docs/*.md
DOCS = (ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")))


def python_blocks(doc: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", doc.read_text(), re.S)


def run_python(code: str):
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout


def test_readme_python_snippet_runs_from_the_root():
    blocks = python_blocks(ROOT / "README.md")
    assert blocks
    for code in blocks:
        run_python(code + "\nprint(sorted(params.keys()))\n")


def test_api_doc_runs_in_order():
    blocks = python_blocks(ROOT / "docs" / "api.md")
    assert len(blocks) >= 5
    out = run_python("\n".join(blocks))
    # the decode snippet prints the decoded Lambert value, then rho/pi cos 45 deg
    lines = out.splitlines()
    vals, ref = next(ln for ln in lines if ln.startswith("[[")).split("]]")
    got, want = np.array(vals.strip("[ ").split(), float), float(ref)
    np.testing.assert_allclose(got, want, rtol=0.05)
    assert sum("->" in ln for ln in lines) == 2                  # both Bonn files converted
    assert (ROOT / "out/api/sphere.exr").is_file()


@pytest.mark.parametrize("scene", sorted(p.name for p in (ROOT / "scenes").glob("*.xml")))
def test_every_scene_renders_out_of_the_box(scene, tmp_path, capsys):
    """`mi-btf render scenes/X.xml -o out.exr` with no -D renders the shipped material:
    the same image as naming scenes/materials/cloth.btfz explicitly."""
    from mi_btf.cli import main
    from mi_btf.imageio import read_exr
    assert main(["render", f"scenes/{scene}", "-o", str(tmp_path / "a.exr"), "--spp", "2", "-q"]) == 0
    assert main(["render", f"scenes/{scene}", "-o", str(tmp_path / "b.exr"), "--spp", "2", "-q",
                 "-D", f"btf={ROOT / 'scenes/materials/cloth.btfz'}"]) == 0
    a, b = read_exr(tmp_path / "a.exr"), read_exr(tmp_path / "b.exr")
    assert a.shape[0] >= 256 and np.all(np.isfinite(a)) and a.mean() > 0.01
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)     # float summation order may differ


def test_sample_material_is_small_and_valid():
    from mi_btf.packed import read_packed
    path = ROOT / "scenes/materials/cloth.btfz"
    assert path.stat().st_size <= 2 << 20
    p = read_packed(path)
    assert p.meta["source"]["material"] == "cloth" and p.components == 8


def test_one_material_through_both_bonn_formats_imports_to_the_same_image(tmp_path):
    """Export a raw BTF as a DFMF file (full rank, float32) and a UBO2003 zip; both imports
    agree with each other within the JPEG error, texel by texel (same row order)."""
    import corpus.make_corpus as mk
    from mi_btf import raw as rawm
    from mi_btf.formats import import_btf, write_bonn_btf, write_ubo2003
    d = mk.directions()
    src = rawm.write_raw(tmp_path / "s.raw", mk.values(), d, d)
    a = rawm.open_raw(import_btf(write_bonn_btf(src, tmp_path / "s.btf", components=12, scalar_size=4,
                                                progress=False), tmp_path / "a.raw", progress=False))
    b = rawm.open_raw(import_btf(write_ubo2003(src, tmp_path / "s.zip", progress=False), tmp_path / "b.raw",
                                 progress=False))
    np.testing.assert_allclose(a.view_dirs, b.view_dirs, atol=1e-5)
    np.testing.assert_allclose(a.light_dirs, b.light_dirs, atol=1e-5)
    va, vb = a.array(), b.array()
    np.testing.assert_allclose(va, mk.values(), rtol=1e-5, atol=1e-6)          # DFMF: exact at full rank
    err = np.abs(va - vb)
    assert err.mean() < 0.01 * va.max() and err.max() < 0.05 * va.max()
    flipped = np.abs(va - vb[:, :, ::-1]).mean()                                # a row-order mix-up
    assert flipped > 5 * err.mean()


def _sections(doc: Path) -> dict[str, str]:
    """Section key -> text: the number of a numbered heading (`2.1`), else the heading's words."""
    out, key = {}, "intro"
    for line in doc.read_text().splitlines():
        m = re.match(r"##+ (\d+(?:\.\d+)*)\.? |##+ (.*)", line)
        if m:
            key = m.group(1) or m.group(2).strip()
        out[key] = out.get(key, "") + line + "\n"                # the heading belongs to its section
    return out


def test_every_must_of_the_docs_names_a_test_that_exists():
    """docs/musts.md: every section of format.md and streaming.md that says "must" has a row,
    and every test (and case table) a row names is defined in its file."""
    import ast
    text = (ROOT / "docs" / "musts.md").read_text()
    tables = text.split("## streaming.md")
    for doc, table in (("format.md", tables[0]), ("streaming.md", tables[1])):
        listed = {row.split("|")[1].strip() for row in table.splitlines() if row.startswith("| ")
                  and not row.startswith(("| §", "| section"))}
        says = {k for k, body in _sections(ROOT / "docs" / doc).items()
                if re.search(r"\bmust\b", body, re.I) and k != "intro"}
        assert says and says <= listed, (doc, sorted(says - listed))
    refs = re.findall(r"`(tests/\w+\.py)::(\w+)`(?: \[`(\w+)`)?", text)
    assert len(refs) > 40
    for path, test, case_table in refs:
        tree = ast.parse((ROOT / path).read_text())
        names = {n.name for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)}
        names |= {t.id for n in ast.walk(tree) if isinstance(n, ast.Assign) for t in n.targets
                  if isinstance(t, ast.Name)}
        assert test in names and test.startswith("test_"), (path, test)
        assert not case_table or case_table in names, (path, case_table)


def _relative_links(doc: Path) -> list[str]:
    """Relative Markdown link targets of `doc` (no scheme, no bare anchor), anchors cut."""
    return [t.split("#")[0] for t in re.findall(r"\]\(([^)\s]+)\)", doc.read_text())
            if not re.match(r"[a-z]+:|#", t)]


def test_every_relative_link_of_the_docs_and_results_resolves():
    docs = [*DOCS, *sorted((ROOT / "benchmarks" / "results").glob("*.md"))]
    broken = [f"{d.relative_to(ROOT)}: {t}" for d in docs for t in _relative_links(d) if not (d.parent / t).exists()]
    assert sum(len(_relative_links(d)) for d in docs) > 20          # the check sees links at all
    assert not broken


def test_benchmark_results_link_from_their_own_folder(tmp_path, monkeypatch):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import _common
    from _common import relink
    text = "[a](renders/x.png), [b](https://h/renders/y.png), [c](#top), [d](docs/format.md#s)"
    assert relink(text, "../../") == ("[a](../../renders/x.png), [b](https://h/renders/y.png), [c](#top), "
                                      "[d](../../docs/format.md#s)")
    (tmp_path / "renders").mkdir()
    (tmp_path / "renders" / "x.png").write_bytes(b"")
    (tmp_path / "README.md").write_text("<!-- results:t -->\nold\n<!-- /results -->\n")
    monkeypatch.setattr(_common, "ROOT", tmp_path)
    monkeypatch.setattr(_common, "RESULTS", tmp_path / "benchmarks" / "results")
    monkeypatch.setattr(sys, "argv", ["bench", "--update-readme"])
    _common.save("t", [], "see [x](renders/x.png)")
    for doc in (tmp_path / "README.md", tmp_path / "benchmarks" / "results" / "t.md"):
        (target,) = _relative_links(doc)
        assert (doc.parent / target).resolve() == (tmp_path / "renders" / "x.png").resolve()


#: run a benchmark script as ``python benchmarks/X.py ARGS`` would, up to its argument parsing:
#: parse_args parses as usual, then the run stops with exit status 0 and a marker line
PARSE_ONLY = """
import argparse, runpy, sys
parse = argparse.ArgumentParser.parse_args
def parse_and_stop(self, *a, **k):
    parse(self, *a, **k)
    print("ARGUMENTS ACCEPTED")
    raise SystemExit(0)
argparse.ArgumentParser.parse_args = parse_and_stop
sys.argv = sys.argv[1:]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


def benchmark_commands() -> list[list[str]]:
    """The benchmark commands the docs give to run as written: every
    ``.venv/bin/python benchmarks/X.py …`` of README.md and docs/*.md, and every concrete
    ``python benchmarks/X.py …`` line (no ``[optional]`` parts) of a benchmark's docstring;
    each as [script, arguments...]."""
    import shlex
    found = set()
    for doc in DOCS:
        for m in re.finditer(r"\.venv/bin/python (benchmarks/\w+\.py[^`|)\n]*)", doc.read_text()):
            found.add(m.group(1).split("#")[0].strip())
    for script in sorted((ROOT / "benchmarks").glob("*.py")):
        for m in re.finditer(r"^\s*(?:Usage: )?python (benchmarks/\w+\.py.*)$", script.read_text(), re.M):
            if "[" not in m.group(1):
                found.add(m.group(1).strip())
    return [shlex.split(c) for c in sorted(found)]


@pytest.mark.parametrize("command", benchmark_commands(), ids=" ".join)
def test_every_benchmark_command_of_the_docs_is_accepted_as_written(command):
    """Each benchmark command the docs print (from the repository root) names a script that
    exists and options that script accepts: its argument parser takes the arguments as
    written (the run stops there; the benchmarks themselves take minutes to hours)."""
    assert (ROOT / command[0]).is_file(), command[0]
    out = subprocess.run([sys.executable, "-c", PARSE_ONLY, *command], cwd=ROOT, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0 and "ARGUMENTS ACCEPTED" in out.stdout, (command, out.stderr[-2000:])


def test_the_docs_benchmark_commands_are_found():
    """The extraction above sees the docs' commands, so that the test above cannot pass on none."""
    commands = benchmark_commands()
    assert len(commands) >= 15
    assert {c[0] for c in commands} >= {"benchmarks/paired_bench.py", "benchmarks/sampling_bench.py",
                                       "benchmarks/angular_bench.py"}


@pytest.mark.parametrize("script", sorted(p.name for p in (ROOT / "benchmarks").glob("*.py") if p.name != "_common.py"))
def test_every_benchmark_refuses_an_unknown_option_before_it_runs(script):
    """A misspelt option stops a benchmark at once with argparse's error naming it (exit
    status 2), before any work: none ignores what it does not know and runs for an hour."""
    out = subprocess.run([sys.executable, "-c", PARSE_ONLY, f"benchmarks/{script}", "--no-such-option"],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 2 and "ARGUMENTS ACCEPTED" not in out.stdout, out.stderr[-2000:]
    assert "unrecognized arguments: --no-such-option" in out.stderr


def cli_commands() -> list[list[str]]:
    """The ``./run.sh mi-btf …`` commands of README.md and docs/*.md (code blocks and inline
    code), comments cut, each as its argument list (``$PWD`` as the repository root)."""
    import shlex
    found = set()
    for doc in DOCS:
        for m in re.finditer(r"\./run\.sh mi-btf ([^`|\n]*)", doc.read_text()):
            cmd = m.group(1).split("  #")[0].split(" #")[0].strip()
            if cmd and "…" not in cmd:
                found.add(cmd.replace("$PWD", str(ROOT)))
    return [shlex.split(c) for c in sorted(found)]


@pytest.mark.parametrize("args", cli_commands(), ids=" ".join)
def test_every_cli_command_of_the_docs_is_accepted_as_written(args, capsys):
    """Each `./run.sh mi-btf …` the docs print parses with the CLI's own parser: the
    subcommand exists and takes those options and values (the runs themselves are in
    benchmarks/results/readme_transcript.txt and the CLI tests)."""
    from mi_btf.cli import build_parser
    try:
        build_parser().parse_args(args)
    except SystemExit as e:
        pytest.fail(f"mi-btf {' '.join(args)}: exit {e.code}: {capsys.readouterr().err[-500:]}")


def test_the_docs_cli_commands_are_found():
    commands = cli_commands()
    assert len(commands) >= 18 and {c[0] for c in commands} >= {"synth", "compress", "render", "compare", "serve",
                                                                "site", "import", "export", "info", "generate"}
