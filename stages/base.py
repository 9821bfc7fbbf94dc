"""The contract every stage implements, below the runner.

A stage is a declaration (:class:`Stage`) plus a pure function::

    run(inp: AssetInput, cfg: <its config dataclass>, rng: numpy.random.Generator)
        -> StageResult

The function reads its inputs through ``inp`` (upstream rows, extra-table
rows and artifact paths by stage name), never computes a path from another
stage's folder nor writes a path itself, and returns columns and artifact
writers. It signals an expected rejection with :class:`Rejected` and a known
failure with :class:`StageFailure`; anything else it raises becomes a failed
row with reason ``exception``. Skipping, isolation, atomic writes, manifests
and failure records are the runner's job.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import urllib.parse
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa

from manifests.remote import as_path
from manifests.schemas import stage_schema


def canonical_hash(obj) -> str:
    """SHA-256 (hex) of the canonical JSON of ``obj``: sorted keys, no spaces."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def option(default, doc: str, *, significant: bool = True, choices: tuple | None = None):
    """A config field with a one-line doc (shown by ``--help`` and the docs).

    Parameters
    ----------
    default : any
      Default value; lists are copied per instance.
    doc : str
      One line saying what the field does, with units.
    significant : bool
      Whether the field changes the stage's output. Only significant fields
      enter the stage's identity key.
    choices : tuple, optional
      Allowed values, checked when the config is loaded.
    """
    meta = {"doc": doc, "significant": significant, "choices": choices}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


class ConfigValueError(ValueError):
    """A config value outside its allowed range; the message names the key and what is allowed."""


def check_config(cfg, section: str, ordered: tuple = (), **ranges) -> None:
    """Validate a config dataclass when it is made (call from ``__post_init__``).

    Every float (alone or in a tuple) must be finite, every field with
    ``choices`` must hold one of them, ``ranges[name] = (lo, hi)`` bounds a
    number or each number of a tuple (None: unbounded), and each field named
    in ``ordered`` is a (lo, hi) pair with lo <= hi.

    Raises
    ------
    ConfigValueError
      Naming ``section.field``, the value and what is allowed.
    """
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        key = f"{section}.{f.name}"
        choices = f.metadata.get("choices")
        if choices and v not in choices:
            raise ConfigValueError(f"{key} = {v!r}: must be one of {', '.join(map(repr, choices))}")
        values = v if isinstance(v, (tuple, list)) else (v,)
        for x in values:
            if isinstance(x, float) and not math.isfinite(x):
                raise ConfigValueError(f"{key} = {v!r}: must be a finite number")
        if f.name in ranges:
            lo, hi = ranges[f.name]
            for x in values:
                if not isinstance(x, (int, float)) or isinstance(x, bool):
                    raise ConfigValueError(f"{key} = {v!r}: must be a number")
                if (lo is not None and x < lo) or (hi is not None and x > hi):
                    allowed = f">= {lo}" if hi is None else f"<= {hi}" if lo is None else f"between {lo} and {hi}"
                    raise ConfigValueError(f"{key} = {v!r}: must be {allowed}")
        if f.name in ordered and (len(v) != 2 or v[0] > v[1]):
            raise ConfigValueError(f"{key} = {v!r}: must be a (low, high) pair with low <= high")


def safe_name(name: str) -> str:
    """An artifact name that stays inside its folder, valid UTF-8.

    ``name`` is relative with ``/`` separators. Components that are empty,
    ``.`` or ``..`` and absolute names raise ValueError; a component holding
    bytes that are not UTF-8 (lone surrogates) or a NUL is percent-encoded.
    """
    parts = str(name).split("/")
    if str(name).startswith("/") or any(p in ("", ".", "..") for p in parts):
        raise ValueError(f"artifact name {name!r} is not a plain relative path")
    out = []
    for p in parts:
        try:
            p.encode("utf-8")
            bad = "\0" in p or "\\" in p
        except UnicodeEncodeError:
            bad = True
        out.append(urllib.parse.quote(os.fsencode(p), safe=" !#$&'()+,;=@[]^`{}~-._") if bad else p)
    return "/".join(out)


def artifact_path(folder: Path, name: str) -> Path:
    """``folder / name``, checked to stay inside ``folder`` before anything is written there.

    Raises
    ------
    ValueError
      ``name`` is absolute, has a ``..`` component, or resolves (through a
      symlink) outside ``folder``.
    """
    if safe_name(name) != name:
        raise ValueError(f"artifact name {name!r} is not a safe name")
    folder = Path(folder)
    path = folder / name
    root = os.path.realpath(folder)
    real = os.path.realpath(path)
    if not (real == root or real.startswith(root.rstrip(os.sep) + os.sep)):
        raise ValueError(f"artifact {name!r} would be written outside its folder")
    return path


class Rejected(Exception):
    """An expected rejection of an asset, with a short reason code.

    Parameters
    ----------
    reason : str
      Short snake_case code such as ``no_faces`` or ``crosscheck_mismatch``.
    message : str
      Human-readable detail, stored in the row's ``error`` column.
    columns : dict, optional
      Stage columns worth keeping on the rejected row (the measurement that
      led to the rejection, say).
    """

    def __init__(self, reason: str, message: str = "", columns: dict | None = None):
        super().__init__(f"{reason}: {message}" if message else reason)
        self.reason = reason
        self.message = message
        self.columns = columns or {}


class Unavailable(Exception):
    """A stage cannot run in this environment; the message says what to install.

    ``partial``: the stage ran on the assets that did not need what is missing
    (see ``Stage.wants``); the others stay pending.
    """

    partial: bool = False


def missing_modules(requires) -> list[str]:
    """The modules of ``requires`` that cannot be imported here (found without importing them)."""
    import importlib.util

    out = []
    for name in requires:
        try:
            found = importlib.util.find_spec(name) is not None
        except (ImportError, ValueError):
            found = False
        if not found:
            out.append(name)
    return out


def require(what: str, requires, install: str) -> None:
    """Raise :class:`Unavailable` naming the missing modules of ``requires`` and how to install them."""
    missing = missing_modules(requires)
    if missing:
        raise Unavailable(f"{what} needs {' and '.join(missing)}: {install}")


class StageFailure(Exception):
    """A known failure (unreadable file, tool error), with a reason code.

    ``columns`` (optional) are stage columns worth keeping on the failed row.
    """

    def __init__(self, reason: str, message: str = "", columns: dict | None = None):
        super().__init__(f"{reason}: {message}" if message else reason)
        self.reason = reason
        self.message = message
        self.columns = columns or {}


#: Writes one artifact to the path it is given.
ArtifactWriter = Callable[[Path], None]


@dataclass
class StageResult:
    """What a stage returns for one asset.

    Attributes
    ----------
    columns : dict
      Values of the stage's declared columns (missing ones become null).
    artifacts : dict of str to callable
      File name (relative, may contain ``/``) to a function writing it.
    tables : dict of str to list of dict
      Rows of the stage's extra tables (``Stage.tables``), several per asset
      (one per view, say). Paths in them are relative to the asset's artifact
      folder; the runner makes them relative to the domain folder.
    """

    columns: dict = field(default_factory=dict)
    artifacts: dict[str, ArtifactWriter] = field(default_factory=dict)
    tables: dict[str, list[dict]] = field(default_factory=dict)


@dataclass
class AssetInput:
    """Everything a stage may read for one asset, by name: a stage never
    computes a path from another stage's folder.

    Attributes
    ----------
    asset_id : str
    rows : dict of str to dict
      The asset's ok rows of the upstream stages, by stage name (stage rows only).
    artifact_dirs : dict of str to Path
      Each upstream stage's artifact folder for this asset; read through
      :meth:`path` and :meth:`artifact`.
    source : dict, optional
      For the first stage: the source item (file paths or generator spec).
    tables : dict of str to list of dict
      The asset's rows of the upstream stages' extra tables, by table name
      (e.g. ``views``), a namespace apart from ``rows``. Path columns are
      relative to the producing stage's artifact folder, as that stage wrote
      them: open them with ``inp.path(stage, row[column])``.
    """

    asset_id: str
    rows: dict[str, dict] = field(default_factory=dict)
    artifact_dirs: dict[str, Path] = field(default_factory=dict)
    source: dict | None = None
    tables: dict[str, list[dict]] = field(default_factory=dict)

    def path(self, stage: str, rel: str = "") -> Path:
        """Path of ``rel`` inside an upstream stage's artifact folder for this asset (may not exist)."""
        if stage not in self.artifact_dirs:
            raise KeyError(f"stage {stage!r} is not upstream of this one; upstream: {', '.join(self.artifact_dirs)}")
        folder = as_path(self.artifact_dirs[stage])  # a local folder, or one on a bucket (manifests.remote)
        return folder / rel if rel else folder

    def artifact(self, stage: str, name: str) -> Path:
        """Path of an upstream artifact (a file, or a member of the asset's pack: read it with
        :mod:`stages.artifacts`); raises FileNotFoundError if absent."""
        from manifests import store

        path = self.path(stage, name)
        if not store.exists(path):
            raise FileNotFoundError(f"artifact {name!r} of stage {stage!r} missing: {path}")
        return path


@dataclass(frozen=True)
class Stage:
    """Declaration of a stage.

    Attributes
    ----------
    name : str
      Command and folder name.
    version : int
      Bump when the output changes for the same input and config.
    needs : str or None
      The stage whose ok rows are this stage's input (None for the first).
    config : type
      A frozen dataclass of the stage's settings, fields made with
      :func:`option`.
    fields : list of pyarrow.Field
      The stage's own output columns.
    run : callable
      ``run(inp, cfg, rng) -> StageResult``.
    doc : str
      One line for ``--help``.
    tables : dict of str to list of pyarrow.Field
      Extra manifests with several rows per asset (``manifests/<name>/``),
      e.g. one row per rendered view. Columns holding paths are listed in
      ``path_columns``.
    path_columns : tuple of str
      Columns of the extra tables that hold artifact paths.
    presets : dict of str to dict
      Named sets of config values, chosen with ``preset = "<name>"`` in the
      stage's table (defaults < preset < explicit keys < ``--set``).
    table_keys : dict of str to tuple of str
      Columns that, with ``asset_id``, name one row of each extra table
      (``{"views": ("view",)}``); a table left out is keyed by its first
      column. Reruns, ``--force`` and concurrent writers never leave two
      rows of one natural key for an asset's current key.
    preflight : callable, optional
      ``preflight(cfg) -> dict`` run once in the main process before any asset:
      checks the environment (a rendering backend, a model) and returns facts
      for the run record; raises :class:`Unavailable` with the fix.
    optional : bool
      ``volsurf run`` skips the stage, with its message, when it is
      :class:`Unavailable` (its assets stay pending) instead of stopping.
    requires : tuple of str
      Modules the stage imports beyond the core dependencies, checked by the
      runner's generic preflight before the first asset (``install`` says how).
    install : str
      How to install ``requires`` (a pip command line).
    extra_requires : callable, optional
      ``extra_requires(cfg) -> [(what, requires, install), ...]``: what the
      configured plugins need (the chosen reconstruct backend, say).
    applies : callable, optional
      ``applies(domain) -> bool``: whether the stage is part of a domain's
      pipeline (the photo stages are left out of generator domains); a stage
      that does not apply is skipped over, its dependents taking its input.
      None: every domain.
    applies_to : callable, optional
      ``applies_to(inp) -> bool``, cheap, in the main process, on the asset's
      upstream rows: whether the stage applies to one asset of a domain it is
      part of (the photo stages to photo scenes, not meshes). For an asset it
      does not apply to the stage is transparent: no input, no row, and the
      stages after it read the asset past it (their keys still chain through
      the key it would have, so folders written with pass-through rows stay
      current). None: every asset.
    wants : callable, optional
      ``wants(inp) -> bool``, cheap, in the main process: whether an asset
      needs what ``preflight`` checks (a model, say). When the preflight is
      :class:`Unavailable`, the assets that do not want it still run and the
      others stay pending; None: every asset wants it.
    accelerated : callable, optional
      ``accelerated(cfg) -> bool``: the stage runs a model (on a GPU when
      there is one) for this config. A Ray run serves such a stage from a
      pool of long-lived actors that load the model once.
    """

    name: str
    version: int
    needs: str | None
    config: type
    fields: list
    run: Callable[..., StageResult]
    doc: str
    tables: dict = field(default_factory=dict)
    path_columns: tuple = ()
    presets: dict = field(default_factory=dict)
    table_keys: dict = field(default_factory=dict)
    preflight: Callable | None = None
    optional: bool = False
    requires: tuple = ()
    install: str = ""
    extra_requires: Callable | None = None
    wants: Callable | None = None
    applies: Callable | None = None
    applies_to: Callable | None = None

    def dependencies(self, cfg) -> list[tuple[str, tuple, str]]:
        """(what, modules, install hint) of the stage and of its configured plugins."""
        out = [(f"{self.name} stage", tuple(self.requires), self.install)] if self.requires else []
        if self.extra_requires is not None:
            out += list(self.extra_requires(cfg))
        return out

    accelerated: Callable | None = None

    @property
    def schema(self) -> pa.Schema:
        return stage_schema(self.fields)

    def table_key(self, table: str) -> tuple:
        """The natural key of an extra table, besides ``asset_id``."""
        return tuple(self.table_keys.get(table, (self.tables[table][0].name,)))


#: Models this process loaded, by key: one per process (a worker, an actor).
MODEL_LOADS: dict = {}
_MODEL_CACHE: dict = {}


def cached_model(key: tuple, loader: Callable[[], Any]):
    """The model ``loader()`` returns, loaded once per process per ``key``.

    A worker process or a Ray actor serves many assets; the load (seconds
    to minutes for a real checkpoint) happens on its first asset only.
    ``MODEL_LOADS`` counts the loads, for the run record and the tests.
    """
    if key not in _MODEL_CACHE:
        _MODEL_CACHE[key] = loader()
        MODEL_LOADS[repr(key)] = MODEL_LOADS.get(repr(key), 0) + 1
    return _MODEL_CACHE[key]


def config_fields(config_type: type) -> list[dataclasses.Field]:
    """The dataclass fields of a stage config."""
    return list(dataclasses.fields(config_type))


def significant_config(cfg: Any) -> dict:
    """The fields of ``cfg`` that enter the identity key."""
    return {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg) if f.metadata.get("significant", True)}
