"""The command line as a new user meets it: bad input gets one line and exit 2, never a
traceback, and nothing is left at the destination."""
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

import corpus.make_corpus as mk
from mi_btf import raw as rawm
from mi_btf.cli import build_parser, main


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A tiny raw BTF, its packed file, a DFMF with width 0, a zip with a nested sidecar."""
    import io
    import zipfile
    import fuzzing
    root = tmp_path_factory.mktemp("cli")
    d = mk.directions()
    raw = rawm.write_raw(root / "t.raw", mk.values(), d, d)
    assert main(["compress", str(raw), "-o", str(root / "t.btfz"), "--subset", "2", "-C", "2", "-q"]) == 0
    data = fuzzing.corpus("dfmf")
    texels = 10 + int.from_bytes(data[10:14], "little") + 4 + 4 * (8 + 4 + 32)
    (root / "w0.btf").write_bytes(data[:texels] + b"\0\0\0\0" + data[texels + 4:])
    src = zipfile.ZipFile(io.BytesIO(fuzzing.corpus("zip")))
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for n in src.namelist():
            z.writestr(n, b'{"scale": ' + b"[" * 5000 + b"]" * 5000 + b"}" if n == "mi-btf.json" else src.read(n))
    (root / "nested.zip").write_bytes(buf.getvalue())
    (root / "a_file").write_text("x")
    (root / "a_dir").mkdir()
    (root / "bad.btfz").write_bytes((root / "t.btfz").read_bytes()[:-3])
    return root


#: (arguments with {root} for the fixture folder, text the one error line must contain)
CASES = [
    ("info {root}/bad.btfz", "bad.btfz: tensor 'layers': data_offsets"),
    ("info {root}/a_dir", "a_dir: is a folder"),
    ("info {root}/t.raw", "is a raw BTF folder, not a packed file"),
    ("info {root}/missing.btfz", "missing.btfz: no such file"),
    ("compress {root}/t.raw -o {root}/a_file/x.btfz", "a_file is a file, not a folder"),
    ("compress {root}/t.raw -o {root}/a_dir", "a_dir: is a folder"),
    ("compress {root}/t.raw -o {root}/c.btfz --subset 0", "argument --subset: 0 is outside [1, 65536]"),
    ("compress {root}/t.raw -o {root}/c.btfz --subset -3", "argument --subset"),
    ("compress {root}/t.raw -o {root}/c.btfz --subset 1000", "--subset 1000: "),
    ("compress {root}/t.raw -o {root}/c.btfz --power-iters -1", "argument --power-iters: -1 is outside"),
    ("compress {root}/t.raw -o {root}/c.btfz -C 100000", "argument --components/-C: 100000 is outside"),
    ("compress {root}/t.btfz -o {root}/c.btfz", "is a packed file; a raw BTF folder"),
    ("compress {root}/nothing.raw -o {root}/c.btfz", "nothing.raw: no such raw BTF folder"),
    ("compress {root}/t.raw {root}/t.raw -o {root}/b", "would write the same t.btfz in"),
    ("compress {root}/nested.zip -o {root}/c.btfz", "the sidecar nests deeper than 32"),
    ("compress {root}/t.raw {root}/w0.btf -o {root}/a_file", "a_file: is a file; give the name of the folder"),
    ("compress {root}/t.raw {root}/a_dir -o {root}/b", "a_dir/btf.json: missing"),
    ("compress {root}/t.raw -o {root}/c.btfz --scheduler tcp://127.0.0.1:9", "no Dask scheduler answers there"),
    ("synth cloth -o {root}/s.raw --spp 0", "argument --spp: 0 is outside"),
    ("synth cloth -o {root}/s.raw --store parquet", "argument --store: invalid choice"),
    ("generate -o {root}/g.raw --res 0", "argument --res: 0 is outside"),
    ("generate -o {root}/g.raw --noise nan", "argument --noise: nan is outside"),
    ("generate -o {root}/a_file", "a_file: is a file; give the name of the folder"),
    ("site {root}/site {root}/missing.btfz", "missing.btfz: no such file"),
    ("site {root}/site {root}/bad.btfz", "bad.btfz: tensor 'layers': data_offsets"),
    ("site {root}/a_file {root}/t.btfz", "a_file: is a file; give the name of the folder"),
    ("synth cloth -o {root}/s.raw --mesh-res 0", "argument --mesh-res: 0 is outside"),
    ("synth -o {root}/s.raw --res 16", "synth: give a material name"),
    ("export {root}/t.raw --to ubo2003 -o {root}/e.zip --gamma 0", "argument --gamma: 0 is outside (0, 10]"),
    ("export {root}/t.raw --to ubo2003 -o {root}/e.zip --gamma nan", "argument --gamma: nan is outside"),
    ("export {root}/t.raw --to dfmf -o {root}/a_dir", "a_dir: is a folder"),
    ("export {root}/t.raw --to dfmf -o {root}/e.btf -C 0", "argument -C/--components: 0 is outside"),
    ("export {root}/t.raw --to dfmf -o {root}/e.btf -C -5", "argument -C/--components"),
    ("export {root}/t.raw --to dfmf -o {root}/e.btf -C 1000000000", "argument -C/--components"),
    ("export {root}/t.raw --to dfmf -o {root}/e.btf --colour-model 11 --fit-iters -1", "argument --fit-iters"),
    ("import {root}/nested.zip -o {root}/i.raw", "the sidecar nests deeper than 32"),
    ("import {root}/t.btfz -o {root}/i.raw --gamma -1", "argument --gamma: -1 is outside"),
    ("import {root}/t.btfz -o {root}/i.raw --gamma 0", "argument --gamma: 0 is outside (0, 10]"),
    ("import {root}/w0.btf -o {root}/i.raw", "w0.btf: the width is 0"),
    ("import {root}/a_dir -o {root}/i.raw", "a_dir: is a folder; expected a UBO2003 zip"),
    ("import {root}/missing.zip -o {root}/i.raw", "missing.zip: no such file"),
    ("import {root}/t.btfz -o {root}/i.raw", "unknown BTF format"),
    ("render {root}/t.raw -o {root}/r.exr", "is a BTF, not a scene file"),
    ("render {root}/missing.xml -o {root}/r.exr", "missing.xml: scene file not found"),
    ("render scenes/preview_sphere.xml -o {root}/r.exr -D btf", "-D expects name=value"),
    ("render scenes/preview_sphere.xml -o {root}/r.exr --spp 0", "argument --spp: 0 is outside"),
    ("compare {root}/t.btfz --tiles 4", "argument --tiles: invalid choice: 4"),
    ("compare {root}/bad.btfz", "bad.btfz: tensor 'layers': data_offsets"),
    ("serve {root}/t.raw", "is a raw BTF folder, not a packed file; make one with 'mi-btf compress"),
    ("serve {root}/t.btfz --port 70000", "argument --port: 70000 is outside"),
    ("demo --subset 0", "argument --subset: 0 is outside"),
]


@pytest.mark.parametrize("args,message", CASES, ids=[c[0].replace("{root}/", "") for c in CASES])
def test_bad_input_is_one_line(args, message, files, capsys):
    before = sorted(p.name for p in files.iterdir())
    try:
        code = main(args.format(root=files).split())
    except SystemExit as e:                         # argparse's own errors
        code = e.code
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith(("mi-btf: error: ", "mi-btf ")) and message in last, err
    assert sorted(p.name for p in files.iterdir()) == before, "something was left behind"


def test_every_command_and_option_is_described():
    ap = build_parser()
    sub = next(a for a in ap._actions if a.__class__.__name__ == "_SubParsersAction")
    assert set(sub.choices) == {"demo", "synth", "generate", "import", "export", "render", "compare", "serve",
                                "site", "compress", "info"}
    for name, p in sub.choices.items():
        assert p.description and len(p.description) > 40, name
        assert p.description[0].isupper() and p.description.rstrip().endswith("."), name     # sentences
        for act in p._actions:
            if act.dest != "help":
                assert act.help, f"{name} {act.option_strings or act.dest} has no help"
        text = p.format_help()
        for act in p._actions:                      # a default that matters is shown
            if act.option_strings and act.default not in (None, False) and act.dest != "help":
                # whitespace dropped: argparse breaks a long default path across lines
                assert f"(default:{act.default})".replace(" ", "") in "".join(text.split()), (name, act.dest)
    assert "``" not in ap.format_help()


def test_unexpected_exception_shows_traceback_under_a_bug_line(monkeypatch, capsys, files):
    import mi_btf.cli as cli

    def boom(a):
        raise ZeroDivisionError("planted")
    monkeypatch.setattr(cli, "cmd_info", boom)
    assert main(["info", str(files / "t.btfz")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("mi-btf: internal error - this is a bug, please report it")
    assert "Traceback" in err and "ZeroDivisionError: planted" in err


def test_sigkill_leaves_only_a_marked_temporary_that_the_next_write_removes(tmp_path):
    dest = tmp_path / "k.raw"
    child = textwrap.dedent(f"""
        import sys, time
        import corpus.make_corpus as mk
        from mi_btf.raw import RawWriter
        d = mk.directions()
        with RawWriter({str(dest)!r}, d, d, 3, 4) as w:
            print("writing", flush=True)
            time.sleep(60)
    """)
    p = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE, text=True,
                         cwd=str(mk.HERE.parent), env={"PYTHONPATH": f"{mk.HERE.parent}:{mk.HERE.parent.parent}",
                                                       "PATH": "/usr/bin:/bin"})
    assert p.stdout.readline().strip() == "writing"
    p.send_signal(signal.SIGKILL)
    p.wait(30)
    left = [f.name for f in tmp_path.iterdir()]
    assert len(left) == 1 and left[0].startswith(f".k.raw.mi-btf-tmp-{p.pid}-"), left
    time.sleep(0.1)
    d = mk.directions()
    rawm.write_raw(dest, mk.values(), d, d)
    assert [f.name for f in tmp_path.iterdir()] == ["k.raw"]


def test_a_reader_that_leaves_early_is_no_error(files):
    """'mi-btf info F | head -1': once the pipe's reader is gone, mi-btf stops quietly (status
    141, as a tool killed by SIGPIPE) instead of reporting the broken pipe as an error."""
    import subprocess
    import sys
    p = subprocess.Popen([sys.executable, "-m", "mi_btf.cli", "info", str(files / "t.btfz")],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()                                  # gone before the first line is written
    err = p.stderr.read().decode()
    assert p.wait(60) == 141 and err == "", err


def test_the_command_line_reference_is_current():
    """docs/cli.md is what the parsers print (`MI_BTF_WRITE_DOCS=1` rewrites it from them)."""
    import difflib
    import os
    from mi_btf.cli import reference
    doc = Path(__file__).resolve().parent.parent / "docs" / "cli.md"
    text = reference()
    if os.environ.get("MI_BTF_WRITE_DOCS") == "1":
        doc.write_text(text)
    diff = "".join(difflib.unified_diff(doc.read_text().splitlines(True), text.splitlines(True), "docs/cli.md",
                                        "the parsers"))
    assert not diff, ("docs/cli.md is out of date: MI_BTF_WRITE_DOCS=1 .venv/bin/python -m pytest "
                      "tests/test_cli.py -k reference\n" + diff[:4000])
    assert "(default: ./scenes/sample_card.xml)" in text and str(doc.parent.parent) not in text
