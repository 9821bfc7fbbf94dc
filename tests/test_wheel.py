"""A wheel that works: build it, install it in a fresh venv, run it there.

The fresh venv borrows the test interpreter's third-party packages through a
``.pth`` path line (so nothing is downloaded), but not its volsurf: the
editable install's finder lives in a ``.pth`` file of that site folder, and
``.pth`` files of a folder added by a path line are not run. Every import of
volsurf's own code in the venv therefore comes from the wheel.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
#: What a wheel needs from the checkout (everything else is left out of the build copy).
BUILD_IGNORE = shutil.ignore_patterns(
    ".git", ".venv", "data", "out", "build", "*.egg-info", "__pycache__", ".pytest_cache", "tests", "bench"
)


def run(cmd, **kw) -> subprocess.CompletedProcess:
    proc = subprocess.run([str(c) for c in cmd], check=False, capture_output=True, text=True, timeout=600, **kw)
    assert proc.returncode == 0, f"{cmd}\n{proc.stdout}\n{proc.stderr}"
    return proc


def test_wheel_installs_and_runs_in_a_fresh_venv(tmp_path):
    pytest.importorskip("setuptools", reason="building the wheel without isolation needs setuptools")
    src = tmp_path / "checkout"
    shutil.copytree(REPO, src, ignore=BUILD_IGNORE)
    run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "--no-index",
            "-q",
            "-w",
            tmp_path / "dist",
            src,
        ]
    )
    wheel = next((tmp_path / "dist").glob("volsurf-*.whl"))
    venv = tmp_path / "venv"
    run([sys.executable, "-m", "venv", "--without-pip", venv])
    py = venv / "bin" / "python"
    run([sys.executable, "-m", "pip", "--python", py, "install", "--no-deps", "--no-index", "-q", wheel])
    site = Path(run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).stdout.strip())
    (site / "_volsurf_test_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    kw = {"env": env, "cwd": tmp_path}
    # every subpackage of the checkout is in the wheel and imports from it
    packages = sorted(
        {
            p.parent.relative_to(REPO).as_posix().replace("/", ".")
            for top in ("pipeline", "stages", "manifests")
            for p in (REPO / top).rglob("__init__.py")
        }
    )
    probe = "import importlib, sys\nfor n in sys.argv[1:]:\n    print(importlib.import_module(n).__file__)"
    files = run([py, "-c", probe, *packages], **kw).stdout.split()
    assert all(Path(f).is_relative_to(site) for f in files), files
    volsurf = venv / "bin" / "volsurf"
    assert "Usage" in run([volsurf, "--help"], **kw).stdout
    out = tmp_path / "out"
    sets = [
        "--set",
        "ingest.count=2",
        "--set",
        "render.views=2",
        "--set",
        "render.width=96",
        "--set",
        "render.height=72",
        "--set",
        "reconstruct.backend=depth",
        "--set",
        "reconstruct.n_min=100",
    ]
    run([volsurf, "run", "--domain", "primitives", "--out", out, "--quiet", "--workers", "0", *sets], **kw)
    run([volsurf, "validate", "--domain", "primitives", "--out", out, *sets], **kw)
    import pyarrow.dataset as ds

    for stage in ("ingest", "watertight", "normalize", "metrics", "render", "reconstruct"):
        rows = ds.dataset(out / "primitives" / "manifests" / stage).to_table().to_pylist()
        assert [r["status"] for r in rows] == ["ok", "ok"], (stage, rows)
