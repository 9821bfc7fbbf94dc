"""Domain presets: validation, precedence, overrides."""

from __future__ import annotations

import re

import pytest

from pipeline.config import DOMAINS_DIR, ConfigError, load_domain, parse_override
from pipeline.registry import STAGES


def preset(tmp_path, text):
    p = tmp_path / "d.toml"
    p.write_text(text)
    return str(p)


def test_bundled_presets_load():
    names = sorted(p.stem for p in DOMAINS_DIR.glob("*.toml"))
    assert {"primitives", "generic"} <= set(names)
    for name in names:
        cfg = load_domain(name, STAGES)
        assert cfg.name == name and isinstance(cfg.seed, int)


def test_unknown_key_names_file_and_key(tmp_path):
    p = preset(tmp_path, 'source = "x"\n[ingest]\nmax_facez = 3\n')
    with pytest.raises(ConfigError, match=r"d\.toml \[ingest\]: unknown key 'max_facez'"):
        load_domain(p, STAGES)
    with pytest.raises(ConfigError, match=r"d\.toml: unknown key 'colour'"):
        load_domain(preset(tmp_path, 'colour = "red"\n'), STAGES)


def test_wrong_type_names_file_and_key(tmp_path):
    p = preset(tmp_path, '[ingest]\nmax_faces = "many"\n')
    with pytest.raises(ConfigError, match=r"\[ingest\]: key 'max_faces' must be"):
        load_domain(p, STAGES)
    with pytest.raises(ConfigError, match="seed"):
        load_domain(preset(tmp_path, 'seed = "x"\n'), STAGES)


def test_precedence_defaults_preset_set(tmp_path):
    p = preset(tmp_path, 'source = "generator:primitives"\n[ingest]\nmax_faces = 10\n[runner]\ntimeout_s = 5\n')
    assert load_domain("primitives", STAGES).stages["ingest"].max_faces == 2_000_000  # default
    cfg = load_domain(p, STAGES)
    assert cfg.stages["ingest"].max_faces == 10 and cfg.runner.timeout_s == 5.0  # preset, int -> float
    cfg = load_domain(p, STAGES, ("ingest.max_faces=20", "seed=9", "runner.workers=3"))
    assert cfg.stages["ingest"].max_faces == 20 and cfg.seed == 9 and cfg.runner.workers == 3


def test_bad_overrides():
    with pytest.raises(ConfigError, match=r"stage\.field=value"):
        load_domain("primitives", STAGES, ("ingest.max_faces",))
    with pytest.raises(ConfigError, match="unknown key"):
        load_domain("primitives", STAGES, ("nosuchstage.x=1",))
    with pytest.raises(ConfigError, match="must be"):
        load_domain("primitives", STAGES, ("ingest.max_faces=lots",))
    with pytest.raises(ConfigError, match="unknown domain 'nope'"):
        load_domain("nope", STAGES)


def test_parse_override_values():
    assert parse_override("a.b=3") == (["a", "b"], 3)
    assert parse_override("a.b=[1, 2]") == (["a", "b"], [1, 2])
    assert parse_override("a.b=true") == (["a", "b"], True)
    assert parse_override("source=/some/path") == (["source"], "/some/path")


def test_every_config_field_has_a_doc():
    from pipeline.config import ArtifactsConfig, ExportConfig, RayConfig, RunnerConfig
    from stages.base import config_fields

    for cls in [RunnerConfig, RayConfig, ExportConfig, ArtifactsConfig] + [s.config for s in STAGES]:
        for f in config_fields(cls):
            assert f.metadata.get("doc"), f"{cls.__name__}.{f.name} has no doc"


#: Bad values, each with the key its exit-2 message must name.
BAD_VALUES = [
    ("watertight.tiers=['closed', 'remsh']", "watertight.tiers"),
    ("watertight.tiers=[]", "watertight.tiers"),
    ("render.width=0", "render.width"),
    ("render.views=-3", "render.views"),
    ("render.fov_range=[30.0, 20.0]", "render.fov_range"),
    ("render.opacity=nan", "render.opacity"),
    ("features.image_size=0", "features.image_size"),
    ("normalize.outlier_sigma=-1.0", "normalize.outlier_sigma"),
    ("metrics.max_rel_diff=inf", "metrics.max_rel_diff"),
    ("ingest.count=-1", "ingest.count"),
    ("ingest.max_faces=0", "ingest.max_faces"),
    ("runner.timeout_s=-1", "runner.timeout_s"),
    ("runner.flush_rows=0", "runner.flush_rows"),
    ("export.shares={train = 1.5, val = -0.5}", "export.shares"),
    ("export.shard_mb=0", "export.shard_mb"),
    ("artifacts.layout=tar", "artifacts.layout"),
]


@pytest.mark.parametrize("override,key", BAD_VALUES)
def test_bad_values_are_config_errors_naming_the_key(override, key):
    with pytest.raises(ConfigError, match=re.escape(key)) as info:
        load_domain("primitives", STAGES, (override,))
    assert f"--set {key}=" in str(info.value)  # the message says how to fix it


@pytest.mark.parametrize("name", ["../../x", "a/b", ".hidden", "", "x" * 200])
def test_domain_name_must_be_plain(tmp_path, name):
    with pytest.raises(ConfigError, match="plain name"):
        load_domain(preset(tmp_path, f'name = "{name}"\nsource = "generator:primitives"\n'), STAGES)
