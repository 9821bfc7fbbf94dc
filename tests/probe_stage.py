"""A real downstream stage for runner tests, whose behaviour per asset is set
by config: it can hang, allocate without bound, crash its process or raise,
so the runner's isolation is exercised in real worker processes. It also
writes an extra table, ``probe_views`` (``views`` rows per asset, natural key
``view``, one small file each), so table idempotence is tested without rendering."""

from __future__ import annotations

import json
import os
import sys
import time
import warnings
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from pipeline.executors.base import blas_threads
from stages import artifacts as art
from stages.base import Rejected, Stage, StageResult, option
from stages.ingest import MESH_ARTIFACT


@dataclass(frozen=True)
class ProbeConfig:
    factor: float = option(1.0, "Multiplies the vertex centroid norm.")
    sleep_s: float = option(0.0, "Seconds to wait per asset.", significant=False)
    hang: tuple = option((), "Ingest indices that hang.", significant=False)
    hog: tuple = option((), "Ingest indices that allocate memory without bound.", significant=False)
    crash: tuple = option((), "Ingest indices whose process dies.", significant=False)
    raise_: tuple = option((), "Ingest indices that raise.", significant=False)
    reject: tuple = option((), "Ingest indices that are rejected.", significant=False)
    warn: tuple = option((), "Ingest indices that warn (warnings.warn) and write a line to stderr.", significant=False)
    views: int = option(3, "Rows of the probe_views table per asset.")
    report: bool = option(
        False,
        "Warn what the worker started with: $VOLSURF_PROBE_ENV, its working directory, its parent's pid, "
        "whether trimesh was imported before the asset and its OpenBLAS threads (tests/test_pool_start.py).",
        significant=False,
    )
    actor: bool = option(False, "Declare the stage accelerated: a Ray run serves it from actors.", significant=False)


def _index(inp) -> int:
    return int(inp.rows["ingest"]["source_path"].split(":")[1])


def run(inp, cfg: ProbeConfig, rng) -> StageResult:
    i = _index(inp)
    if cfg.report:
        loaded = type(sys.modules.get("trimesh")).__name__ == "module"
        warnings.warn(
            f"env={os.environ.get('VOLSURF_PROBE_ENV')}|cwd={os.getcwd()}|ppid={os.getppid()}|trimesh={loaded}"
            f"|blas={','.join(map(str, blas_threads()))}",
            stacklevel=1,
        )
    if cfg.sleep_s:
        time.sleep(cfg.sleep_s)
    if i in cfg.warn:
        warnings.warn(f"probe warns about asset {i}", stacklevel=1)
        print(f"probe stderr line of asset {i}", file=sys.stderr, flush=True)
    if i in cfg.hang:
        while True:
            time.sleep(1)
    if i in cfg.hog:
        blocks = []
        while True:
            blocks.append(np.ones(64 << 20, np.uint8))
    if i in cfg.crash:
        os.abort()
    if i in cfg.raise_:
        raise ValueError("probe asked to raise")
    if i in cfg.reject:
        raise Rejected("probe_reject", "asked to reject")
    v, _ = art.read_mesh(inp.artifact("ingest", MESH_ARTIFACT))
    value = float(np.linalg.norm(v.mean(axis=0)) * cfg.factor)
    draw = float(rng.uniform())

    def write(path):
        path.write_text(json.dumps({"value": value, "draw": draw}))

    artifacts = {"value.json": write}
    rows = []
    for v in range(cfg.views):
        artifacts[f"view-{v}.txt"] = lambda path, v=v: path.write_text(f"{value * v}\n")
        rows.append({"view": v, "value": value * v, "file": f"view-{v}.txt"})
    return StageResult(columns={"value": value, "draw": draw}, artifacts=artifacts, tables={"probe_views": rows})


STAGE = Stage(
    name="probe",
    version=1,
    needs="ingest",
    config=ProbeConfig,
    fields=[pa.field("value", pa.float64()), pa.field("draw", pa.float64())],
    run=run,
    doc="Test stage.",
    tables={
        "probe_views": [pa.field("view", pa.int32()), pa.field("value", pa.float64()), pa.field("file", pa.string())]
    },
    path_columns=("file",),
    table_keys={"probe_views": ("view",)},
    accelerated=lambda cfg: cfg.actor,
)
