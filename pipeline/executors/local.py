"""The executors on this machine: :class:`InProcess` (``--workers 0``, for debugging: no timeout or memory
cap) and :class:`ProcessPool`, which runs each task in a worker process and turns a crash, a hang
(``runner.timeout_s``) or a blown memory cap (``runner.memory_mb``) into a failed outcome while the other
tasks go on."""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import resource
import shutil
import signal
import sys
import tempfile
import time
from multiprocessing.connection import wait
from pathlib import Path

from pipeline.executors.base import (
    PRELOAD,
    STDERR_TAIL,
    Outcome,
    Task,
    add_warnings,
    execute,
    share_threads,
    stderr_warning,
    usable_cpus,
)

#: How often the pool looks at its workers' clocks and memory (seconds).
POLL_S = 0.05


class InProcess:
    """Run tasks one after another in this process."""

    slots = 1  # tasks at a time (the runner reports it)

    def run(self, tasks):
        for task in tasks:
            yield execute(task)

    def close(self):
        pass


def _die_with_parent() -> None:
    # Linux: get SIGKILL when the parent dies, so a killed run leaves no workers.
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _worker_main(conn, memory_mb: int, stderr_path: str, threads: int = 1, driver: dict | None = None) -> None:
    _die_with_parent()
    if driver is not None:  # a fork of the fork server: run in the driver's world as it is now, not the server's
        os.environ.clear()
        os.environ.update(driver["env"])
        sys.path[:] = driver["path"]
        os.chdir(driver["cwd"])
    share_threads(threads)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when to stop
    fd = os.open(stderr_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    os.dup2(fd, 2)
    if memory_mb > 0:
        # RLIMIT_DATA bounds heap and anonymous mappings: a runaway allocation
        # raises MemoryError inside the task instead of taking the machine.
        cap = int(memory_mb) << 20
        try:
            resource.setrlimit(resource.RLIMIT_DATA, (cap, cap))
        except (ValueError, OSError):
            pass
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        try:
            conn.send(execute(task))
        except (BrokenPipeError, OSError):
            return


def _rss_mb(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


def _tail(path: Path, offset: int) -> str:
    try:
        with open(path, "rb") as fh:
            fh.seek(max(offset, os.path.getsize(path) - STDERR_TAIL))
            return fh.read().decode("utf-8", "replace").strip()
    except OSError:
        return ""


def context():
    """The multiprocessing context of the pool: a fork server that preloads :data:`PRELOAD`.

    A fork server is a fresh, single-threaded interpreter (so forking it is safe, unlike forking the
    driver, whose pyarrow and progress threads run); it lives as long as this process and serves every
    pool it makes. Its children take the driver's environment, ``sys.path`` and working directory at the
    moment they start (``_worker_main``), as spawned workers did."""
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(list(PRELOAD))
    return ctx


def prestart(runner_cfg=None) -> None:
    """Start the fork server now: it imports :data:`PRELOAD` while this process loads its config and
    plans, so the first worker forks at once (``Runner.run`` calls it first thing)."""
    from multiprocessing import forkserver

    context()
    forkserver.ensure_running()


class _Worker:
    def __init__(self, ctx, index: int, memory_mb: int, log_dir: Path, threads: int = 1):
        self.stderr = log_dir / f"worker-{index}.stderr"
        parent, child = ctx.Pipe()
        self.conn = parent
        driver = {"env": dict(os.environ), "path": list(sys.path), "cwd": os.getcwd()}
        self.proc = ctx.Process(
            target=_worker_main, args=(child, memory_mb, str(self.stderr), threads, driver), daemon=True
        )
        self.proc.start()
        child.close()
        self.task: Task | None = None
        self.started = 0.0
        self.done = 0
        self.offset = 0

    def assign(self, task: Task) -> None:
        self.task, self.started = task, time.monotonic()
        self.offset = self.stderr.stat().st_size if self.stderr.exists() else 0
        self.conn.send(task)

    def kill(self) -> None:
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(5)
        self.conn.close()


#: Workers a slot may lose in a row before they take a task, before the pool gives up (``ProcessPool._give``).
LOST_HANDOFFS = 3
#: Prefix of a pool's folder of worker stderr logs in the temp folder (then the owner's pid).
WORKER_DIR_PREFIX = "volsurf-workers-"


def sweep_worker_dirs() -> None:
    """Remove worker log folders whose owning process is gone (killed before it could clean up)."""
    for p in Path(tempfile.gettempdir()).glob(f"{WORKER_DIR_PREFIX}*-*"):
        pid = p.name[len(WORKER_DIR_PREFIX) :].split("-", 1)[0]
        if not pid.isdigit():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            shutil.rmtree(p, ignore_errors=True)
        except (PermissionError, OverflowError):
            pass


class ProcessPool:
    """Run tasks in ``workers`` processes, isolating each asset.

    Parameters
    ----------
    workers : int
      Number of worker processes (>= 1).
    timeout_s : float
      Wall-clock limit per task; the worker is killed past it.
    memory_mb : int
      Memory cap per task: an allocation past it fails inside the task, and a
      worker whose resident memory still goes past it is killed.
    max_tasks_per_worker : int
      A worker is replaced after this many tasks (keeps memory flat).
    """

    def __init__(self, workers: int, timeout_s: float, memory_mb: int, max_tasks_per_worker: int = 200):
        self.n = max(1, int(workers))
        self.timeout_s = float(timeout_s)
        self.memory_mb = int(memory_mb)
        self.max_tasks = max(1, int(max_tasks_per_worker))
        self.ctx = context()
        sweep_worker_dirs()
        self.log_dir = Path(tempfile.mkdtemp(prefix=f"{WORKER_DIR_PREFIX}{os.getpid()}-"))
        self.workers: list[_Worker] = []
        self._spawned = 0
        self._lost = 0  # workers in a row that died before taking a task (``_give``)
        self.slots, self.slots_limited_by = self.n, "workers"  # tasks at a time (the runner reports it)

    def _spawn(self) -> _Worker:
        w = _Worker(self.ctx, self._spawned, self.memory_mb, self.log_dir, max(1, usable_cpus() // self.n))
        self._spawned += 1
        return w

    def _failed(self, w: _Worker, reason: str, error: str) -> Outcome:
        tail = _tail(w.stderr, w.offset)
        if tail:
            error = f"{error}\nstderr tail:\n{tail}"
        took = time.monotonic() - w.started
        return Outcome(
            task_id=w.task.task_id,
            status="failed",
            reason=reason,
            error=error,
            duration_s=took,
            warnings=add_warnings(None, stderr_warning(tail)),
        )

    def _give(self, w: _Worker, pending: list) -> None:
        """Send ``w`` the next pending task. A worker that died after its last result (a crash in a
        library's own thread, an outside kill) cannot take it: the task goes back unstarted and uncharged,
        and the worker is replaced (a broken pipe here would otherwise end the run, silently, in click)."""
        task = pending.pop()
        try:
            if not w.proc.is_alive():  # dead before it could read the task: it never started it
                raise BrokenPipeError(f"worker {w.proc.pid} exited ({w.proc.exitcode}) before its next task")
            w.assign(task)
            self._lost = 0
        except (BrokenPipeError, ConnectionError, EOFError, OSError) as exc:
            w.task = None
            pending.append(task)
            w.kill()
            self.workers.remove(w)
            self._lost += 1
            if self._lost > LOST_HANDOFFS * self.n:  # every new worker dies at once: say so, do not spin
                tail = _tail(w.stderr, 0)
                raise RuntimeError(
                    f"{self._lost} pool workers in a row died before taking a task ({exc})"
                    + (f"; last stderr:\n{tail}" if tail else "")
                ) from exc

    def run(self, tasks):
        pending = list(tasks)[::-1]
        self.slots = min(self.n, max(1, len(pending)))
        self.slots_limited_by = "workers" if self.slots == self.n else "assets"
        self.log_dir.mkdir(parents=True, exist_ok=True)
        try:
            while pending or any(w.task is not None for w in self.workers):
                while len(self.workers) < min(self.n, len(pending) + sum(w.task is not None for w in self.workers)):
                    self.workers.append(self._spawn())
                for w in [w for w in self.workers if w.task is None and pending]:
                    self._give(w, pending)
                busy = [w for w in self.workers if w.task is not None]
                ready = wait([w.conn for w in busy] + [w.proc.sentinel for w in busy], timeout=POLL_S)
                now = time.monotonic()
                for w in busy:
                    outcome, replace = None, False
                    if w.conn in ready or w.conn.poll():
                        try:
                            outcome = w.conn.recv()
                        except (EOFError, OSError):
                            outcome = None
                        if outcome is not None and now - w.started > self.timeout_s:
                            # past the limit by the time it came back: a timeout, whatever the poll's timing
                            outcome = self._failed(
                                w, "timeout", f"result after runner.timeout_s={self.timeout_s:g} s came too late"
                            )
                            w.task, w.done = None, w.done + 1
                        elif outcome is not None:
                            outcome.warnings = add_warnings(outcome.warnings, stderr_warning(_tail(w.stderr, w.offset)))
                            w.task, w.done = None, w.done + 1
                            replace = w.done >= self.max_tasks
                    if outcome is None and not w.proc.is_alive():
                        code = w.proc.exitcode
                        name = signal.Signals(-code).name if code is not None and code < 0 else f"exit code {code}"
                        outcome = self._failed(w, "worker_crashed", f"worker process died ({name})")
                        replace = True
                    elif outcome is None and now - w.started > self.timeout_s:
                        outcome = self._failed(w, "timeout", f"no result after runner.timeout_s={self.timeout_s:g} s")
                        replace = True
                    elif outcome is None and self.memory_mb > 0 and _rss_mb(w.proc.pid) > self.memory_mb:
                        outcome = self._failed(
                            w, "out_of_memory", f"resident memory above runner.memory_mb={self.memory_mb}"
                        )
                        replace = True
                    if replace:
                        if w.task is not None:
                            w.task = None
                        w.kill()
                        self.workers.remove(w)
                    elif outcome is not None and pending:
                        self._give(w, pending)  # the worker starts its next asset while the driver files this one
                    if outcome is not None:
                        yield outcome
        finally:
            self.close()

    def close(self) -> None:
        for w in self.workers:
            try:
                if w.task is None and w.proc.is_alive():
                    w.conn.send(None)
            except (BrokenPipeError, OSError):
                pass
        for w in self.workers:
            w.proc.join(1)
            w.kill()
        self.workers = []
        shutil.rmtree(self.log_dir, ignore_errors=True)


#: name → ``factory(workers, runner_cfg) -> executor``; the choices of ``runner.executor``.
