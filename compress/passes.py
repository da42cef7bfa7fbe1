r"""Passes over the views of raw BTFs, run as Dask graphs (or serially).

The compressor's algorithms are written as *jobs*: generators that yield a list of
:class:`Pass` requests and receive, for each, the reduced result. A pass applies a
kernel to every listed view block (the (H·W, Lt·3) per-texel matrix of one view,
:meth:`mi_btf.raw.RawBTF.view_block`) and combines the per-view results with a
pairwise ``reduce`` in a fixed tree of fan-in :data:`FAN_IN` (or returns them as a
list, in view order). The same job therefore gives the same bytes on any scheduler.

:func:`run` drives any number of jobs in lockstep: each round, the passes of every
job (several PCA subsets, several files) go into one Dask graph, so they share the
scheduler — the local threaded one by default, or a ``dask.distributed`` cluster when
a :class:`distributed.Client` is active (see :func:`connect`). Each per-view task opens
the raw by its path in the worker, so a cluster needs the files at the same path on
every machine (a shared file system). :func:`run_serial` runs one job in this process
with a running reduction (memory of one result).

Progress counts view reads: on the local scheduler through a Dask callback, on a
cluster through worker events (topic :data:`TOPIC`).
"""
from __future__ import annotations

import contextlib
import functools
import os
import threading
from dataclasses import dataclass, field
from typing import Any, Callable, Generator

import numpy as np

from mi_btf.arrays import aligned

FAN_IN = 8                     #: results combined per reduction task
TOPIC = "mi-btf-progress"      #: worker event topic of the view-read counter
_KEY = "mi-btf-read"           #: key prefix of the tasks that read a view


@dataclass
class Pass:
    """One read of some views of one raw BTF.

    reader: a :class:`ViewReader`; views: view indices; kernel(block, *shared, *per[j]):
    the per-view work, block = ``reader(views[j])``; shared: arguments common to every
    view (shipped once per worker); per: a tuple of arguments per view; reduce(a, b):
    pairwise combination, or None for the list of results. With ``reader=None`` the kernel
    gets no block: a single task (e.g. a whole conversion) counted as ``weight`` reads.
    """

    reader: Any
    views: list
    kernel: Callable
    shared: tuple = ()
    per: list | None = None
    reduce: Callable | None = None
    weight: int = 1


Job = Generator[list, list, Any]


@functools.lru_cache(maxsize=16)
def _open(path: str, stamp):
    from mi_btf.raw import open_raw
    return open_raw(path)


class ViewReader:
    """Picklable access to the view blocks of one raw BTF: a task opens the raw by its path
    (cached per process); an in-memory raw without a path travels as it is (local use)."""

    def __init__(self, raw):
        self.raw = raw
        self.path = str(raw.path) if getattr(raw, "path", None) is not None else None

    def __getstate__(self):
        return {"raw": None if self.path else self.raw, "path": self.path}

    def __setstate__(self, state):
        self.__dict__.update(state)

    def get(self):
        if self.raw is None:
            from pathlib import Path
            st = (Path(self.path) / "btf.json").stat()
            self.raw = _open(self.path, (st.st_mtime_ns, st.st_ino))
        return self.raw

    def __call__(self, v: int) -> np.ndarray:
        return self.get().view_block(int(v))


# ---- reductions (module level: picklable) ------------------------------------------------

def add(a, b):
    """Elementwise sum of two results (arrays, numbers or tuples of them)."""
    if isinstance(a, tuple):
        return tuple(add(x, y) for x, y in zip(a, b))
    return a + b


def _reduce_many(reduce, *parts):
    out = parts[0]
    for p in parts[1:]:
        out = reduce(out, p)
    return out


def _al(x):
    return aligned(x) if isinstance(x, np.ndarray) else x


def _call(reader, v, kernel, shared, per):
    """kernel(block of view v, *shared, *per) with every array 64-byte aligned (where it was
    unpickled or allocated must not change a product's rounding: :func:`mi_btf.arrays.aligned`)."""
    args = [_al(x) for x in (*shared, *per)]
    return kernel(_al(reader(v)), *args) if reader is not None else kernel(*args)


_WORKER_PINNED = False


def _pin_worker_blas():
    """On a dask.distributed worker, BLAS gets one thread for good (see :func:`one_blas_thread`)."""
    global _WORKER_PINNED
    if not _WORKER_PINNED and _on_worker():
        from threadpoolctl import threadpool_limits
        threadpool_limits(1, user_api="blas")
        _WORKER_PINNED = True


def _on_worker() -> bool:
    try:
        from distributed import get_worker
        get_worker()
        return True
    except (ImportError, ValueError):
        return False


def _task(reader, v, kernel, shared, per):
    _pin_worker_blas()
    out = _call(reader, v, kernel, shared, per)
    _tell_progress()
    return out


def _tell_progress():
    if _on_worker():
        from distributed import get_worker
        get_worker().log_event(TOPIC, 1)


@contextlib.contextmanager
def one_blas_thread():
    """BLAS on one thread inside (restored after). A matrix product's rounding depends on how
    many threads split it, so every kernel and every step between passes runs on one BLAS
    thread, in this process and on each worker: the file's bytes then do not depend on the
    scheduler or the machine's core count. The parallelism is the scheduler's, a view per task."""
    from threadpoolctl import threadpool_limits
    with threadpool_limits(1, user_api="blas"):
        yield


# ---- drivers ------------------------------------------------------------------------------

def lockstep(jobs: list[Job]) -> Job:
    """One job running `jobs` side by side: each round yields all their passes; returns the
    list of their return values."""
    results: list = [None] * len(jobs)
    pending: dict[int, list] = {}
    for i, j in enumerate(jobs):
        try:
            pending[i] = next(j)
        except StopIteration as e:
            results[i] = e.value
    try:
        while pending:
            order = sorted(pending)
            flat = [p for i in order for p in pending[i]]
            got = yield flat
            at = 0
            for i in order:
                n = len(pending[i])
                try:
                    pending[i] = jobs[i].send(got[at:at + n])
                except StopIteration as e:
                    results[i] = e.value
                    del pending[i]
                at += n
    finally:                                    # a failed round: every job's cleanup runs now
        for j in jobs:
            j.close()
    return results


def waves(sizes: list[int], limit: int) -> list[list[int]]:
    """Consecutive groups of the indices of `sizes` whose sizes sum to at most `limit` (a group
    of one may exceed it): jobs run a wave at a time, so the state held between passes (each
    PCA's range basis, the per-view results awaiting their reduction) stays bounded however
    many subsets a file has."""
    out, cur, total = [], [], 0
    for i, n in enumerate(sizes):
        if cur and total + n > limit:
            out.append(cur)
            cur, total = [], 0
        cur.append(i)
        total += n
    return out + [cur] if cur else out


def wave_views() -> int:
    """Views in flight per wave: 4 per thread of the active scheduler, at least 16."""
    client = _client()
    threads = sum(client.nthreads().values()) if client is not None else (os.cpu_count() or 1)
    return max(16, 4 * threads)


def reads(p: Pass) -> int:
    """View reads a pass counts for (its progress weight)."""
    return p.weight if p.reader is None else len(p.views)


def run_serial(job: Job):
    """Run `job` in this process, view after view, reducing as results arrive."""
    with one_blas_thread():
        return _run_serial(job)


def _run_serial(job):
    try:
        return _serial_rounds(job)
    except BaseException:
        job.close()
        raise


def _serial_rounds(job):
    try:
        req = next(job)
        while True:
            got = []
            for p in req:
                acc, outs = None, []
                for j, v in enumerate(p.views):
                    out = _call(p.reader, v, p.kernel, p.shared, p.per[j] if p.per is not None else ())
                    if p.reduce is None:
                        outs.append(out)
                    else:
                        acc = out if acc is None else p.reduce(acc, out)
                got.append(outs if p.reduce is None else acc)
            req = job.send(got)
    except StopIteration as e:
        return e.value


def _graph(p: Pass, n: int, stage: int):
    """Delayed result of pass `p` (number n of round `stage`)."""
    from dask import delayed
    shared = tuple(delayed(s, pure=True) if isinstance(s, np.ndarray) and s.nbytes > 1 << 16 else s
                   for s in p.shared)
    per = p.per if p.per is not None else [()] * len(p.views)
    parts = [delayed(_task, pure=False)(p.reader, v, p.kernel, shared, per[j],
                                        dask_key_name=f"{_KEY}-{stage}-{n}-{j}-w{reads(p) if p.reader is None else 1}")
             for j, v in enumerate(p.views)]
    if p.reduce is None:
        return delayed(list, pure=True)(parts)
    level = 0
    while len(parts) > 1:
        parts = [delayed(_reduce_many, pure=True)(p.reduce, *parts[i:i + FAN_IN],
                                                  dask_key_name=f"mi-btf-sum-{stage}-{n}-{level}-{i}")
                 for i in range(0, len(parts), FAN_IN)]
        level += 1
    return parts[0]


_STAGE = iter(range(1 << 62))
_STAGE_LOCK = threading.Lock()


def run(job: Job, progress=None):
    """Run `job` with Dask: each round's passes as one graph on the active scheduler.
    `progress`: a :class:`Progress` (or None) that counts the view reads."""
    import dask
    with one_blas_thread():
        return _run(job, progress, dask)


def _run(job, progress, dask):
    try:
        return _rounds(job, progress, dask)
    except BaseException:
        job.close()                             # its finally blocks (temporary folders) run now
        raise


def _rounds(job, progress, dask):
    try:
        req = next(job)
        while True:
            with _STAGE_LOCK:
                stage = next(_STAGE)
            graphs = [_graph(p, n, stage) for n, p in enumerate(req)]
            with (progress.local() if progress else contextlib.nullcontext()):
                got = list(dask.compute(*graphs))
            req = job.send(got)
    except StopIteration as e:
        return e.value


# ---- progress and scheduler ---------------------------------------------------------------

@dataclass
class Progress:
    """A tqdm bar of view reads, fed by the local scheduler (a Dask callback) or by the
    workers of a cluster (events on :data:`TOPIC`)."""

    total: int
    desc: str = "compress"
    enabled: bool = True
    bar: Any = field(default=None, init=False)

    def __enter__(self):
        from tqdm import tqdm
        self.bar = tqdm(total=self.total, desc=self.desc, unit="view", disable=not self.enabled, leave=False)
        self._lock = threading.Lock()
        client = _client()
        if client is not None:
            client.subscribe_topic(TOPIC, lambda event: self.tick(1))
            self._client = client
        return self

    def __exit__(self, *exc):
        if getattr(self, "_client", None) is not None:
            with contextlib.suppress(Exception):
                self._client.unsubscribe_topic(TOPIC)
        self.bar.close()

    def expect(self, n: int):
        """n more view reads to come than the bar's total counted."""
        with self._lock:
            self.bar.total += n
            self.bar.refresh()

    def tick(self, n: int):
        with self._lock:
            self.bar.update(n)

    def local(self):
        """A Dask callback counting finished view reads on the local schedulers."""
        from dask.callbacks import Callback
        prog = self

        class _Count(Callback):
            def _posttask(self, key, result, dsk, state, worker_id):
                if isinstance(key, str) and key.startswith(_KEY):
                    prog.tick(int(key.rsplit("-w", 1)[1]))
        return _Count()


def _client():
    """The active dask.distributed client, or None (the local scheduler)."""
    try:
        from distributed import get_client
        return get_client()
    except (ImportError, ValueError):
        return None


def _refused_at_once(address: str) -> None:
    """For a ``tcp://host:port`` address, one plain TCP connect first, so that a port where
    nothing listens is refused at once (ConnectionRefusedError) instead of after the
    client's 10 s of retries; any other outcome is left to the client."""
    import socket
    from urllib.parse import urlsplit
    try:
        u = urlsplit(address)
        host, port = u.hostname, u.port
    except ValueError:
        return
    if u.scheme != "tcp" or not host or port is None:
        return
    try:
        socket.create_connection((host, port), timeout=10).close()
    except ConnectionRefusedError:
        raise
    except OSError:
        pass


@contextlib.contextmanager
def connect(address: str | None):
    """Run the passes inside on the dask.distributed scheduler at `address` (e.g.
    ``tcp://10.0.0.5:8786``); None: the local threaded scheduler."""
    if address is None:
        yield None
        return
    from distributed import Client
    try:
        _refused_at_once(address)
        client = Client(address, timeout="10s", set_as_default=True)
    except (OSError, TimeoutError) as e:
        raise OSError(f"--scheduler {address}: no Dask scheduler answers there ({e})") from None
    try:
        yield client
    finally:
        client.close()
