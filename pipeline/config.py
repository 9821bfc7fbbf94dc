"""Domain configuration: defaults < domain preset (TOML) < ``--set``.

A preset is ``pipeline/domains/<name>.toml`` (or any TOML path) with
top-level ``source`` and ``seed``, a ``[runner]`` table and one table per
stage. Every key must name a field of the matching config dataclass and
have its type; anything else is a :class:`ConfigError` naming the file
and the key.
"""

from __future__ import annotations

import dataclasses
import os
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

from manifests import remote
from manifests.store import LAYOUTS
from pipeline import splits
from pipeline.errors import ConfigError, SplitError
from pipeline.executors import EXECUTORS
from pipeline.executors.base import usable_cpus
from stages.base import ConfigValueError, check_config, option

DOMAINS_DIR = Path(__file__).with_name("domains")
#: A domain name: it becomes the folder OUT/<name>, so no separators, no leading dot.
PLAIN_NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9._-]{0,99}")


def _default_workers() -> int:
    return usable_cpus()


@dataclass(frozen=True)
class RayConfig:
    """The Ray executor's settings (``[runner.ray]``); none of it changes a result."""

    address: str = option(
        "",
        "Ray cluster address (host:6379 or ray://host:10001); empty: $RAY_ADDRESS, else a local cluster.",
        significant=False,
    )
    num_cpus: float = option(1.0, "CPUs each CPU-stage task reserves.", significant=False)
    task_memory_mb: int = option(
        0,
        "Memory each CPU-stage task reserves in Ray's scheduler (MiB); 0: measured per stage (1.25 x the largest "
        "peak so far, 1024 before the first). The cap runner.memory_mb is enforced in the worker either way.",
        significant=False,
    )
    task_gpus: float = option(
        0.0, "GPUs each CPU-stage task reserves (e.g. 0.25 lets render use a GPU's EGL).", significant=False
    )
    gpus_per_actor: float = option(
        1.0, "GPUs each model actor (reconstruct model backends, features) reserves.", significant=False
    )
    actors: int = option(
        0, "Model actors per stage; 0: one per gpus_per_actor GPUs in the cluster (at least 1).", significant=False
    )
    max_in_flight: int = option(
        2, "Assets queued on one model actor at a time (the next loads while one infers).", significant=False
    )


@dataclass(frozen=True)
class RunnerConfig:
    """How assets are executed; none of it changes a result."""

    workers: int = option(
        _default_workers(),
        "Worker processes (default: CPU count); 0 runs in this process, for debugging. On Ray, at most this many "
        "tasks at a time when set (a local instance gets this many CPUs); the default leaves a cluster's slots.",
        significant=False,
    )
    executor: str = option(
        "process",
        "Where assets run: process (isolated worker processes), ray (a Ray cluster) or inprocess; "
        "--workers 0 always runs in-process. Other executors plug in by registration.",
        significant=False,
        choices=EXECUTORS,
    )
    timeout_s: float = option(
        900.0, "Per-asset wall-clock limit in seconds (worker processes only).", significant=False
    )
    memory_mb: int = option(8192, "Per-asset memory cap in MiB (worker processes only).", significant=False)
    max_tasks_per_worker: int = option(200, "Recycle a worker process after this many assets.", significant=False)
    max_attempts: int = option(
        3,
        "Tries per asset across runs; a failure that reaches it becomes reason gave_up (not retried unless "
        "--retry-failed).",
        significant=False,
    )
    flush_rows: int = option(64, "Write a manifest part after this many finished rows.", significant=False)
    flush_seconds: float = option(30.0, "... or after this many seconds, whichever comes first.", significant=False)
    ray: RayConfig = option(RayConfig(), "Ray executor settings: the [runner.ray] table.", significant=False)

    def __post_init__(self):
        check_config(
            self,
            "runner",
            workers=(0, 4096),
            timeout_s=(1e-3, None),
            memory_mb=(0, None),
            max_tasks_per_worker=(1, None),
            flush_rows=(1, None),
            flush_seconds=(0.0, None),
        )


@dataclass(frozen=True)
class ExportConfig:
    """``volsurf export``'s settings (``[export]``): the split and the shard size."""

    split_seed: int = option(42, "Seed of the split (the paper's 42).")
    shares: dict = option(
        dict(splits.DEFAULT_SHARES), "Share of assets per split, summing to 1 (the paper's 80/20, no test)."
    )
    group_by: str = option(
        "", "Trainer-table column whose values never straddle splits (e.g. family); empty: per asset."
    )
    shard_mb: float = option(256.0, "hf and webdataset exports: largest shard, MiB (a larger sample gets its own).")
    max_label_uncertainty: float = option(
        1.0, "Leave out assets whose volume_uncertainty or area_uncertainty (relative) exceeds this; 1: keep all."
    )

    def __post_init__(self):
        check_config(self, "export", shard_mb=(1e-3, None), max_label_uncertainty=(0.0, None))
        try:
            splits.check_shares(self.shares)
        except SplitError as exc:
            raise ConfigValueError(str(exc)) from exc


@dataclass(frozen=True)
class ArtifactsConfig:
    """How a stage's per-asset artifacts are stored (``[artifacts]``); none of it changes a result or a key."""

    layout: str = option(
        "packed",
        "packed: one uncompressed zip per asset and stage; files: a folder of files per asset and stage "
        "(docs/storage.md). Readers read both; a run writes what it runs in this layout.",
        significant=False,
    )

    def __post_init__(self):
        check_config(self, "artifacts")
        if self.layout not in LAYOUTS:  # here, not as choices: the message names artifacts.layout
            raise ConfigValueError(f"artifacts.layout = {self.layout!r}: must be one of {', '.join(LAYOUTS)}")


@dataclass
class DomainConfig:
    """A resolved domain: where assets come from and every stage's settings.

    Attributes
    ----------
    name : str
      Domain name; the output folder is ``<out>/<name>``.
    source : str
      ``generator:<name>`` or a folder of meshes.
    seed : int
      Domain seed; every per-asset seed derives from it.
    runner : RunnerConfig
    stages : dict of str to dataclass instance
      Each stage's config, by stage name.
    preset : str
      Path of the preset file it was loaded from.
    """

    name: str
    source: str
    seed: int
    runner: RunnerConfig
    stages: dict = field(default_factory=dict)
    preset: str = ""
    export: object = None
    artifacts: ArtifactsConfig = field(default_factory=ArtifactsConfig)

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "source": self.source,
            "seed": self.seed,
            "preset": self.preset,
            "runner": dataclasses.asdict(self.runner),
            "export": dataclasses.asdict(self.export) if self.export is not None else None,
            "artifacts": dataclasses.asdict(self.artifacts),
            "stages": {k: dataclasses.asdict(v) for k, v in self.stages.items()},
        }


def _type_ok(value, annotation) -> bool:
    """Whether a TOML value fits a dataclass field annotation."""
    if isinstance(annotation, str):
        annotation = eval(annotation, {"typing": typing})  # annotations are postponed strings
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        return any(_type_ok(value, a) for a in typing.get_args(annotation))
    if annotation is type(None):
        return value is None
    if annotation is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if annotation is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if origin in (list, tuple):
        args = [a for a in typing.get_args(annotation) if a is not Ellipsis]
        return (
            isinstance(value, (list, tuple)) and all(_type_ok(v, args[0]) for v in value)
            if args
            else isinstance(value, (list, tuple))
        )
    if annotation in (list, tuple):
        return isinstance(value, (list, tuple))
    return isinstance(value, annotation)


def _coerce(value, annotation):
    if isinstance(annotation, str):
        annotation = eval(annotation, {"typing": typing})
    if annotation is float and isinstance(value, int):
        return float(value)
    if typing.get_origin(annotation) is tuple or annotation is tuple:
        return tuple(value)
    return value


def _nested_type(annotation):
    """The dataclass a field holds (``runner.ray``), or None."""
    if isinstance(annotation, str):
        annotation = globals().get(annotation, annotation)
    return annotation if dataclasses.is_dataclass(annotation) and isinstance(annotation, type) else None


def build_config(config_type: type, values: dict, where: str):
    """Instantiate ``config_type`` from ``values``, checking keys and types.

    Parameters
    ----------
    where : str
      Where the values came from, e.g. ``"domains/x.toml [ingest]"``, used in
      error messages.
    """
    fields = {f.name: f for f in dataclasses.fields(config_type)}
    kwargs = {}
    for key, value in values.items():
        if key not in fields:
            raise ConfigError(f"{where}: unknown key {key!r}; known keys: {', '.join(sorted(fields))}")
        f = fields[key]
        nested = _nested_type(f.type)
        if nested is not None:
            if not isinstance(value, dict):
                raise ConfigError(f"{where}: key {key!r} must be a table of {nested.__name__} fields, got {value!r}")
            kwargs[key] = build_config(
                nested, value, f"{where[:-1]}.{key}]" if where.endswith("]") else f"{where}.{key}"
            )
            continue
        if not _type_ok(value, f.type):
            raise ConfigError(f"{where}: key {key!r} must be {f.type}, got {value!r} ({type(value).__name__})")
        choices = f.metadata.get("choices")
        if choices and value not in choices:
            raise ConfigError(f"{where}: key {key!r} must be one of {list(choices)}, got {value!r}")
        kwargs[key] = _coerce(value, f.type)
    try:
        return config_type(**kwargs)
    except ConfigValueError as exc:
        key = str(exc).split(" ", 1)[0]
        raise ConfigError(f"{where}: {exc} (fix it in the preset or with --set {key}=VALUE)") from None


def _check_bucket(root) -> None:
    """Prove the prefix ``root`` on a bucket writable: one probe object written, read and removed."""
    try:
        remote.probe(root)
    except Exception as exc:  # noqa: BLE001 - a missing credential is botocore's own error, not an OSError
        raise ConfigError(
            f"--out: cannot write {root} ({type(exc).__name__}: {exc}); {remote.CREDENTIALS_FIX}"
        ) from None


def check_out(root: Path) -> None:
    """Make the domain folder ``root`` (``OUT/<domain>``) and prove it writable.

    Raises
    ------
    ConfigError
      ``--out`` (or a folder on the way) is a file, or the folder cannot be
      created or written.
    """
    if remote.is_remote(root):  # a prefix on a bucket: written to once, then removed
        _check_bucket(root)
        return
    root = Path(root)
    for p in [root.parent, *root.parent.parents]:
        if p.exists() and not p.is_dir():
            raise ConfigError(f"--out: {p} is a file, not a folder; pass --out a folder (new or existing)")
    if root.exists() and not root.is_dir():
        raise ConfigError(f"--out: {root} is a file, not a folder; pass --out a folder (new or existing)")
    probe = root / f".write-probe-{os.getpid()}"
    try:
        root.mkdir(parents=True, exist_ok=True)
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ConfigError(
            f"--out: cannot write {root} ({exc.strerror or exc}); pass --out a folder you can write"
        ) from None


def preset_path(domain: str) -> Path:
    """Path of a domain preset: a bundled name or a TOML file path."""
    p = Path(domain)
    if p.suffix == ".toml":
        if not p.is_file():
            raise ConfigError(f"domain preset not found: {p}")
        return p
    p = DOMAINS_DIR / f"{domain}.toml"
    if not p.is_file():
        known = sorted(x.stem for x in DOMAINS_DIR.glob("*.toml"))
        raise ConfigError(
            f"unknown domain {domain!r}; known domains: {', '.join(known)} (or pass a path to a .toml preset)"
        )
    return p


def parse_override(text: str) -> tuple[list[str], object]:
    """Split ``stage.field=value`` into (["stage", "field"], value).

    The value is read as a TOML value (``3``, ``0.5``, ``true``, ``[1, 2]``,
    ``"text"``); anything that is not valid TOML is taken as a plain string.
    """
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected stage.field=value")
    key, raw = text.split("=", 1)
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key.strip().split("."), value


def load_domain(domain: str, stages: list, overrides: tuple[str, ...] = (), source: str | None = None) -> DomainConfig:
    """Resolve a domain's config.

    Parameters
    ----------
    domain : str
      A bundled preset name (``primitives``, ``generic``…) or a TOML path.
    stages : list of Stage
      The stages whose tables the preset may hold.
    overrides : tuple of str
      ``--set`` values: ``stage.field=value``, ``runner.field=value``,
      ``seed=N`` or ``source=PATH``.
    source : str, optional
      ``--source``: replaces the preset's source.
    """
    path = preset_path(domain)
    by_name = {s.name: s for s in stages}
    top, tables = read_preset(path, by_name)
    top = {"name": path.stem, "source": "", "seed": 42, **top}
    apply_overrides(top, tables, overrides, by_name)
    if source is not None:
        top["source"] = str(source)
    return resolve_domain(top, tables, path, by_name)


def empty_tables(by_name: dict) -> dict[str, dict]:
    """One empty table per section a preset may hold: runner, export, artifacts and each stage."""
    return {"runner": {}, "export": {}, "artifacts": {}, **{n: {} for n in by_name}}


def read_preset(path: Path, by_name: dict) -> tuple[dict, dict]:
    """The keys a preset file sets: (top-level keys, tables by section), checked
    against the known sections; keys it leaves out are absent."""
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML ({exc})") from exc
    tables = empty_tables(by_name)
    top: dict = {}
    for key, value in data.items():
        if key in ("name", "source", "seed"):
            top[key] = value
        elif key in tables and isinstance(value, dict):
            tables[key] = dict(value)
        else:
            raise ConfigError(
                f"{path}: unknown key {key!r}; expected name, source, seed, [runner], [export], [artifacts] or a "
                f"stage table ({', '.join(by_name)})"
            )
    return top, tables


def apply_overrides(top: dict, tables: dict, overrides, by_name: dict) -> None:
    """Put ``--set`` values into ``top`` and ``tables`` (in place)."""
    for text in overrides:
        parts, value = parse_override(text)
        if len(parts) == 1 and parts[0] in ("source", "seed"):
            top[parts[0]] = value
        elif len(parts) == 2 and parts[0] in tables:
            tables[parts[0]][parts[1]] = value
        elif len(parts) == 3 and parts[:2] == ["runner", "ray"]:
            tables["runner"].setdefault("ray", {})[parts[2]] = value
        else:
            raise ConfigError(
                f"--set {text!r}: unknown key; use seed=, source=, runner.<field>=, runner.ray.<field>=, "
                f"export.<field>=, artifacts.<field>= or <stage>.<field>= with a stage of {', '.join(by_name)}"
            )


def resolve_domain(top: dict, tables: dict, path, by_name: dict) -> DomainConfig:
    """Check the layered values and build the config: a stage's ``preset`` goes under its
    explicit keys. ``path`` names where the values came from in error messages."""
    if not isinstance(top["seed"], int) or isinstance(top["seed"], bool):
        raise ConfigError(f"{path}: key 'seed' must be an integer, got {top['seed']!r}")
    if not isinstance(top["name"], str) or not PLAIN_NAME.fullmatch(top["name"]):
        raise ConfigError(
            f"{path}: key 'name' = {top['name']!r} must be a plain name (letters, digits, '.', '_', '-'; "
            "not starting with '.'): it names the folder OUT/<name>"
        )
    if not isinstance(top["source"], str):
        raise ConfigError(f"{path}: key 'source' must be a string, got {top['source']!r}")
    for n, st in by_name.items():
        preset = tables[n].get("preset")
        if st.presets and preset is not None:
            if preset not in st.presets:
                raise ConfigError(f"{path} [{n}]: unknown preset {preset!r}; known: {', '.join(st.presets)}")
            tables[n] = {**st.presets[preset], **tables[n]}

    runner = build_config(RunnerConfig, tables.pop("runner"), f"{path} [runner]")
    export = build_config(ExportConfig, tables.pop("export"), f"{path} [export]")
    artifacts = build_config(ArtifactsConfig, tables.pop("artifacts"), f"{path} [artifacts]")
    if runner.workers < 0:
        raise ConfigError(f"{path} [runner]: workers must be >= 0")
    if runner.max_attempts < 1:
        raise ConfigError(f"{path} [runner]: max_attempts must be >= 1")
    cfgs = {n: build_config(by_name[n].config, tables[n], f"{path} [{n}]") for n in by_name}
    return DomainConfig(
        name=str(top["name"]),
        source=top["source"],
        seed=top["seed"],
        runner=runner,
        stages=cfgs,
        preset=str(path),
        export=export,
        artifacts=artifacts,
    )
