"""Shared fixtures: the real meshes in ../shared/meshes and small domains."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))  # probe_stage, for runner tests
# the tiny dataset of the card, browser and viewer tests (session fixtures)
pytest_plugins = ["card_data", "object_store"]

#: The real third-party meshes, when the shared folder is beside the repo.
SHARED_MESHES = HERE.parent.parent / "shared" / "meshes"


@pytest.fixture
def shared_meshes() -> Path:
    if not SHARED_MESHES.is_dir():
        pytest.skip("../shared/meshes not present (tests with real third-party meshes skip)")
    return SHARED_MESHES


def write_preset(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


@pytest.fixture
def probe_preset(tmp_path):
    """A primitives domain with the probe stage, fast to run."""

    def make(count=6, runner="", probe="", name="probe_domain"):
        return write_preset(
            tmp_path / f"{name}.toml",
            f'name = "{name}"\nsource = "generator:primitives"\nseed = 7\n'
            f"[ingest]\ncount = {count}\n[runner]\n{runner}\n[probe]\n{probe}\n",
        )

    return make


#: Set to run the long acceptance tests too (``VOLSURF_LONG=1 make test``); the default suite stays under
#: 12 minutes on the project's 2-core machine.
LONG_ENV = "VOLSURF_LONG"


def pytest_configure(config):
    config.addinivalue_line("markers", f"long: a long acceptance run, skipped unless {LONG_ENV}=1")


def pytest_collection_modifyitems(config, items):
    import os

    if os.environ.get(LONG_ENV):
        return
    skip = pytest.mark.skip(reason=f"long acceptance run: {LONG_ENV}=1 make test runs it")
    for item in items:
        if "long" in item.keywords:
            item.add_marker(skip)
