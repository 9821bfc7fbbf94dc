"""The config a domain folder was built with, for the read-only commands.

``volsurf run`` (and every stage command) writes the resolved config to
``OUT/<domain>/config.json``. The read-only commands (``status``,
``validate``, ``card``, ``export``, ``failures``, ``view``) judge the folder
against that config, not against today's preset: a folder built with
``--set ingest.count=8`` has 8 assets, not 152 pending. A preset
(``--preset``) or ``--set`` given to them goes on top, and
:func:`reruns` says what the result would change.

Layers, lowest first: the recorded config < the keys the ``--preset`` file
sets < ``--set``. A layer that names another stage preset (``--set
render.preset=human``) replaces the recorded stage's preset values and keeps
the keys that were set explicitly (those that differ from what the old preset
gives: a key set explicitly to the old preset's value follows the new one).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from manifests import remote
from pipeline.config import (
    ArtifactsConfig,
    ConfigError,
    DomainConfig,
    RunnerConfig,
    apply_overrides,
    empty_tables,
    load_domain,
    preset_path,
    read_preset,
    resolve_domain,
)

#: The resolved config of the latest run, in the domain folder.
CONFIG_FILE = "config.json"


@dataclass
class Basis:
    """What a read-only command judges a domain folder against.

    Attributes
    ----------
    config : DomainConfig
      The recorded config with the command line's preset and ``--set`` on top
      (the ``--domain`` preset's config under them when the folder records none).
    recorded : DomainConfig or None
      The config in ``config.json`` alone; None when the folder has none.
    path : Path
      The ``config.json`` it came from (it may not exist).
    changes : list of (str, object, object)
      ``(key, recorded value, value now)`` of every key the command line changes.
    ignored : list of str
      Recorded keys this version does not know (dropped).
    """

    config: DomainConfig
    recorded: DomainConfig | None
    path: Path
    changes: list = field(default_factory=list)
    ignored: list = field(default_factory=list)


def basis(domain: str, out, stages: list, overrides=(), source: str | None = None, preset: str | None = None) -> Basis:
    """The config a read-only command uses for ``OUT/<domain>``: recorded, then layers.

    Parameters
    ----------
    domain : str
      ``--domain``: names the folder (a bundled preset name or a preset path, as for
      ``run``); its preset is the base only when the folder records no config.
    out : Path
      Dataset root.
    stages : list of Stage
    overrides : tuple of str
      ``--set`` values.
    source : str, optional
      ``--source``.
    preset : str, optional
      ``--preset``: a domain preset whose keys go on top of the recorded config.
    """
    named = load_domain(domain, stages)  # names the folder; the base when nothing is recorded
    path = remote.as_root(out) / named.name / CONFIG_FILE
    data = read_recorded(path) if path.is_file() else named.to_dict()
    by_name = {s.name: s for s in stages}
    export_type = type(named.export)
    top, tables, ignored = recorded_tables(data, by_name, export_type)
    top = {"name": named.name, "source": "", "seed": named.seed, **top}  # keys an old record may lack
    base = _build(top, tables, path, by_name, data)
    recorded = base if path.is_file() else None
    layer_top, layer_tables = {}, empty_tables(by_name)
    if preset is not None:
        layer_top, layer_tables = read_preset(preset_path(preset), by_name)
        layer_top.pop("name", None)  # the folder stays the one --domain names
    apply_overrides(layer_top, layer_tables, tuple(overrides or ()), by_name)
    if source is not None:
        layer_top["source"] = str(source)
    if not layer_top and not any(layer_tables.values()):
        return Basis(base, recorded, path, [], ignored)
    top.update(layer_top)
    for n, layer in layer_tables.items():
        if not layer:
            continue
        st = by_name.get(n)
        if st is not None and "preset" in layer and layer["preset"] != tables[n].get("preset"):
            tables[n] = explicit_keys(st, tables[n])
        tables[n] = merge(tables[n], layer)
    config = _build(top, tables, path, by_name, data, layered=True)
    return Basis(config, recorded, path, config_changes(base, config), ignored)


def read_recorded(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(
            f"{path}: unreadable recorded config ({exc}); delete it to judge the folder against "
            "the preset, or re-run a stage to write it again"
        ) from None
    if not isinstance(data, dict) or not isinstance(data.get("stages"), dict):
        raise ConfigError(f"{path}: not a recorded config (no 'stages' table); delete it or re-run a stage")
    return data


def recorded_tables(data: dict, by_name: dict, export_type: type) -> tuple[dict, dict, list[str]]:
    """(top, tables, ignored keys) of a recorded config, less the keys this version does not know."""
    top = {k: data[k] for k in ("name", "source", "seed") if k in data}
    tables = empty_tables(by_name)
    ignored: list[str] = []
    known = {
        "runner": RunnerConfig,
        "export": export_type,
        "artifacts": ArtifactsConfig,
        **{n: st.config for n, st in by_name.items()},
    }
    given = {
        "runner": data.get("runner"),
        "export": data.get("export"),
        "artifacts": data.get("artifacts"),
        **data["stages"],
    }
    for section, values in given.items():
        if section not in known:
            ignored.append(section)
            continue
        tables[section] = _known(known[section], values or {}, section, ignored)
    return top, tables, ignored


def _known(config_type, values: dict, where: str, ignored: list) -> dict:
    fields = {f.name: f for f in dataclasses.fields(config_type)}
    out = {}
    for k, v in values.items():
        if k not in fields:
            ignored.append(f"{where}.{k}")
            continue
        nested = fields[k].default if dataclasses.is_dataclass(fields[k].default) else None
        out[k] = _known(type(nested), v, f"{where}.{k}", ignored) if nested is not None and isinstance(v, dict) else v
    return out


def _build(top: dict, tables: dict, path: Path, by_name: dict, data: dict, layered: bool = False) -> DomainConfig:
    """The config of layered values; an error names the recorded file, or the command line's layers."""
    tables = {k: dict(v) for k, v in tables.items()}
    where = f"--preset/--set on {path}" if layered else path
    try:
        cfg = resolve_domain(dict(top), tables, where, by_name)
    except ConfigError as exc:
        if layered or not path.is_file():
            raise
        raise ConfigError(
            f"{exc} (the folder's recorded config; another volsurf version may have written it: "
            f"pass --set to correct the key, or re-run the stage)"
        ) from None
    cfg.preset = str(data.get("preset") or path)  # where the folder's values came from, for messages
    return cfg


def explicit_keys(st, recorded: dict) -> dict:
    """The recorded keys of a stage that its (old) preset and the defaults do not explain."""
    old = recorded.get("preset")
    baseline = dataclasses.asdict(st.config(**dict(st.presets.get(old, {})))) if st.presets else {}
    return {k: v for k, v in recorded.items() if k != "preset" and not _same(baseline.get(k, object()), v)}


def merge(base: dict, layer: dict) -> dict:
    """``layer`` over ``base``, nested tables merged key by key (``runner.ray``)."""
    out = dict(base)
    for k, v in layer.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _same(a, b) -> bool:
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=False))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def flat(cfg: DomainConfig) -> dict[str, object]:
    """Every value of a config by the key ``--set`` takes (``render.views``,
    ``runner.ray.address``, ``seed``); table-valued fields (``ingest.families``) are one value."""
    d = cfg.to_dict()
    out: dict[str, object] = {k: d[k] for k in ("source", "seed")}
    runner = dict(d["runner"])
    out.update({f"runner.ray.{k}": v for k, v in runner.pop("ray", {}).items()})
    out.update({f"runner.{k}": v for k, v in runner.items()})
    out.update({f"export.{k}": v for k, v in (d["export"] or {}).items()})
    out.update({f"artifacts.{k}": v for k, v in (d.get("artifacts") or {}).items()})
    for name, values in d["stages"].items():
        out.update({f"{name}.{k}": v for k, v in values.items()})
    return out


def config_changes(old: DomainConfig, new: DomainConfig) -> list[tuple[str, object, object]]:
    """(key, old value, new value) of every key that differs."""
    a, b = flat(old), flat(new)
    return [(k, a.get(k), b.get(k)) for k in sorted(set(a) | set(b)) if not _same(a.get(k), b.get(k))]


def reruns(before, after) -> dict[str, int]:
    """Per stage of ``after`` (a :class:`~pipeline.dataset.Dataset`): the assets whose row is
    done under ``before``'s config and whose key ``after``'s config changes, i.e. that
    would run again; stages with none are left out."""
    chains: dict[tuple[int, str], dict] = {}

    def key(ds, asset_id: str, stage: str) -> str:
        k = (id(ds), asset_id)
        if k not in chains:
            chains[k] = ds.key_chain(asset_id, ds.stages[-1].name)
        return chains[k][stage][0]

    out = {}
    for st in after.stages:
        if st.name not in before.by_name:
            continue
        n = 0
        for asset_id, row in before.current_rows(st.name).items():
            old = key(before, asset_id, st.name)
            if row["key"] == old and before.row_done(st.name, row, old):
                n += key(after, asset_id, st.name) != old
        if n:
            out[st.name] = n
    return out


def describe_changes(changes: list, limit: int = 6) -> str:
    """``render.views 6 → 12, …`` for a message."""
    parts = [f"{k} {_show(a)} → {_show(b)}" for k, a, b in changes[:limit]]
    more = f", and {len(changes) - limit} more" if len(changes) > limit else ""
    return ", ".join(parts) + more


def _show(v) -> str:
    return json.dumps(v) if isinstance(v, str) else str(v).lower() if isinstance(v, bool) else str(v)


def as_overrides(base: DomainConfig, target: DomainConfig) -> list[str]:
    """``--set`` values that turn ``base`` (a preset's config) into ``target`` (a recorded
    one) in every key that can change a result: the runner's settings are left out, and
    so are values ``--set`` cannot write (none)."""
    out = []
    for key, _, value in config_changes(base, target):
        if key.startswith("runner.") or value is None:
            continue
        out.append(f"{key}={toml_value(value)}")
    return out


def toml_value(v) -> str:
    """A TOML literal of a config value (what :func:`pipeline.config.parse_override` reads back)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"no TOML literal for {v!r}")


def record(path: Path, config: dict, stage_names) -> dict:
    """What a run writes to ``config.json``: its own config, except that the stages it does
    not run keep the section the folder recorded for them, so that after ``volsurf run
    --set render.views=6`` a plain ``volsurf segment`` does not make the folder read as
    rendered with 40 views. Each stage's section is the config of the latest run of it."""
    try:
        before = json.loads(remote.as_path(path).read_text())
    except (OSError, ValueError):
        return config
    kept = before.get("stages") if isinstance(before, dict) else None
    if not isinstance(kept, dict):
        return config
    run = set(stage_names)
    stages = {n: kept[n] if n not in run and isinstance(kept.get(n), dict) else v for n, v in config["stages"].items()}
    return {**config, "stages": stages}


def account(b: Basis, ds, always: bool = False) -> list[str]:
    """Lines saying what config a read-only command judged ``ds`` by and, under a layer,
    what it changes: ``config: as built (PATH) with render.views 6 → 12: 2 stages would
    re-run under this config: render 8 assets, reconstruct 8 assets``. Nothing when the
    folder is read as built, unless ``always``."""
    from pipeline.dataset import Dataset

    lines = [f"config: ignored recorded keys this version does not know: {', '.join(b.ignored)}"] if b.ignored else []
    if b.recorded is None:
        if always or b.changes:
            lines.append(f"config: {b.config.preset} (the folder records no config.json yet)")
        return lines
    if not b.changes:
        return lines + ([f"config: as built ({b.path})"] if always else [])
    again = reruns(Dataset(b.recorded, ds.root.parent), ds)
    if again:
        what = ", ".join(f"{k} {v} assets" for k, v in again.items())
        effect = f"{len(again)} stage{'s' if len(again) > 1 else ''} would re-run under this config: {what}"
    else:
        effect = "no stage would re-run under this config"
    return [*lines, f"config: as built ({b.path}) with {describe_changes(b.changes)}: {effect}"]
