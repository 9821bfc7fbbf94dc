"""The command line: help everywhere, the documented commands work, validate catches damage."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import pytest
from helpers import asset_folders, remove_artifact
from typer.testing import CliRunner

from pipeline.cli import app

REPO = Path(__file__).resolve().parent.parent
cli = CliRunner()


def commands():
    import typer.main

    group = typer.main.get_command(app)
    return group, sorted(group.commands)


def test_every_command_and_option_has_help():
    group, names = commands()
    assert {"ingest", "run", "status", "validate"} <= set(names)
    for name in names:
        cmd = group.commands[name]
        assert cmd.help, f"{name} has no help"
        for p in cmd.params:
            assert getattr(p, "help", None), f"{name} {p.name} has no help"
        res = cli.invoke(app, [name, "--help"])
        assert res.exit_code == 0, res.output


def test_every_command_is_in_the_readme():
    readme = (REPO / "README.md").read_text()
    _, names = commands()
    for name in names:
        assert re.search(rf"volsurf {name}\b", readme), f"README does not mention 'volsurf {name}'"


def test_run_status_validate(tmp_path):
    out = tmp_path / "data"
    args = ["--domain", "primitives", "--out", str(out), "--set", "ingest.count=4", "--set", "render.views=2"]
    res = cli.invoke(app, ["run", "--quiet", "--workers", "0", *args])
    assert res.exit_code == 0, res.output
    before = snapshot(out / "primitives")
    res = cli.invoke(app, ["status", *args])
    assert res.exit_code == 0 and re.search(r"ingest\s+│\s+4\s+│\s+0\s+│\s+0\s+│\s+0", res.output), res.output
    assert re.search(r"reconstruct\s+│\s+4\s+│", res.output), res.output
    assert re.search(r"metrics\s+│\s+4\s+│\s+0\s+│\s+0\s+│\s+0\s+│\s+0\s+│\s+100%", res.output), res.output  # yield
    # read-only commands judge the folder by the config it was built with, not today's preset (21 assets)
    bare = ["--domain", "primitives", "--out", str(out)]
    res = cli.invoke(app, ["status", *bare])
    assert res.exit_code == 0 and "config: as built" in res.output, res.output
    for stage in ("ingest", "watertight", "normalize", "metrics", "render", "reconstruct"):
        assert re.search(rf"{stage}\s+│\s+4\s+│\s+0\s+│\s+0\s+│\s+0\s+│\s+0\s+│", res.output), res.output
    assert snapshot(out / "primitives") == before
    # a later stage command without the --set keeps the sections of the stages it does not run
    res = cli.invoke(app, ["metrics", "--quiet", "--workers", "0", *bare])
    assert res.exit_code == 0, res.output
    before = snapshot(out / "primitives")
    res = cli.invoke(app, ["status", *bare, "--set", "render.views=3"])
    assert res.exit_code == 0, res.output
    assert re.search(r"render\s+│\s+0\s+│\s+0\s+│\s+0\s+│\s+4\s+│\s+4\s+│", res.output), res.output  # 4 stale
    assert "render.views 2 → 3: 2 stages would re-run under this config: render 4 assets, reconstruct 4" in res.output
    res = cli.invoke(app, ["export", *args])
    assert res.exit_code == 0 and "4 assets" in res.output, res.output
    res = cli.invoke(app, ["card", *args])
    assert res.exit_code == 0 and (out / "primitives" / "card" / "contact_sheet.png").exists()
    res = cli.invoke(app, ["validate", "--domain", "primitives", "--out", str(out)])
    assert res.exit_code == 0 and "valid" in res.output
    run_files = list((out / "primitives" / "runs").glob("*.json"))
    assert run_files and (out / "primitives" / "config.json").exists()
    # the read-only commands made no run id, no run log, and touched nothing but their own outputs
    after = snapshot(out / "primitives")
    assert [p for p in after if p.startswith("runs/")] == [p for p in before if p.startswith("runs/")]
    assert {p: v for p, v in after.items() if p != "dataset.parquet" and not p.startswith("card/")} == before
    from pipeline.cli import reader
    from pipeline.dataset import Dataset

    ds = reader("primitives", out, None, ["ingest.count=4"])
    assert type(ds) is Dataset and not hasattr(ds, "run_id")


def snapshot(folder: Path) -> dict:
    """Every file under ``folder``: relative path → (size, mtime)."""
    return {
        p.relative_to(folder).as_posix(): (p.stat().st_size, p.stat().st_mtime_ns)
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture
def dataset(tmp_path):
    out = tmp_path / "data"
    res = cli.invoke(
        app, ["ingest", "--domain", "primitives", "--out", str(out), "-q", "-w", "0", "--set", "ingest.count=3"]
    )
    assert res.exit_code == 0, res.output
    return out / "primitives"


def test_run_to_stops_after_the_named_stage(tmp_path):
    out = tmp_path / "data"
    args = ["--domain", "primitives", "--out", str(out), "--set", "ingest.count=3", "--quiet", "--workers", "0"]
    res = cli.invoke(app, ["run", "--to", "metrics", *args])
    assert res.exit_code == 0, res.output
    record = json.loads(next((out / "primitives" / "runs").glob("*.json")).read_text())
    assert set(record["stages"]) == {"ingest", "watertight", "normalize", "metrics"}, record["stages"]
    assert not (out / "primitives" / "render").exists()
    res = cli.invoke(app, ["run", "--to", "metric", *args])
    assert res.exit_code == 2 and "'metric' is not a stage" in res.output, res.output
    assert cli.invoke(app, ["metrics", "--to", "metrics", *args]).exit_code == 2  # a one-stage command has no --to


def test_validate_names_a_deleted_artifact(dataset, tmp_path):
    victim = asset_folders(dataset / "artifacts" / "ingest")[0]
    remove_artifact(victim / "mesh.npz")  # the file, or the pack's member
    res = cli.invoke(app, ["validate", "--domain", "primitives", "--out", str(dataset.parent)])
    assert res.exit_code == 1
    assert "artifact missing" in res.output and f"{victim.name}/mesh.npz" in res.output


def test_validate_names_a_truncated_part(dataset):
    part = next((dataset / "manifests" / "ingest").glob("part-*.parquet"))
    part.write_bytes(part.read_bytes()[: part.stat().st_size // 2])
    res = cli.invoke(app, ["validate", "--domain", "primitives", "--out", str(dataset.parent)])
    assert res.exit_code == 1 and part.name in res.output and "unreadable" in res.output


def test_validate_on_empty_folder_fails(tmp_path):
    res = cli.invoke(app, ["validate", "--out", str(tmp_path)])
    assert res.exit_code == 1 and "no manifests" in res.output


def test_config_errors_exit_2_with_the_fix(tmp_path):
    res = cli.invoke(app, ["ingest", "--domain", "generic", "--out", str(tmp_path)])
    assert res.exit_code == 2 and "--source" in res.output
    res = cli.invoke(app, ["ingest", "--domain", "primitives", "--out", str(tmp_path), "--set", "ingest.bogus=1"])
    assert res.exit_code == 2 and "bogus" in res.output
    res = cli.invoke(app, ["ingest", "--out", str(tmp_path), "--shard", "4/4"])
    assert res.exit_code == 2 and "shard" in res.output


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--limit", "-1"], "--limit"),
        (["--set", "watertight.tiers=['closd']"], "watertight.tiers"),
        (["--set", "render.width=-5"], "render.width"),
        (["--workers", "-2"], "--workers"),
    ],
)
def test_config_errors_exit_2_before_any_asset(tmp_path, args, needle):
    res = cli.invoke(
        app, ["run", "--domain", "primitives", "--out", str(tmp_path / "out"), "-q", "--set", "ingest.count=2", *args]
    )
    assert res.exit_code == 2, res.output
    assert needle in res.output and "Traceback" not in res.output
    assert not (tmp_path / "out" / "primitives" / "manifests").exists()


def test_out_that_is_a_file_or_unwritable_exits_2(tmp_path):
    (tmp_path / "file").write_text("x")
    for out in (tmp_path / "file", tmp_path / "file" / "below"):
        res = cli.invoke(app, ["ingest", "--domain", "primitives", "--out", str(out), "-q", "--set", "ingest.count=1"])
        assert res.exit_code == 2, res.output
        assert "--out" in res.output and "is a file" in res.output
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    # root writes a read-only folder anyway; /proc refuses new folders to everyone
    target = ro if not os.access(ro, os.W_OK) else Path("/proc/self/volsurf-out")
    try:
        res = cli.invoke(
            app, ["ingest", "--domain", "primitives", "--out", str(target), "-q", "--set", "ingest.count=1"]
        )
        assert res.exit_code == 2 and "cannot write" in res.output, res.output
    finally:
        ro.chmod(0o700)
