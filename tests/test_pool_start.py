"""Starting work fast: a command imports no geometry library it does not run (``stages.lazy``), and the
process pool's workers fork from a server that imported them once, yet run in the driver's world as it is
when they start (``pipeline.executors.local``). The speed itself is measured in ``bench/scale.py``."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest
from helpers import runner

from pipeline.executors import local
from pipeline.executors.base import THREAD_VARS


def test_the_cli_imports_no_geometry_library_until_a_stage_runs():
    code = (
        "import sys, pipeline.cli\n"
        "real = lambda n: type(sys.modules.get(n)).__name__ == 'module'\n"
        "print(real('trimesh'), 'networkx' in sys.modules, real('scipy.spatial'))\n"
        "from stages.geometry.sphere import minimum_sphere\n"
        "import numpy as np\n"
        "minimum_sphere(np.random.default_rng(0).normal(size=(50, 3)))\n"  # first use loads scipy.spatial
        "print(real('scipy.spatial'))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False", "False", "True"], out


def test_pool_workers_fork_preloaded_with_the_drivers_environment(probe_preset, tmp_path, monkeypatch):
    local.prestart()  # the fork server runs from here on (it may have been started by an earlier test)
    server = local.context()
    monkeypatch.setenv("VOLSURF_PROBE_ENV", "set after the server started")
    monkeypatch.chdir(tmp_path)
    r = runner(probe_preset(count=2, probe="report = true\nviews = 0"), tmp_path / "out", workers=1)
    r.run(["ingest", "probe"])
    reports = [row["warnings"][0] for row in r.current_rows("probe").values()]
    assert len(reports) == 2
    for text in reports:
        fields = dict(kv.split("=", 1) for kv in text.removeprefix("UserWarning: ").split("|"))
        assert fields["trimesh"] == "True", text  # imported before the asset: no asset pays for it
        assert fields["env"] == "set after the server started", text
        assert fields["cwd"] == str(tmp_path), text
        assert int(fields["ppid"]) not in (os.getpid(), 1), text  # a child of the fork server, not of the driver
    assert server.get_start_method() == "forkserver"


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs 2 CPUs: one worker a CPU")
def test_pool_workers_run_blas_on_their_share_of_the_cpus(probe_preset, tmp_path, monkeypatch):
    """The fork server loaded numpy's OpenBLAS sized for every core; a worker of a full pool (one a CPU)
    runs it on one thread, or two workers on two cores ran four BLAS threads."""
    for var in (*THREAD_VARS, "OPENBLAS_NUM_THREADS"):
        monkeypatch.delenv(var, raising=False)
    cpus = os.cpu_count()
    r = runner(probe_preset(count=cpus, probe="report = true\nviews = 0"), tmp_path / "out", workers=cpus)
    r.run(["ingest", "probe"])
    for row in r.current_rows("probe").values():
        fields = dict(kv.split("=", 1) for kv in row["warnings"][0].removeprefix("UserWarning: ").split("|"))
        assert fields["blas"] and set(fields["blas"].split(",")) == {"1"}, fields


@pytest.mark.skipif(not shutil.which("taskset") or (os.cpu_count() or 1) < 2, reason="needs taskset and 2 CPUs")
def test_default_workers_follow_the_cpus_the_process_may_use():
    """Under ``taskset -c 0`` (or a batch scheduler's cpuset) the pool defaults to one worker, not the
    machine's CPU count."""
    code = "from pipeline.config import _default_workers; print(_default_workers())"
    out = subprocess.run(["taskset", "-c", "0", sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["1"], out


def test_a_worker_that_dies_between_tasks_costs_no_asset(probe_preset, tmp_path, monkeypatch):
    """A worker gone before the driver hands it its next task (killed from outside, or a library's own
    thread crashing after the result was sent) gives the task back unstarted: it runs on a new worker,
    with no ``worker_crashed`` row and no attempt charged. Before, the broken pipe ended the whole run
    with exit code 1 and no message (click swallows EPIPE)."""
    spawn, killed = local.ProcessPool._spawn, []

    def spawn_one_dead(self):
        w = spawn(self)
        if not killed:  # the first worker dies before its first task, as if right after a result
            w.proc.kill()
            w.proc.join(10)
            killed.append(w.proc.exitcode)
        return w

    monkeypatch.setattr(local.ProcessPool, "_spawn", spawn_one_dead)
    r = runner(probe_preset(count=4, probe="views = 0"), tmp_path / "out", workers=2)
    r.run(["ingest", "probe"])
    assert killed == [-9]
    for stage in ("ingest", "probe"):
        rows = list(r.current_rows(stage).values())
        assert len(rows) == 4 and all(row["status"] == "ok" and row["attempts"] == 1 for row in rows), rows


def test_workers_that_always_die_before_a_task_stop_the_run_with_a_message(probe_preset, tmp_path, monkeypatch):
    spawn = local.ProcessPool._spawn

    def spawn_dead(self):
        w = spawn(self)
        w.proc.kill()
        w.proc.join(10)
        return w

    monkeypatch.setattr(local.ProcessPool, "_spawn", spawn_dead)
    with pytest.raises(RuntimeError, match="died before taking a task"):
        runner(probe_preset(count=2), tmp_path / "out", workers=1).run(["ingest"])
