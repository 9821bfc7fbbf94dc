"""Run the geometry stages' functions on an in-memory mesh (no runner)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from stages import artifacts as art
from stages import metrics, normalize, watertight
from stages.base import AssetInput, StageResult
from stages.ingest import MESH_ARTIFACT


def _write(result: StageResult, folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name, writer in result.artifacts.items():
        writer(folder / name)


def run_chain(mesh: trimesh.Trimesh, tmp: Path, upto: str = "metrics", seed: int = 0, **cfgs) -> dict:
    """Run watertight -> normalize -> metrics on ``mesh``; returns {stage: columns}.

    Keyword arguments ``watertight=``, ``normalize=``, ``metrics=`` take
    config instances. A Rejected propagates to the caller.
    """
    rng = np.random.default_rng(seed)
    dirs = {"ingest": tmp / "ingest"}
    dirs["ingest"].mkdir(parents=True, exist_ok=True)
    v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
    art.write_mesh(dirs["ingest"] / MESH_ARTIFACT, v, f)
    rows = {"ingest": {"bodies": None}}
    out = {}
    for st, default in (
        ("watertight", watertight.WatertightConfig()),
        ("normalize", normalize.NormalizeConfig()),
        ("metrics", metrics.MetricsConfig()),
    ):
        module = {"watertight": watertight, "normalize": normalize, "metrics": metrics}[st]
        inp = AssetInput(asset_id="t", rows=dict(rows), artifact_dirs=dict(dirs))
        res = module.run(inp, cfgs.get(st, default), rng)
        dirs[st] = tmp / st
        _write(res, dirs[st])
        rows[st] = res.columns
        out[st] = res.columns
        if st == upto:
            break
    return out
