"""Backends and executors plug in by registration alone: a toy reconstruct
backend and a toy executor are added here without touching pipeline/runner.py
or stages/reconstruct/."""

from __future__ import annotations

import threading
import typing
from concurrent.futures import ThreadPoolExecutor, as_completed

import numpy as np
import pytest
from helpers import runner

from pipeline import executors
from pipeline.config import load_domain
from pipeline.registry import STAGES
from pipeline.runner import Runner, RunOptions
from stages import artifacts as art
from stages.reconstruct import BACKENDS, Backend, Prediction, register_backend

TOY_POINTS = 1000


def _fibonacci_sphere(n: int, radius: float) -> np.ndarray:
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = np.pi * (1 + 5**0.5) * i
    return radius * np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)


def _toy_predict(views, cfg, rng) -> Prediction:
    """Points on the unit-diameter sphere, offset by the mean camera position: the
    aggregation recentres them, so what lands on disk is the sphere itself."""
    offset = np.mean([v.c2w[:3, 3] for v in views], axis=0)
    p = _fibonacci_sphere(TOY_POINTS, 0.5) + offset
    n = len(p)
    conf = np.linspace(0.5, 1.0, n)
    return Prediction(p, conf, np.ones(n, bool), np.zeros(n, bool), np.full(n, -1), model_revision="toy-1")


def test_a_toy_reconstruct_backend_plugs_in_by_registration(tmp_path, monkeypatch):
    monkeypatch.setitem(BACKENDS, "toy", None)  # restored after the test
    register_backend(Backend(name="toy", predict=_toy_predict, needs_cameras=True))
    sets = (
        "ingest.count=2",
        "render.views=3",
        "render.width=96",
        "render.height=72",
        "reconstruct.backend=toy",
        f"reconstruct.n_min={TOY_POINTS}",
        f"reconstruct.n_max={TOY_POINTS}",
    )
    cfg = load_domain("primitives", STAGES, sets)
    r = Runner(cfg, tmp_path, options=RunOptions(workers=0, quiet=True))  # a backend registered here runs here
    r.run(["ingest", "watertight", "normalize", "metrics", "render", "reconstruct"])
    rows = r.current_rows("reconstruct")
    assert len(rows) == 2
    for row in rows.values():
        assert row["status"] == "ok", row
        assert (row["backend"], row["model_revision"], row["num_points"]) == ("toy", "toy-1", TOY_POINTS)
        pts = art.read_npy(r.root / row["artifacts"][0])
        assert np.allclose(pts[:, :3], _fibonacci_sphere(TOY_POINTS, 0.5), atol=1e-5)
        assert np.allclose(pts[:, 3], np.linspace(0.5, 1.0, TOY_POINTS), atol=1e-6)
    # an unregistered name is a config error naming the registered ones
    from pipeline.config import ConfigError

    with pytest.raises(ConfigError, match="toy"):
        load_domain("primitives", STAGES, ("reconstruct.backend=nope",))


class ToyThreads:
    """Runs tasks on a thread pool, recording the threads that ran them."""

    instances: typing.ClassVar[list] = []

    def __init__(self, workers: int):
        self.pool = ThreadPoolExecutor(max_workers=workers)
        self.threads: set = set()
        self.ran = 0
        ToyThreads.instances.append(self)

    def _one(self, task):
        self.threads.add(threading.current_thread().name)
        return executors.execute(task)

    def run(self, tasks):
        futures = [self.pool.submit(self._one, t) for t in tasks]
        for f in as_completed(futures):
            self.ran += 1
            yield f.result()

    def close(self):
        self.pool.shutdown(wait=True)


def test_a_toy_executor_plugs_in_by_registration(probe_preset, tmp_path, monkeypatch):
    monkeypatch.setitem(executors.EXECUTORS, "toy_threads", None)
    monkeypatch.setattr(ToyThreads, "instances", [])
    executors.register_executor("toy_threads", lambda workers, runner_cfg: ToyThreads(workers))
    preset = probe_preset(count=4)
    r = runner(preset, tmp_path / "out", ["runner.executor=toy_threads"], workers=2)
    r.run(["ingest", "probe"])
    assert r.results["probe"].counts["ok"] == 4 and r.results["ingest"].counts["ok"] == 4
    assert sum(t.ran for t in ToyThreads.instances) == 8
    assert all(name.startswith("ThreadPoolExecutor") for t in ToyThreads.instances for name in t.threads)
    # --workers 0 still means in-process, whatever runner.executor says
    ToyThreads.instances.clear()
    r2 = runner(preset, tmp_path / "out", ["runner.executor=toy_threads"], workers=0, force=True)
    r2.run(["probe"])
    assert r2.results["probe"].counts["ok"] == 4 and ToyThreads.instances == []


def test_declared_requirements_are_checked_before_any_asset(probe_preset, tmp_path):
    import dataclasses

    from probe_stage import STAGE as PROBE

    from stages.base import Unavailable
    from stages.ingest import STAGE as INGEST

    needy = dataclasses.replace(
        PROBE, requires=("volsurf_no_such_module",), install="pip install volsurf-no-such", optional=True
    )
    cfg = load_domain(str(probe_preset(count=2)), [INGEST, needy], ())
    r = Runner(cfg, tmp_path / "out", [INGEST, needy], RunOptions(workers=0, quiet=True))
    r.run(["ingest", "probe"])  # several stages: the optional one is skipped with the fix, its assets pending
    assert r.results["ingest"].counts["ok"] == 2 and "probe" not in r.results
    assert r.skipped["probe"] == "probe stage needs volsurf_no_such_module: pip install volsurf-no-such"
    assert r.current_rows("probe") == {}
    with pytest.raises(Unavailable, match="volsurf_no_such_module: pip install volsurf-no-such"):
        Runner(cfg, tmp_path / "out", [INGEST, needy], RunOptions(workers=0, quiet=True)).run(["probe"])


def test_a_backend_declares_what_it_imports(monkeypatch):
    from stages import reconstruct
    from stages.base import Unavailable, require

    monkeypatch.setitem(BACKENDS, "toy_needy", None)
    register_backend(
        Backend(
            name="toy_needy",
            predict=_toy_predict,
            requires=("numpy", "volsurf_no_such_module"),
            install="pip install volsurf-no-such",
        )
    )
    cfg = reconstruct.ReconstructConfig(backend="toy_needy")
    deps = reconstruct.STAGE.dependencies(cfg)
    want = ("reconstruct backend 'toy_needy'", ("numpy", "volsurf_no_such_module"), "pip install volsurf-no-such")
    assert deps == [want]
    with pytest.raises(Unavailable, match="needs volsurf_no_such_module: pip install volsurf-no-such"):
        for what, modules, install in deps:
            require(what, modules, install)
    assert reconstruct.STAGE.dependencies(reconstruct.ReconstructConfig(backend="hull")) == [
        ("reconstruct backend 'hull'", (), "")
    ]
