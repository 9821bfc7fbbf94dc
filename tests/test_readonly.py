"""Read-only commands under the folder's recorded config, and per-stage commands that work
in README order for every domain (the photo stages step aside for meshes)."""

from __future__ import annotations

import json
import re

import pytest
import trimesh
from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.config import DOMAINS_DIR, ConfigError, load_domain, parse_override
from pipeline.dataset import Dataset
from pipeline.recorded import as_overrides, basis, flat, toml_value
from pipeline.registry import STAGES

cli = CliRunner()
PRESETS = sorted(p.stem for p in DOMAINS_DIR.glob("*.toml"))


def record(out, cfg) -> None:
    folder = out / cfg.name
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "config.json").write_text(json.dumps(cfg.to_dict()))


@pytest.mark.parametrize("preset", PRESETS)
def test_a_recorded_config_reads_back_as_it_was(tmp_path, preset):
    cfg = load_domain(preset, STAGES, ("ingest.count=3", "render.views=5", "runner.ray.actors=2", "seed=7"))
    record(tmp_path, cfg)
    b = basis(preset, tmp_path, STAGES)
    assert b.recorded is not None and b.changes == [] and b.ignored == []
    assert flat(b.config) == flat(cfg) and b.config.stages == cfg.stages and b.config.runner == cfg.runner


@pytest.mark.parametrize("preset", PRESETS)
def test_overrides_that_rebuild_a_recorded_config(preset):
    """`volsurf failures` prints stage commands that must run under the folder's config."""
    target = load_domain(preset, STAGES, ("ingest.count=3", "render.views=5", "seed=7", "reconstruct.view_counts=[2]"))
    sets = as_overrides(load_domain(preset, STAGES), target)
    assert {"ingest.count=3", "render.views=5", "seed=7", "reconstruct.view_counts=[2]"} <= set(sets)
    again = load_domain(preset, STAGES, tuple(sets))
    assert flat(again) == {**flat(target), **{k: v for k, v in flat(again).items() if k.startswith("runner.")}}


@pytest.mark.parametrize("value", [True, 3, -0.25, float("inf"), 'a "quoted" path/ü', [1, 2], [0.5, "x"], {"a": 1}])
def test_toml_values_read_back(value):
    assert parse_override(f"x.y={toml_value(value)}")[1] == value


def test_layers_go_on_top_of_the_recorded_config(tmp_path):
    built = load_domain("corals", STAGES, ("ingest.count=8", "render.views=6", "runner.ray.actors=3"))
    record(tmp_path, built)
    b = basis("corals", tmp_path, STAGES, ("render.views=12", "runner.ray.address=x"))
    assert (b.config.stages["ingest"].count, b.config.stages["render"].views) == (8, 12)
    assert (b.config.runner.ray.actors, b.config.runner.ray.address) == (3, "x")  # nested tables merge
    assert [k for k, _, _ in b.changes] == ["render.views", "runner.ray.address"]
    # another stage preset replaces the old one's values and keeps the keys set explicitly
    b = basis("corals", tmp_path, STAGES, ("render.preset=generic",))
    generic = load_domain("generic", STAGES).stages["render"]
    r = b.config.stages["render"]
    assert (r.preset, r.views, r.width, r.fov_range) == ("generic", 6, generic.width, generic.fov_range)
    # a preset file's keys go on top, the folder stays the one --domain names
    b = basis("corals", tmp_path, STAGES, preset="primitives")
    assert (b.config.name, b.config.stages["ingest"].count, b.config.stages["render"].views) == ("corals", 21, 6)
    assert b.config.source == "generator:primitives"
    with pytest.raises(ConfigError, match=r"--preset/--set on .*config.json \[render\]: key 'views' must be int"):
        basis("corals", tmp_path, STAGES, ("render.views=many",))


def test_a_folder_without_a_record_reads_under_its_preset(tmp_path):
    b = basis("corals", tmp_path, STAGES, ("render.views=6",))
    assert b.recorded is None and b.config.stages["ingest"].count == 160 and b.config.stages["render"].views == 6


def test_recorded_keys_this_version_does_not_know_are_set_aside(tmp_path):
    cfg = load_domain("primitives", STAGES)
    d = cfg.to_dict()
    d["stages"]["render"]["retired_knob"] = 1
    d["stages"]["retired_stage"] = {"x": 1}
    d["runner"]["ray"]["old"] = 2
    del d["seed"], d["export"]  # an older record without them: the preset's
    (tmp_path / "primitives").mkdir()
    (tmp_path / "primitives" / "config.json").write_text(json.dumps(d))
    b = basis("primitives", tmp_path, STAGES)
    assert sorted(b.ignored) == ["render.retired_knob", "retired_stage", "runner.ray.old"]
    assert flat(b.config) == flat(cfg)
    res = cli.invoke(app, ["status", "--domain", "primitives", "--out", str(tmp_path)])
    assert res.exit_code == 0 and "ignored recorded keys" in res.output and "render.retired_knob" in res.output


def test_an_unreadable_record_exits_2_naming_the_file(tmp_path):
    (tmp_path / "primitives").mkdir()
    (tmp_path / "primitives" / "config.json").write_text("{not json")
    res = cli.invoke(app, ["status", "--domain", "primitives", "--out", str(tmp_path)])
    assert res.exit_code == 2 and "config.json" in res.output and "unreadable recorded config" in res.output


def stage_cmd(stage, domain, out, source, *sets):
    args = [stage, "--quiet", "--workers", "0", "--domain", domain, "--out", str(out), "--source", str(source)]
    for s in sets:
        args += ["--set", s]
    res = cli.invoke(app, args)
    assert res.exit_code == 0, res.output
    return res.output


def ok_rows(ds: Dataset, stage: str) -> int:
    return sum(r["status"] == "ok" for r in ds.current_rows(stage).values())


def test_per_stage_commands_in_readme_order_on_a_folder_of_meshes(tmp_path):
    src, out = tmp_path / "meshes", tmp_path / "data"
    src.mkdir()
    trimesh.creation.box((1.0, 2.0, 3.0)).export(src / "box.ply")
    sets = (
        "render.views=3",
        "render.width=160",
        "render.height=120",
        "reconstruct.view_counts=[3]",
        "reconstruct.n_min=1000",
    )
    said = stage_cmd("watertight", "generic", out, src, *sets)  # before anything: names the first command
    assert re.search(r"watertight: ingest has no rows in .* yet: run volsurf ingest --domain generic", said), said
    for stage in ("ingest", "watertight", "normalize", "metrics"):
        stage_cmd(stage, "generic", out, src, *sets)
    # a stage whose inputs wait on one that has not run says so, with the command
    said = stage_cmd("reconstruct", "generic", out, src, *sets)
    assert re.search(r"reconstruct: 1 asset waits on render .*run volsurf render --domain generic", said), said
    for stage in ("render", "reconstruct"):
        said = stage_cmd(stage, "generic", out, src, *sets)
        assert "wait on" not in said, said
    ds = Dataset(load_domain("generic", STAGES, sets, str(src)), out)
    assert {"segment", "sfm"} <= set(ds.by_name)  # a folder domain may hold photo scenes
    assert (ok_rows(ds, "render"), ok_rows(ds, "reconstruct")) == (1, 1)
    assert ds.current_rows("segment") == {} and ds.current_rows("sfm") == {}  # stepped over, no rows
    item = ds.survey("render").items[0]
    assert "segment" not in item.inp.rows and "sfm" not in item.inp.artifact_dirs
    assert item.parent_key == ds.key_chain(item.asset_id, "sfm")["sfm"][0]  # keys as with pass-through rows
    said = stage_cmd("segment", "generic", out, src)
    assert "segment: does not apply to 1 asset" in said, said
    res = cli.invoke(app, ["export", "--domain", "generic", "--out", str(out)])
    assert res.exit_code == 0 and "of 1 assets" in res.output, res.output


def test_per_stage_commands_in_readme_order_on_photos_beside_meshes(tmp_path):
    from test_photos import make_scene

    src, out = tmp_path / "src", tmp_path / "data"
    make_scene(src / "pasta")
    trimesh.creation.box((1.0, 2.0, 3.0)).export(src / "box.ply")
    sets = (
        "render.views=4",
        "render.width=160",
        "render.height=120",
        "reconstruct.view_counts=[4]",
        "reconstruct.n_min=1000",
    )
    for stage in ("ingest", "watertight", "normalize", "metrics", "segment", "sfm", "render", "reconstruct"):
        said = stage_cmd(stage, "food", out, src, *sets)
        assert "wait on" not in said and "waits on" not in said, said
    ds = Dataset(load_domain("food", STAGES, sets, str(src)), out)
    assert (ok_rows(ds, "render"), ok_rows(ds, "reconstruct")) == (2, 2)
    photo = next(a for a, r in ds.current_rows("ingest").items() if r["format"] == "photos")
    assert set(ds.current_rows("segment")) == {photo} and set(ds.current_rows("sfm")) == {photo}
    assert ds.current_rows("segment")[photo]["mask_source"] == "user"
    from pipeline.card.browser import collect

    _, grid, _, _ = collect(ds)
    assert [g["status"] for g in grid] == ["ok", "ok"]  # the mesh is not pending at segment on the card
    res = cli.invoke(app, ["status", "--domain", "food", "--out", str(out)])
    assert res.exit_code == 0 and "config: as built" in res.output, res.output
    assert re.search(r"render\s+│\s+2\s+│\s+0\s+│\s+0\s+│\s+0\s+│\s+0\s+│", res.output), res.output
    assert "segment: does not apply to 1 asset" in res.output
    res = cli.invoke(app, ["export", "--domain", "food", "--out", str(out)])
    assert res.exit_code == 0 and "of 2 assets" in res.output, res.output


def test_failures_reproduce_under_the_config_the_folder_was_built_with(tmp_path):
    import shlex

    base = ["--domain", "primitives", "--out", str(tmp_path)]
    built = ["--set", "ingest.count=2", "--set", "watertight.sheets=reject"]
    res = cli.invoke(
        app,
        ["ingest", "-q", "-w", "1", *base, *built, "--set", "runner.timeout_s=0.001", "--set", "runner.max_attempts=1"],
    )  # every ingest times out in the pool
    assert res.exit_code == 0, res.output
    res = cli.invoke(app, ["failures", *base])  # no --set: the folder's record says what it was built with
    assert res.exit_code == 0 and "ingest: gave_up — 2 asset(s)" in res.output, res.output
    line = next(ln for ln in res.output.splitlines() if ln.strip().startswith("reproduce: "))
    cmd = shlex.split(line.split("reproduce: ", 1)[1])
    assert "ingest.count=2" in cmd and 'watertight.sheets="reject"' in cmd and not any("runner." in c for c in cmd)
