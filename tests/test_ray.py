"""The Ray executor on one local cluster (2 CPUs, 1 logical GPU) shared by the module.

Same manifests as the process pool, same failure reasons, model actors that
load once, a Ray worker killed mid-run, a driver killed mid-run.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import glob_rows, load_npy, runner, save_tiny_dinov3, stable

ray = pytest.importorskip("ray", reason="Ray is not installed: pip install 'volsurf[ray]' (CI installs it)")

from pipeline.config import load_domain  # noqa: E402
from pipeline.registry import STAGES  # noqa: E402
from pipeline.runner import Runner, RunOptions  # noqa: E402

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
#: Columns that measure time or place, not results.
TIMING = ("duration_s", "peak_rss_mb", "run_id", "finished_at", "seconds_per_view", "tier_seconds")
SMALL = {
    "primitives": (
        "ingest.count=3",
        "render.views=3",
        "render.width=96",
        "render.height=72",
        "reconstruct.backend=depth",
        "reconstruct.n_min=100",
    ),
    "corals": (
        "ingest.count=2",
        "render.views=3",
        "render.width=96",
        "render.height=72",
        "reconstruct.backend=hull",
        "reconstruct.n_min=100",
        "reconstruct.hull_max_level=6",
    ),
}
BAD = "hang = [1]\nhog = [2]\ncrash = [3]\nraise_ = [4]\nreject = [5]\n"


@pytest.fixture(scope="module")
def cluster():
    """One local Ray cluster for the module; its workers import this checkout and tests/."""
    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join([str(REPO), str(HERE)] + ([old] if old else []))
    ray.init(num_cpus=2, num_gpus=1, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()
    if old is None:
        os.environ.pop("PYTHONPATH", None)
    else:
        os.environ["PYTHONPATH"] = old


def _nan_free(v):
    return "NaN" if isinstance(v, float) and v != v else v


#: Columns that depend on the executor, not the result: timings, and ``warnings`` (the process pool adds
#: each worker's stderr tail; Ray's workers log theirs to Ray).
EXECUTOR_COLUMNS = (*TIMING, "warnings")


def _stable(rows):
    """Rows without timing and warning columns (NaN made comparable), sorted by asset and view."""
    return sorted(
        ({k: _nan_free(v) for k, v in r.items() if k not in EXECUTOR_COLUMNS} for r in rows),
        key=lambda r: (r["asset_id"], r.get("view")),
    )


def _domain_runner(domain, out, executor, *extra):
    cfg = load_domain(domain, STAGES, SMALL[domain] + extra + (f"runner.executor={executor}",))
    return Runner(cfg, out, options=RunOptions(workers=2, quiet=True))


@pytest.fixture(scope="module")
def both(cluster, tmp_path_factory):
    """Corals (files from a source folder) down to reconstruct, on the process pool and on Ray. Primitives
    (a generator) on Ray equal the pool's in ``test_object_store_ray`` (on a bucket), so they are not run
    here too."""
    out = {}
    for executor in ("process", "ray"):
        root = tmp_path_factory.mktemp(executor)
        runs = []
        for domain in ("corals",):
            r = _domain_runner(domain, root, executor)
            r.run([s.name for s in STAGES if s.name != "features"])
            runs.append(r)
        out[executor] = runs
    return out


def test_same_manifests_as_the_process_pool(both):
    for pool, rayr in zip(both["process"], both["ray"], strict=False):
        for st in [s.name for s in STAGES if s.name != "features"]:
            a, b = _stable(glob_rows(pool.manifest_dir(st))), _stable(glob_rows(rayr.manifest_dir(st)))
            assert a == b, (pool.domain.name, st)
        views_a = _stable(glob_rows(pool.table_dir("views")))
        assert views_a and views_a == _stable(glob_rows(rayr.table_dir("views")))
        assert rayr.results["render"].counts["ok"] >= 1
    info = rayr.extra_info
    assert info["executor"]["render"]["ray_version"] == ray.__version__
    assert all(n["shared"] for n in info["preflight"]["render"]["ray_nodes"])
    assert "backend" in info["preflight"]["render"]  # the render self-test ran on the node
    import json

    run = json.loads((rayr.root / "runs" / f"{rayr.run_id}.json").read_text())
    assert run["packages"]["ray"] == ray.__version__


def _by_index(r):
    ingest = {row["asset_id"]: int(row["source_path"].split(":")[1]) for row in glob_rows(r.manifest_dir("ingest"))}
    return {ingest[row["asset_id"]]: row for row in glob_rows(r.manifest_dir("probe"))}


@pytest.mark.parametrize(
    "actor", [False, pytest.param(True, marks=pytest.mark.long)], ids=["tasks", "actors"]
)  # actors: 19 s, long
def test_bad_assets_give_the_process_pool_reasons(cluster, probe_preset, tmp_path, actor):
    preset = probe_preset(
        count=8,
        runner='timeout_s = 8.0\nmemory_mb = 600\nexecutor = "ray"\n[runner.ray]\nactors = 1\n',
        probe=BAD + f"actor = {str(actor).lower()}\n",
    )
    r = runner(preset, tmp_path / "out", workers=2)
    r.run(["ingest", "probe"])
    rows = _by_index(r)
    assert len(rows) == 8
    assert (rows[1]["status"], rows[1]["reason"]) == ("failed", "timeout")
    assert (rows[2]["status"], rows[2]["reason"]) == ("failed", "out_of_memory")
    assert (rows[3]["status"], rows[3]["reason"]) == ("failed", "worker_crashed")
    assert "SIGABRT" in rows[3]["error"]
    assert (rows[4]["status"], rows[4]["reason"]) == ("failed", "exception")
    assert "ValueError: probe asked to raise" in rows[4]["error"]
    assert (rows[5]["status"], rows[5]["reason"]) == ("rejected", "probe_reject")
    assert all(rows[i]["status"] == "ok" for i in (0, 6, 7))
    info = r.extra_info["executor"]["probe"]
    if actor:
        assert info["actors"] == 1 and info["actors_replaced"] == 2  # the hang's and the crash's
    else:
        assert "actors" not in info
    assert not list((r.root / "artifacts" / "probe").glob(".tmp-*"))


def test_model_actor_loads_once_and_matches_in_process(both, tmp_path_factory):
    pytest.importorskip("transformers")
    pytest.importorskip("torch")
    model = save_tiny_dinov3(tmp_path_factory.mktemp("tiny-dinov3"))
    args = (f"features.model={model}", "features.image_size=64", "runner.ray.actors=1", "features.device=cpu")
    got = {}
    for executor, base in (("process", both["process"][0]), ("ray", both["ray"][0])):
        name = base.domain.name  # the fixture's rendered domain
        cfg_d = load_domain(name, STAGES, SMALL[name] + args + (f"runner.executor={executor}",))
        r = Runner(cfg_d, base.root.parent, options=RunOptions(workers=0 if executor == "process" else 2, quiet=True))
        r.run(["features"])
        rows = r.current_rows("features")
        assert rows and all(x["status"] == "ok" for x in rows.values())
        got[executor] = {a: load_npy(r.root / x["artifacts"][0]) for a, x in rows.items()}
        if executor == "ray":
            info = r.extra_info["executor"]["features"]
            assert info["actors"] == 1 and len(rows) >= 2
            # the actor's (logical) GPU is the EGL device and torch's
            assert info["checks"][0]["gpu_ids"] == ["0"] and info["checks"][0]["egl_device"] == "0"
            # one load in the one actor, for every asset it served
            assert info["model_loads"] == [{repr(("features", str(model), "cpu")): 1}]
    assert got["process"].keys() == got["ray"].keys()
    for a in got["process"]:
        assert np.array_equal(got["process"][a], got["ray"][a])


@pytest.mark.parametrize("actor", [False, pytest.param(True, marks=pytest.mark.long)], ids=["tasks", "actors"])
def test_rows_carry_the_task_warnings_and_stderr(cluster, probe_preset, tmp_path, actor):
    preset = probe_preset(
        count=3,
        runner='executor = "ray"\n[runner.ray]\nactors = 1\n',
        probe=f"warn = [0, 2]\nreject = [2]\nactor = {str(actor).lower()}\n",
    )
    r = runner(preset, tmp_path / "out", workers=2)
    r.run(["ingest", "probe"])
    rows = _by_index(r)
    assert rows[0]["status"] == "ok" and rows[2]["status"] == "rejected"
    for i in (0, 2):  # the stage's own warning, then its worker's stderr during that task only
        assert rows[i]["warnings"] == [
            f"UserWarning: probe warns about asset {i}",
            f"stderr: probe stderr line of asset {i}",
        ], rows[i]
    assert rows[1]["warnings"] is None


def _ray_workers_running(name: str) -> list[int]:
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if (d / "cmdline").read_bytes().startswith(f"ray::{name}".encode()):
                    pids.append(int(d.name))
            except OSError:
                pass
    return pids


def test_killing_a_ray_worker_mid_run(cluster, probe_preset, tmp_path):
    preset = probe_preset(count=8, runner='executor = "ray"\n', probe="sleep_s = 0.6\n")
    r = runner(preset, tmp_path / "out", workers=2)
    r.run(["ingest"])
    killed = []

    def kill_one():
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not killed:
            pids = _ray_workers_running("run_one")
            if pids and r.results.get("probe") and sum(r.results["probe"].counts.values()) >= 2:
                os.kill(pids[0], signal.SIGKILL)
                killed.append(pids[0])
            time.sleep(0.05)

    t = threading.Thread(target=kill_one)
    t.start()
    r.run(["probe"])
    t.join()
    assert killed, "no Ray worker was running a task to kill"
    rows = glob_rows(r.manifest_dir("probe"))
    assert len(rows) == 8
    statuses = sorted((x["status"], x["reason"]) for x in rows)
    assert statuses.count(("ok", None)) >= 7 and set(statuses) <= {("ok", None), ("failed", "worker_crashed")}
    # the next run retries what the kill failed
    r2 = runner(preset, tmp_path / "out", workers=2)
    r2.run(["probe"])
    assert r2.results["probe"].skipped + r2.results["probe"].counts["ok"] == 8


def _parts(folder: Path) -> int:
    return len(list(folder.glob("part-*.parquet"))) if folder.is_dir() else 0


@pytest.mark.long
def test_killing_the_driver_then_rerunning_resumes(cluster, probe_preset, tmp_path):
    preset = probe_preset(count=10, runner='flush_rows = 1\nexecutor = "ray"\n', probe="sleep_s = 0.4\n")
    script = HERE / "run_probe.py"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), str(HERE)]), "RAY_ADDRESS": cluster}
    clean = tmp_path / "clean"
    subprocess.run([sys.executable, str(script), str(preset), str(clean), "0"], check=True, env=env, timeout=300)
    crashed = tmp_path / "crashed"
    cmd = [sys.executable, str(script), str(preset), str(crashed), "2", "ray"]
    proc = subprocess.Popen(cmd, env=env, start_new_session=True)
    probe_dir = crashed / "probe_domain" / "manifests" / "probe"
    deadline = time.monotonic() + 180
    while _parts(probe_dir) < 3 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    assert proc.poll() is None, "run finished before it could be killed"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert 3 <= len(glob_rows(probe_dir)) < 10
    subprocess.run(cmd, check=True, env=env, timeout=300)
    for stage in ("ingest", "probe"):
        a = glob_rows(clean / "probe_domain" / "manifests" / stage)
        b = glob_rows(crashed / "probe_domain" / "manifests" / stage)
        assert len(b) == len({x["asset_id"] for x in b}) == 10
        assert stable(a) == stable(b)
    assert [p for p in crashed.rglob("*") if p.name.startswith(".tmp-")] == []


def test_a_task_more_than_any_node_offers_is_a_config_error(cluster, probe_preset, tmp_path):
    from pipeline.executors.ray import ClusterError, node_check

    preset = probe_preset(count=2, runner='executor = "ray"\n[runner.ray]\ntask_memory_mb = 100000000\n')
    with pytest.raises(ClusterError, match=r"runner\.ray\.task_memory_mb"):
        runner(preset, tmp_path / "out", workers=2).run(["ingest"])
    # a node that reads another token at the output path does not share the folder
    token = tmp_path / "token"
    token.write_text("a")
    check = ray.remote(node_check)
    assert ray.get(check.remote("stages.ingest:STAGE", None, str(token), "a", False))["shared"] is True
    assert ray.get(check.remote("stages.ingest:STAGE", None, str(token), "b", False))["shared"] is False
    assert ray.get(check.remote("stages.ingest:STAGE", None, str(tmp_path / "absent"), "a", False))["shared"] is False


def test_an_unreachable_cluster_is_a_config_error_naming_the_fix(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("RAY_ADDRESS", None)
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "pipeline.cli",
            "ingest",
            "--domain",
            "primitives",
            "--out",
            str(tmp_path),
            "--executor",
            "ray",
            "--ray-address",
            "127.0.0.1:1",
            "-q",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
        cwd=REPO,
    )
    assert res.returncode == 2, res.stderr
    assert "ray start --head" in res.stderr


# ---------------------------------------------------------------- slots (issue 27)
#: Seconds two tasks' intervals may seem to overlap when they ran one after the other (the driver
#: stamps finished_at when it files a row, a little after the worker ended).
OVERLAP_SLACK_S = 0.15


def _cluster_memory_mb() -> float:
    return ray.cluster_resources()["memory"] / 2**20


def _intervals(rows) -> list[tuple[float, float]]:
    ends = [(r["finished_at"].timestamp(), r["duration_s"]) for r in rows]
    return sorted((end - d, end) for end, d in ends)


def _most_at_once(rows) -> int:
    """The most tasks running at one moment, each task's first OVERLAP_SLACK_S left out."""
    iv = [(s + OVERLAP_SLACK_S, e) for s, e in _intervals(rows) if s + OVERLAP_SLACK_S < e]
    return max((sum(1 for s, e in iv if s <= t < e) for t, _ in iv), default=0)


def test_slots_come_from_cpus_not_the_memory_cap(cluster, probe_preset, tmp_path):
    # a cap of 60% of the cluster's memory: reserved per task (as before) it allowed one task at a time
    cap = int(_cluster_memory_mb() * 0.6)
    preset = probe_preset(count=4, runner=f'memory_mb = {cap}\nexecutor = "ray"\n', probe="sleep_s = 0.5\n")
    r = runner(preset, tmp_path / "out", workers=2)
    r.run(["ingest", "probe"])
    res = r.results["probe"]
    assert res.counts["ok"] == 4
    assert (res.slots, res.slots_limited_by) == (2, "cpu")
    info = r.extra_info["executor"]["probe"]
    assert info["task_slots"] == 2 and info["task_memory_mb"] < cap
    assert info["measured_peak_mb"] > 0 and info["task_memory_mb"] >= info["measured_peak_mb"]
    assert "notes" not in r.extra_info
    assert _most_at_once(glob_rows(r.manifest_dir("probe"))) == 2


def test_memory_limited_slots_say_so_once(cluster, probe_preset, tmp_path, capfd):
    reserve = int(_cluster_memory_mb() * 0.6)  # one task fits, two CPUs
    preset = probe_preset(count=3, runner=f'executor = "ray"\n[runner.ray]\ntask_memory_mb = {reserve}\n')
    r = runner(preset, tmp_path / "out", workers=2)
    r.run(["ingest", "probe"])
    err = capfd.readouterr().err
    assert err.count("note: ") == 1, err  # two stages limited, said once
    note = r.extra_info["notes"]
    assert len(note) == 1 and "stage ingest to 1 task(s) at a time, not 2" in note[0]
    assert f"each task reserves {reserve} MiB" in note[0] and "runner.ray.task_memory_mb=" in note[0]
    assert "ray start --memory" in note[0]
    for stage in ("ingest", "probe"):
        assert (r.results[stage].slots, r.results[stage].slots_limited_by) == (1, "memory")
    import json

    run = json.loads((r.root / "runs" / f"{r.run_id}.json").read_text())
    assert run["stages"]["probe"]["slots"] == 1 and run["notes"] == note
    assert "runner.ray.task_memory_mb" in (r.root / "runs" / f"{r.run_id}.log").read_text()


def test_workers_caps_the_slots_of_a_cluster(cluster, probe_preset, tmp_path):
    preset = probe_preset(count=4, runner='executor = "ray"\n', probe="sleep_s = 0.4\n")
    r = runner(preset, tmp_path / "out", workers=1)
    r.run(["ingest", "probe"])
    assert (r.results["probe"].slots, r.results["probe"].slots_limited_by) == (1, "workers")
    assert r.extra_info["executor"]["probe"]["cluster"]["CPU"] == 2
    assert _most_at_once(glob_rows(r.manifest_dir("probe"))) == 1


def test_workers_1_on_a_local_instance_gives_it_one_cpu(tmp_path):
    import json

    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("RAY_ADDRESS", None)
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "pipeline.cli",
            "ingest",
            "--domain",
            "primitives",
            "--out",
            str(tmp_path),
            "--set",
            "ingest.count=3",
            "--executor",
            "ray",
            "--workers",
            "1",
            "-q",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
        cwd=REPO,
    )
    assert res.returncode == 0, res.stderr
    assert any(ln.split("│")[7].strip() == "1" for ln in res.stdout.splitlines() if ln.strip().startswith("ingest"))
    (run,) = (tmp_path / "primitives" / "runs").glob("*.json")
    info = json.loads(run.read_text())
    assert info["stages"]["ingest"]["slots"] == 1
    assert info["executor"]["ingest"]["cluster"]["CPU"] == 1
    assert _most_at_once(glob_rows(tmp_path / "primitives" / "manifests" / "ingest")) <= 1


def test_the_cli_on_a_cluster_with_the_default_config_uses_its_cpus(cluster, tmp_path):
    # the case: a separate cluster process (this test's), its address passed to the CLI, the memory
    # the machine has free, no runner settings: as many slots as CPUs unless memory is short, and then it says so
    import json

    from pipeline.executors.ray_slots import DEFAULT_TASK_MEMORY_MB

    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("RAY_ADDRESS", None)
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "pipeline.cli",
            "ingest",
            "--domain",
            "primitives",
            "--out",
            str(tmp_path),
            "--set",
            "ingest.count=3",
            "--executor",
            "ray",
            "--ray-address",
            cluster,
            "-q",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
        cwd=REPO,
    )
    assert res.returncode == 0, res.stderr
    (run,) = (tmp_path / "primitives" / "runs").glob("*.json")
    st = json.loads(run.read_text())["stages"]["ingest"]
    fits = int(_cluster_memory_mb() / DEFAULT_TASK_MEMORY_MB)
    if fits >= 2:
        assert (st["slots"], st["slots_limited_by"]) == (2, "cpu")
        assert "note: " not in res.stderr
    else:  # a machine with under 3 GB free
        assert (st["slots"], st["slots_limited_by"]) == (1, "memory")
        assert "note: Ray's memory limits stage ingest to 1 task(s) at a time, not 2" in res.stderr
