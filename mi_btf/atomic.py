"""Write-then-rename helpers: an output appears whole or not at all.

A temporary output is created beside its destination as
``.NAME.mi-btf-tmp-PID-RANDOM`` (a file or folder), and renamed onto ``NAME``
only when it is complete. A process that dies without cleaning up (SIGKILL, power
loss) leaves that name behind, never a partial ``NAME``; the next write to the
same destination removes every such leftover whose process no longer runs.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path

TMP_TAG = ".mi-btf-tmp-"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove(p: Path):
    shutil.rmtree(p, ignore_errors=True) if p.is_dir() and not p.is_symlink() else p.unlink(missing_ok=True)


def clean_stale(path) -> list[Path]:
    """Remove the temporary outputs of dead processes beside `path`; returns them."""
    path = Path(path)
    gone = []
    if not path.parent.is_dir():
        return gone
    for p in path.parent.glob(f".{path.name}{TMP_TAG}*"):
        pid = p.name[len(f".{path.name}{TMP_TAG}"):].split("-", 1)[0]
        if pid.isdigit() and not _alive(int(pid)):
            _remove(p)
            gone.append(p)
    return gone


def check_output(path, directory: bool = False) -> Path:
    """Raise a one-line OSError when `path` cannot be written as a file (or folder)."""
    path = Path(path)
    if not directory and path.is_dir():
        raise IsADirectoryError(f"{path}: is a folder; give the name of the file to write")
    if directory and path.exists() and not path.is_dir():
        raise NotADirectoryError(f"{path}: is a file; give the name of the folder to write")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise NotADirectoryError(f"{path}: {parent} is a file, not a folder")
            break
    return path


@contextlib.contextmanager
def atomic_path(path, directory: bool = False):
    """Yield a temporary path beside `path`; on success rename it onto `path`.

    On an exception the temporary file (or folder) is removed and an existing
    `path` is left untouched.
    """
    path = check_output(path, directory)
    path.parent.mkdir(parents=True, exist_ok=True)
    clean_stale(path)
    prefix = f".{path.name}{TMP_TAG}{os.getpid()}-"
    if directory:
        tmp = Path(tempfile.mkdtemp(prefix=prefix, dir=path.parent))
    else:
        fd, name = tempfile.mkstemp(prefix=prefix, dir=path.parent)
        os.close(fd)
        tmp = Path(name)
    try:
        yield tmp
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, (0o777 if directory else 0o666) & ~umask)    # mkstemp makes 0600
        if directory and path.exists():
            old = path.parent / f".{path.name}{TMP_TAG}{os.getpid()}-old"
            os.replace(path, old)
            os.replace(tmp, path)
            _remove(old)
        else:
            os.replace(tmp, path)
    except BaseException:
        _remove(tmp)
        raise
