"""A tiny generic-domain dataset for the card, browser and viewer tests.

Six source files: three good meshes (3 views at 160 x 120 each), a flat sheet
(rejected ``flat`` at watertight: its picture is the card's source-mesh
render), a point cloud (rejected ``no_faces`` at ingest) and a broken OBJ
(failed ``unreadable``). Built once per test session (about 20 s here).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from pipeline.config import load_domain
from pipeline.dataset import Dataset
from pipeline.registry import STAGES
from pipeline.runner import Runner, RunOptions

OVERRIDES = (
    "render.views=3",
    "render.width=160",
    "render.height=120",
    "reconstruct.backend=depth",
    "reconstruct.n_min=500",
    "reconstruct.n_max=4000",
)
GOOD = ("box.obj", "ball.ply", "capsule.stl")


def write_sources(src: Path) -> Path:
    src.mkdir(parents=True, exist_ok=True)
    trimesh.creation.box((1, 2, 0.5)).export(src / "box.obj")
    trimesh.creation.icosphere(3).export(src / "ball.ply")
    trimesh.creation.capsule(1.0, 0.4).export(src / "capsule.stl")
    trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]]).export(src / "sheet.obj")
    trimesh.PointCloud(np.random.default_rng(0).normal(size=(100, 3))).export(src / "cloud.ply")
    (src / "broken.obj").write_text("v 0 0 0\nf 1 2 3\ngarbage\n")
    return src


def cli_args(out: Path, src: Path) -> list[str]:
    args = ["--domain", "generic", "--source", str(src), "--out", str(out)]
    for o in OVERRIDES:
        args += ["--set", o]
    return args


def reader(out: Path, src: Path) -> Dataset:
    """Read-only access, as the card, export and view commands have it."""
    return Dataset(load_domain("generic", STAGES, OVERRIDES, str(src)), out)


def make_runner(out: Path, src: Path) -> Runner:
    cfg = load_domain("generic", STAGES, OVERRIDES, str(src))
    return Runner(cfg, out, options=RunOptions(workers=2, quiet=True))


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """(dataset, source folder, out folder) of the tiny dataset, stages run (features skipped)."""
    base = tmp_path_factory.mktemp("tiny")
    src = write_sources(base / "src")
    out = base / "data"
    r = make_runner(out, src)
    r.run([s.name for s in STAGES if s.name != "features"])
    return reader(out, src), src, out


def card_copy(tiny_dataset, tmp_path: Path) -> Dataset:
    """A private copy of the tiny dataset (for tests that change it)."""
    import shutil

    _, src, out = tiny_dataset
    shutil.copytree(out, tmp_path / "data")
    return reader(tmp_path / "data", src)


@pytest.fixture(scope="session")
def tiny_card(tiny_dataset):
    """The card folder of the tiny dataset (written once)."""
    from pipeline.card import write_card
    from pipeline.report import status

    runner = tiny_dataset[0]
    return write_card(runner, status(runner))


def data_payload(path: Path):
    """The (kind, key, payload) of a card data script (``VOLSURF_DATA(kind, key, payload);``)."""
    from pipeline.card.browser import read_data

    return read_data(path)
