"""What every executor shares: the task and outcome types, running one task here (:func:`execute`), and the
:class:`Executor` protocol a new engine implements."""

from __future__ import annotations

import ctypes
import dataclasses
import errno
import os
import re
import resource
import time
import traceback
import warnings
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from stages import artifacts
from stages.base import AssetInput, Rejected, StageFailure, artifact_path

#: Characters of a worker's stderr kept on a failed row, and of warnings (the stage's, then the stderr tail) on
#: every row (``warnings``).
STDERR_TAIL = 2000
#: stderr lines not kept as warnings: glog INFO lines (COLMAP's progress), ``I[yyyy]mmdd hh:mm:ss ...``.
_INFO_LINE = re.compile(r"^I\d{4,8} \d")


@dataclass
class Task:
    """One asset for one stage; everything picklable."""

    task_id: int
    stage_ref: str
    inp: AssetInput
    cfg: object
    seed: int
    out_dir: str
    #: ``artifacts.layout``: ``files`` (``out_dir`` a folder) or ``packed`` (``out_dir`` the pack's
    #: temporary name; ``key`` its ``.key`` member). The runner always passes the domain's (packed by
    #: default); a task built by hand writes a folder.
    layout: str = "files"
    key: str = ""
    #: The object (``s3://...``) the worker uploads its finished pack to itself, then removes ``out_dir``:
    #: set by the runner on a bucket output when the executor's workers run on other machines (Ray,
    #: ``uploads``), so no pack passes through the driver's disk; ``out_dir`` is then empty and the
    #: worker picks its own (:func:`on_node`). Empty: the runner places ``out_dir``.
    dest: str = ""


@dataclass
class Outcome:
    """What happened to a task."""

    task_id: int
    status: str
    reason: str | None = None
    error: str | None = None
    columns: dict = field(default_factory=dict)
    artifacts: list = field(default_factory=list)
    tables: dict = field(default_factory=dict)
    duration_s: float = 0.0
    peak_rss_mb: float | None = None
    warnings: list[str] | None = None


def _reset_peak_rss() -> None:
    # Writing 5 to clear_refs resets VmHWM (Linux >= 4.0) so the peak is per task.
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        pass


def _peak_rss_mb() -> float | None:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    try:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    except (OSError, ValueError):
        return None


#: Reasons of a task that could not write because the output is full or read-only: the runner stops the
#: run on them and records no row (the asset is not charged an attempt).
OUTPUT_FULL, OUTPUT_READ_ONLY, OUTPUT_DENIED = "output_full", "output_read_only", "output_denied"
_OUTPUT_ERRNOS = {errno.ENOSPC: OUTPUT_FULL, errno.EDQUOT: OUTPUT_FULL, errno.EROFS: OUTPUT_READ_ONLY}
#: errno of a write refused by permissions: the output's fault only while artifacts are written (a stage
#: reading an unreadable source file gets the same errno, and that is the asset's own failed row).
_DENIED_ERRNOS = {errno.EACCES: OUTPUT_DENIED, errno.EPERM: OUTPUT_DENIED}


#: Staging folders this worker process has swept of killed writers' temporaries (once a process each).
_SWEPT: set = set()


def on_node(task: Task) -> Task:
    """``task`` writing into this machine's own staging folder when it uploads its pack itself and has no
    ``out_dir`` (``task.dest``, a bucket output on Ray): ``$TMPDIR/volsurf-staging/<hash of the output>/
    <stage>/`` of this worker (:func:`manifests.remote.staging`), under a temporary name this process
    owns, so what a killed worker left there is swept by the next worker on the machine (the folder is
    swept once per process). Other tasks unchanged."""
    if not task.dest or task.out_dir:
        return task
    from manifests import io as mio
    from manifests import remote

    dest = remote.ObjectPath(task.dest)  # <domain root>/artifacts/<stage>/<asset_id>~<key16>~<run_id>.zip
    folder = remote.staging(dest.parent.parent.parent, dest.parent.name)
    folder.mkdir(parents=True, exist_ok=True)
    if folder not in _SWEPT:
        mio.sweep_orphans(folder)
        _SWEPT.add(folder)
    return dataclasses.replace(task, out_dir=str(folder / mio.tmp_name(dest.name)))


def execute(task: Task) -> Outcome:
    """Run one task here and now; never raises for a stage's own error."""
    from pipeline.registry import resolve_ref

    task = on_node(task)
    _reset_peak_rss()
    t0 = time.perf_counter()
    out = Outcome(task_id=task.task_id, status="ok")
    caught = warnings.catch_warnings(record=True)
    seen = caught.__enter__()
    warnings.simplefilter("always")
    writing = False
    try:
        stage = resolve_ref(task.stage_ref)
        with artifacts.task_scratch():  # upstream folders unpacked for this task, removed after it
            result = stage.run(task.inp, task.cfg, np.random.default_rng(task.seed))
            writing = True  # an EACCES/EPERM from here on is the output's fault, not the asset's
            if task.layout == "packed" and result.artifacts:
                write_pack(Path(task.out_dir), result.artifacts, task.key)
            else:
                out_dir = Path(task.out_dir)
                with artifacts.batch_sync():  # durable before the runner renames the folder into place
                    for name, writer in sorted(result.artifacts.items()):
                        path = artifact_path(out_dir, name)
                        path.parent.mkdir(parents=True, exist_ok=True)
                        writer(path)
                        if not path.exists():
                            raise RuntimeError(f"artifact writer for {name!r} wrote nothing")
            writing = False
        out.columns = dict(result.columns)
        out.artifacts = sorted(result.artifacts)
        out.tables = dict(result.tables)
    except Rejected as exc:
        out.status, out.reason, out.error, out.columns = "rejected", exc.reason, exc.message or None, dict(exc.columns)
    except StageFailure as exc:
        out.status, out.reason, out.error, out.columns = "failed", exc.reason, exc.message or None, dict(exc.columns)
    except MemoryError as exc:
        out.status, out.reason, out.error = "failed", "out_of_memory", f"MemoryError: {exc}"
    except OSError as exc:
        faults = {**_OUTPUT_ERRNOS, **(_DENIED_ERRNOS if writing else {})}
        if exc.errno not in faults:
            tb = traceback.format_exc(limit=6)
            out.status, out.reason = "failed", "exception"
            out.error = f"{type(exc).__name__}: {exc}\n{tb[-STDERR_TAIL:]}"
        else:
            out.status, out.reason, out.error = "failed", faults[exc.errno], str(exc)
    except Exception as exc:  # noqa: BLE001 - any other bug or tool error becomes a failed row
        tb = traceback.format_exc(limit=6)
        out.status, out.reason, out.error = "failed", "exception", f"{type(exc).__name__}: {exc}\n{tb[-STDERR_TAIL:]}"
    finally:
        caught.__exit__(None, None, None)
    if task.dest:
        _upload_pack(task, out)
    # a stage's own ``warnings`` column (ingest's) joins the common column, with what it warned
    own = out.columns.pop("warnings", None) or []
    out.warnings = add_warnings(list(own), [f"{w.category.__name__}: {w.message}" for w in seen])
    out.duration_s = time.perf_counter() - t0
    out.peak_rss_mb = _peak_rss_mb()
    return out


def _upload_pack(task: Task, out: Outcome) -> None:
    """Publish an ok task's pack at ``task.dest`` (one exclusive upload to the pack's unique name, as the
    driver does for the process pool), then remove the local pack whatever happened. The row the driver writes
    afterwards is the commit (docs/storage.md, "Object storage"). A failed upload fails the asset
    (``artifact_write``), as it does when the driver uploads."""
    from manifests import remote, store

    local = Path(task.out_dir)
    try:
        if out.status == "ok" and out.artifacts:
            remote.upload(local, remote.ObjectPath(task.dest), exclusive=True)
    except Exception as exc:  # noqa: BLE001 - the store's own errors (botocore's) are not all OSErrors
        out.status, out.reason, out.columns, out.artifacts, out.tables = "failed", "artifact_write", {}, [], {}
        out.error = f"upload to {task.dest} failed ({type(exc).__name__}: {exc}); {remote.CREDENTIALS_FIX}"
    finally:
        store.remove(local)


def write_pack(pack: Path, writers: dict, key: str) -> None:
    """Write an asset's artifacts as the members of one pack at ``pack`` (a temporary name), in name
    order, then its ``.key``; fsynced. A writer that writes a file itself (not through
    :mod:`stages.artifacts`) has its file taken into the pack."""
    from manifests import store

    base = pack.with_name(pack.name + ".d")  # where such a writer's file lands first
    try:
        with artifacts.packing(pack, base) as pw:
            for name, writer in sorted(writers.items()):
                path = artifact_path(base, name)
                path.parent.mkdir(parents=True, exist_ok=True)  # for a writer that writes a file itself
                writer(path)
                if name not in pw.names:
                    if not path.is_file():
                        raise RuntimeError(f"artifact writer for {name!r} wrote nothing")
                    pw.add_file(name, path)
            pw.add(store.KEY_NAME, (key + "\n").encode())
    finally:
        store.remove(base)


#: Environment variables that size native thread pools (libigl's parallel_for reads its own once).
THREAD_VARS = ("IGL_NUM_THREADS", "OMP_NUM_THREADS")


#: What a worker imports before its first asset, so no asset's clock pays for it: numpy, pyarrow, trimesh
#: with scipy (deferred in the driver by ``stages.lazy``) and every stage module. The pool's fork server
#: imports them once and forks each worker with them loaded (a spawned worker took about a second a worker
#: and a command on the project's 2-core machine, ``bench/scale.py``); a Ray worker warms up with them.
PRELOAD = (
    "numpy",
    "pyarrow",
    "trimesh",
    "scipy.ndimage",
    "scipy.sparse.csgraph",
    "pipeline.executors.base",
    "pipeline.registry",
)


def preload() -> None:
    """Import :data:`PRELOAD` now, deferred imports included."""
    from stages.lazy import load

    for name in PRELOAD:
        load(name)


def usable_cpus() -> int:
    """The CPUs this process may run on: its affinity (``taskset``, a batch scheduler's cpuset), not the
    machine's count."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # no affinity call on this platform
        return max(1, (os.cpu_count() or 1))


def share_threads(threads: int) -> None:
    """Size this worker's native thread pools to its share of the CPUs, unless the user set them:
    N workers on N cores each running libigl on every core would spend CPU switching (measured:
    libigl's winding number runs on 2 threads of a 2-core machine by default).

    OpenBLAS sizes its pool from the environment once, when numpy or scipy loads it: in a worker forked
    from the pool's fork server (or a Ray worker warmed up before its first task) that was before this
    ran, so each loaded OpenBLAS is resized in place too (two workers on two cores each ran numpy's BLAS
    on two threads before, ``bench/scale.py``)."""
    for var in THREAD_VARS:
        os.environ.setdefault(var, str(max(1, int(threads))))
    wanted = os.environ.get("OPENBLAS_NUM_THREADS") or os.environ["OMP_NUM_THREADS"]
    if wanted.strip().isdigit() and int(wanted) > 0:
        for setter in _blas_functions("set"):
            setter(int(wanted))


#: Where an OpenBLAS build keeps its thread-pool size: numpy's and scipy's wheels each ship their own,
#: under a ``scipy_`` prefix, and the 64-bit-integer builds add a suffix (the names threadpoolctl tries).
BLAS_THREAD_FUNCTIONS = tuple(
    f"{prefix}openblas_{{verb}}_num_threads{suffix}" for prefix in ("", "scipy_") for suffix in ("", "64_", "_64")
)


def _blas_functions(verb: str) -> list:
    """The ``openblas_<verb>_num_threads`` function of each OpenBLAS loaded in this process (Linux)."""
    try:
        with open("/proc/self/maps") as fh:
            paths = sorted({p for p in (line.split(maxsplit=5)[-1].strip() for line in fh) if _is_openblas(p)})
    except OSError:
        return []
    found = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in BLAS_THREAD_FUNCTIONS:
            fn = getattr(lib, name.format(verb=verb), None)
            if fn is not None:
                found.append(fn)
                break
    return found


def _is_openblas(path: str) -> bool:
    name = os.path.basename(path).lower()
    return path.startswith("/") and "openblas" in name and ".so" in name


def blas_threads() -> list[int]:
    """The thread-pool size of each OpenBLAS loaded in this process ([] when none is)."""
    return [int(fn()) for fn in _blas_functions("get")]


class Executor(Protocol):
    """Where a stage function runs for each asset.

    ``run`` yields one :class:`Outcome` per task in completion order and never raises for a stage's own
    error; ``close`` stops everything it started. An engine that runs work on other machines also sets
    ``checks_nodes = True`` on its factory and implements ``preflight(stage, cfg, folder) -> dict`` (the
    runner then leaves the dependency and preflight checks to it: each node runs them). One whose workers
    cannot write where the driver reads sets ``uploads = True``: on a bucket output the runner then gives
    each task its pack's object (``Task.dest``), and the worker writes the pack on its own disk and uploads
    it (``execute`` does, from wherever ``out_dir`` points).
    """

    def run(self, tasks: Iterable[Task]) -> Iterator[Outcome]: ...

    def close(self) -> None: ...


def add_warnings(current: list[str] | None, more) -> list[str] | None:
    """``current`` and ``more`` warnings (repeats once), at most ``STDERR_TAIL`` characters in all; None when none."""
    items, size, cut = [], 0, 0
    for w in dict.fromkeys([*(current or []), *(str(m) for m in more if m)]):
        if size + len(w) > STDERR_TAIL:
            cut += 1
            continue
        items.append(w)
        size += len(w)
    return items + ([f"... ({cut} more warnings cut)"] if cut else []) or None


def stderr_warning(tail: str) -> list[str]:
    """A worker's stderr tail as a warning (``stderr: ...``), glog INFO lines dropped; [] when nothing is left."""
    lines = [line for line in tail.splitlines() if line.strip() and not _INFO_LINE.match(line)]
    return ["stderr: " + "\n".join(lines)[-(STDERR_TAIL - 8) :]] if lines else []
