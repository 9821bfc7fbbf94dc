"""The runner: decides what is done, runs the rest, records every asset.

Layout of a domain folder (``<out>/<domain>/``)::

    config.json                      resolved config of the latest run
    manifests/<stage>/part-*.parquet one row per asset (see manifests/README.md)
    artifacts/<stage>/<asset_id>/…   files a stage wrote, plus ``.key``
    runs/<run_id>.json, .log         what ran, with versions and counts

A row is done when its key is the expected one, its status is ``ok`` or
``rejected``, and its artifact folder exists holding every listed file and
a ``.key`` file with that key. Artifacts are written by the worker into a
hidden temporary folder and renamed into place by the runner; the row is
written afterwards, in a manifest part committed by rename. A crash at any
point therefore loses only work in flight.
"""

from __future__ import annotations

import collections
import dataclasses
import datetime as dt
import logging
import os
import platform
import shutil
import socket
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa

from manifests import io as mio
from manifests.schemas import DONE_STATUSES, STATUS_FAILED, STATUS_OK, STATUS_REJECTED, table_schema
from pipeline import __version__
from pipeline.config import ConfigError, DomainConfig
from pipeline.executors import Outcome, Task, make_executor
from pipeline.keys import asset_seed, config_hash, stage_key
from pipeline.registry import STAGES, chain, stage_ref
from stages.base import AssetInput, Unavailable

log = logging.getLogger("volsurf")
KEY_FILE = ".key"
#: Packages whose versions are recorded in every run's metadata.
RECORDED_PACKAGES = ("numpy", "scipy", "trimesh", "manifold3d", "pyvista", "vtk", "pymeshlab", "pyarrow", "typer", "embreex")


class FailFast(Exception):
    """Raised by ``--fail-fast`` at the first failed asset."""


@dataclass
class RunOptions:
    """Operational flags: they never change a result or a key."""

    workers: int | None = None
    limit: int | None = None
    force: bool = False
    fail_fast: bool = False
    shard: tuple[int, int] | None = None
    quiet: bool = False


@dataclass
class StageCounts:
    """What one stage run did."""

    stage: str
    inputs: int = 0
    skipped: int = 0
    counts: collections.Counter = field(default_factory=collections.Counter)
    reasons: collections.Counter = field(default_factory=collections.Counter)
    seconds: float = 0.0

    def to_dict(self) -> dict:
        return {
            "inputs": self.inputs,
            "skipped_done": self.skipped,
            "ran": sum(self.counts.values()),
            **{s: self.counts.get(s, 0) for s in (STATUS_OK, STATUS_REJECTED, STATUS_FAILED)},
            "reasons": dict(self.reasons),
            "seconds": round(self.seconds, 3),
        }


@dataclass
class _Item:
    asset_id: str
    key: str
    seed: int
    inp: AssetInput
    base: dict
    parent_key: str = ""


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


def git_revision() -> str | None:
    """Git commit of the volsurf checkout, with ``-dirty`` when modified."""
    here = Path(__file__).resolve().parent.parent
    try:
        rev = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
        if rev.returncode != 0:
            return None
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True, timeout=5)
        return rev.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def package_versions() -> dict:
    from importlib import metadata

    out = {"python": platform.python_version()}
    for name in RECORDED_PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def in_shard(asset_id: str, shard: tuple[int, int] | None) -> bool:
    """Whether an asset belongs to shard ``(i, n)`` (0 <= i < n)."""
    if shard is None:
        return True
    i, n = shard
    return int(asset_id[:12], 16) % n == i


class Runner:
    """Runs stages of one domain into ``<out>/<domain>``.

    Parameters
    ----------
    domain : DomainConfig
    out : Path
      Dataset root; the domain folder is ``out / domain.name``.
    stages : list of Stage, optional
      Pipeline order (default: the registry's).
    options : RunOptions, optional
    """

    def __init__(self, domain: DomainConfig, out: Path, stages: list | None = None, options: RunOptions | None = None):
        self.domain = domain
        self.stages = list(stages or STAGES)
        self.by_name = {s.name: s for s in self.stages}
        self.opts = options or RunOptions()
        self.root = Path(out) / domain.name
        self.run_id = f"{utcnow():%Y%m%dT%H%M%SZ}-{uuid.uuid4().hex[:6]}"
        self._seq = 0
        self.results: dict[str, StageCounts] = {}
        self.started_at = utcnow()
        self._log_handler: logging.Handler | None = None
        self.extra_info: dict = {}
        self.skipped: dict[str, str] = {}

    # ----------------------------------------------------------------- paths
    def manifest_dir(self, stage: str) -> Path:
        return self.root / "manifests" / stage

    def table_dir(self, table: str) -> Path:
        return self.root / "manifests" / table

    def artifact_root(self, stage: str) -> Path:
        return self.root / "artifacts" / stage

    def asset_dir(self, stage: str, asset_id: str) -> Path:
        return self.artifact_root(stage) / asset_id

    # ------------------------------------------------------------- identity
    def cfg(self, stage: str):
        return self.domain.stages[stage]

    def key_chain(self, asset_id: str, upto: str) -> dict[str, tuple[str, int]]:
        """Expected (key, seed) of every stage down to ``upto`` for an asset."""
        out, parent = {}, asset_id
        for st in chain(self.stages, upto):
            seed = asset_seed(self.domain.seed, asset_id, st.name)
            parent = stage_key(st, self.cfg(st.name), seed, parent)
            out[st.name] = (parent, seed)
        return out

    def current_rows(self, stage: str) -> dict[str, dict]:
        """The latest manifest row of every asset of ``stage``."""
        table = mio.read_stage(self.manifest_dir(stage), self.by_name[stage].schema)
        if table is None:
            return {}
        return {r["asset_id"]: r for r in table.to_pylist()}

    def table_rows(self, stage: str, table: str) -> list[dict]:
        """Rows of a stage's extra table that belong to each asset's current ok row."""
        st = self.by_name[stage]
        t = mio.read_raw(self.table_dir(table), table_schema(st.tables[table]))
        if t is None:
            return []
        keys = {a: r["key"] for a, r in self.current_rows(stage).items() if r["status"] == STATUS_OK}
        return [r for r in t.drop_columns(["_part"]).to_pylist() if keys.get(r["asset_id"]) == r["key"]]

    def input_table(self, stage: str, table: str) -> dict[str, list[dict]]:
        """A stage's extra-table rows by asset, as a downstream stage reads them:
        path columns relative to the producing stage's asset folder."""
        cols = self.by_name[stage].path_columns
        grouped: dict[str, list] = {}
        for r in self.table_rows(stage, table):
            prefix = f"artifacts/{stage}/{r['asset_id']}/"
            for c in cols:
                if isinstance(r.get(c), str) and r[c].startswith(prefix):
                    r[c] = r[c][len(prefix):]
            grouped.setdefault(r["asset_id"], []).append(r)
        return grouped

    def row_done(self, stage: str, row: dict | None, key: str) -> bool:
        """Whether ``row`` records ``key`` as done with its artifacts in place."""
        if row is None or row["key"] != key or row["status"] not in DONE_STATUSES:
            return False
        arts = row.get("artifacts") or []
        if not arts:
            return True
        folder = self.asset_dir(stage, row["asset_id"])
        try:
            if (folder / KEY_FILE).read_text().strip() != key:
                return False
        except OSError:
            return False
        return all((self.root / a).exists() for a in arts)

    # ---------------------------------------------------------------- inputs
    def source_items(self):
        from stages.ingest import enumerate_source

        if not self.domain.source:
            raise ConfigError(
                f"domain {self.domain.name!r} has no source: pass --source PATH (a folder of meshes) "
                f"or set source in {self.domain.preset}"
            )
        return enumerate_source(self.domain.source, self.cfg(self.stages[0].name), self.domain.seed)

    def inputs(self, stage: str) -> list[_Item]:
        """Assets ``stage`` can run on: for the first stage, the source items;
        for the others, assets whose every upstream row is current and ok."""
        st = self.by_name[stage]
        items: list[_Item] = []
        if st.needs is None:
            for src in self.source_items():
                key, seed = self.key_chain(src.asset_id, stage)[stage]
                inp = AssetInput(asset_id=src.asset_id, source=src.spec)
                items.append(_Item(src.asset_id, key, seed, inp, dict(src.columns), src.asset_id))
        else:
            ups = [s.name for s in chain(self.stages, stage)[:-1]]
            rows = {u: self.current_rows(u) for u in ups}
            tables = {name: self.input_table(u, name) for u in ups for name in self.by_name[u].tables}
            for asset_id in sorted(rows[ups[0]]):
                keys = self.key_chain(asset_id, stage)
                upstream = {}
                for u in ups:
                    r = rows[u].get(asset_id)
                    if r is None or r["status"] != STATUS_OK or not self.row_done(u, r, keys[u][0]):
                        break
                    upstream[u] = r
                else:
                    key, seed = keys[stage]
                    inp = AssetInput(
                        asset_id=asset_id,
                        rows=upstream,
                        artifact_dirs={u: self.asset_dir(u, asset_id) for u in ups},
                        tables={name: grouped.get(asset_id, []) for name, grouped in tables.items()},
                    )
                    items.append(_Item(asset_id, key, seed, inp, {}, keys[st.needs][0]))
        items = [i for i in items if in_shard(i.asset_id, self.opts.shard)]
        if self.opts.limit is not None:
            items = items[: self.opts.limit]
        return items

    # -------------------------------------------------------------- running
    def _open_run(self) -> None:
        (self.root / "runs").mkdir(parents=True, exist_ok=True)
        mio.atomic_write_json(self.root / "config.json", self.domain.to_dict())
        if self._log_handler is None:
            h = logging.FileHandler(self.root / "runs" / f"{self.run_id}.log")
            h.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
            log.addHandler(h)
            log.setLevel(logging.INFO)
            self._log_handler = h
        self._write_run_info("running")

    def _write_run_info(self, status: str) -> None:
        info = {
            "run_id": self.run_id,
            "status": status,
            "volsurf_version": __version__,
            "git_revision": git_revision(),
            "packages": package_versions(),
            "command": sys.argv,
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "started_at": self.started_at.isoformat(),
            "ended_at": utcnow().isoformat() if status != "running" else None,
            "options": dataclasses.asdict(self.opts),
            "config": self.domain.to_dict(),
            "stages": {k: v.to_dict() for k, v in self.results.items()},
            "skipped_stages": dict(self.skipped),
        }
        info.update(self.extra_info)
        mio.atomic_write_json(self.root / "runs" / f"{self.run_id}.json", info)

    def close(self, status: str = "finished") -> None:
        self._write_run_info(status)
        if self._log_handler is not None:
            log.removeHandler(self._log_handler)
            self._log_handler.close()
            self._log_handler = None

    def _place(self, stage: str, item: _Item, tmp: Path, outcome: Outcome) -> None:
        """Move a finished asset's artifacts into place (or clear stale ones)."""
        final = self.asset_dir(stage, item.asset_id)
        if outcome.status == STATUS_OK and outcome.artifacts:
            (tmp / KEY_FILE).write_text(item.key + "\n")
            old = None
            if final.exists():
                old = final.parent / mio.tmp_name(f"old-{item.asset_id}")
                os.replace(final, old)
            os.replace(tmp, final)
            mio.fsync_dir(final.parent)
            if old is not None:
                shutil.rmtree(old, ignore_errors=True)
        else:
            shutil.rmtree(tmp, ignore_errors=True)
            if final.exists():
                shutil.rmtree(final, ignore_errors=True)

    def _row(self, stage, item: _Item, outcome: Outcome) -> dict:
        st = self.by_name[stage]
        names = {f.name for f in st.fields}
        cols = {**item.base, **outcome.columns}
        unknown = sorted(set(cols) - names)
        row = {
            "asset_id": item.asset_id,
            "status": outcome.status,
            "reason": outcome.reason,
            "error": outcome.error,
            "key": item.key,
            "parent_key": item.parent_key,
            "stage_version": st.version,
            "config_hash": config_hash(self.cfg(stage)),
            "seed": item.seed,
            "duration_s": outcome.duration_s,
            "peak_rss_mb": outcome.peak_rss_mb,
            "artifacts": [f"artifacts/{stage}/{item.asset_id}/{a}" for a in outcome.artifacts],
            "run_id": self.run_id,
            "finished_at": utcnow(),
        }
        if unknown:
            return {**row, "status": STATUS_FAILED, "reason": "bad_columns", "artifacts": [],
                    "error": f"stage {stage} returned undeclared columns {unknown}"}
        try:
            pa.Table.from_pylist([{**row, **cols}], schema=st.schema)
        except (pa.ArrowException, TypeError, ValueError) as exc:
            return {**row, **item.base, "status": STATUS_FAILED, "reason": "bad_columns", "artifacts": [],
                    "error": f"stage {stage} returned columns that do not fit its schema: {exc}"}
        return {**row, **cols}

    def _flush(self, stage: str, rows: list[dict], extra: dict[str, list[dict]]) -> None:
        """Write buffered rows: extra tables first, then the main manifest, so
        a crash between the two leaves extra rows without a current key
        (dropped at compaction), never a main row without its extra rows."""
        st = self.by_name[stage]
        for name, trows in extra.items():
            if trows:
                self._seq += 1
                table = pa.Table.from_pylist(trows, schema=table_schema(st.tables[name]))
                mio.write_part(self.table_dir(name), table, f"{self.run_id}-{self._seq:05d}")
                trows.clear()
        if not rows:
            return
        table = pa.Table.from_pylist(rows, schema=st.schema)
        self._seq += 1
        mio.write_part(self.manifest_dir(stage), table, f"{self.run_id}-{self._seq:05d}")
        rows.clear()

    def _table_rows(self, stage: str, item: _Item, outcome: Outcome, row: dict) -> dict[str, list[dict]]:
        """Extra-table rows of an ok outcome, with paths made domain-relative."""
        st = self.by_name[stage]
        out: dict[str, list[dict]] = {}
        if row["status"] != STATUS_OK:
            return out
        prefix = f"artifacts/{stage}/{item.asset_id}/"
        for name, trows in (outcome.tables or {}).items():
            if name not in st.tables:
                continue
            fixed = []
            for r in trows:
                r = {**r, "asset_id": item.asset_id, "key": item.key, "run_id": self.run_id, "finished_at": row["finished_at"]}
                for c in st.path_columns:
                    if r.get(c):
                        r[c] = prefix + r[c]
                fixed.append(r)
            out[name] = fixed
        return out

    def run_stage(self, stage: str, progress=None) -> StageCounts:
        """Run ``stage`` on every input that is not done; returns its counts."""
        st = self.by_name[stage]
        res = StageCounts(stage)
        self.results[stage] = res
        t0 = time.monotonic()
        art_root = self.artifact_root(stage)
        art_root.mkdir(parents=True, exist_ok=True)
        for removed in mio.sweep_orphans(art_root) + mio.sweep_orphans(self.manifest_dir(stage)):
            log.info("removed leftover of a crashed run: %s", removed)
        items = self.inputs(stage)
        res.inputs = len(items)
        current = self.current_rows(stage)
        todo = [i for i in items if self.opts.force or not self.row_done(stage, current.get(i.asset_id), i.key)]
        res.skipped = len(items) - len(todo)
        log.info("stage %s: %d inputs, %d done, %d to run", stage, len(items), res.skipped, len(todo))
        ref = stage_ref(st)
        tasks, tmps = [], []
        for n, item in enumerate(todo):
            tmp = art_root / mio.tmp_name(item.asset_id)
            tmps.append(tmp)
            tasks.append(Task(n, ref, item.inp, self.cfg(stage), item.seed, str(tmp)))
        workers = self.domain.runner.workers if self.opts.workers is None else self.opts.workers
        executor = make_executor(self.domain.runner.executor, workers if len(todo) > 0 else 0, self.domain.runner)
        buffer: list[dict] = []
        extra: dict[str, list[dict]] = {name: [] for name in st.tables}
        last_flush = time.monotonic()
        if todo and st.preflight is not None:
            self.extra_info.setdefault("preflight", {})[stage] = st.preflight(self.cfg(stage))
        bar = progress.start(stage, len(todo), res.skipped) if progress is not None else None
        try:
            for outcome in executor.run(tasks):
                item, tmp = todo[outcome.task_id], tmps[outcome.task_id]
                try:
                    self._place(stage, item, tmp, outcome)
                except OSError as exc:
                    outcome = Outcome(outcome.task_id, STATUS_FAILED, "artifact_write", f"{type(exc).__name__}: {exc}")
                    shutil.rmtree(tmp, ignore_errors=True)
                row = self._row(stage, item, outcome)
                for name, trows in self._table_rows(stage, item, outcome, row).items():
                    extra[name].extend(trows)
                buffer.append(row)
                res.counts[row["status"]] += 1
                if row["reason"]:
                    res.reasons[row["reason"]] += 1
                if row["status"] != STATUS_OK:
                    log.warning("%s %s %s: %s", stage, item.asset_id, row["status"], row["reason"])
                if bar is not None:
                    progress.advance(bar, row["status"])
                if len(buffer) >= self.domain.runner.flush_rows or time.monotonic() - last_flush > self.domain.runner.flush_seconds:
                    self._flush(stage, buffer, extra)
                    last_flush = time.monotonic()
                if self.opts.fail_fast and row["status"] == STATUS_FAILED:
                    raise FailFast(f"{stage} failed on {item.asset_id}: {row['reason']}: {row['error']}")
        finally:
            executor.close()
            self._flush(stage, buffer, extra)
            for tmp in tmps:
                if tmp.exists():
                    shutil.rmtree(tmp, ignore_errors=True)
            res.seconds = time.monotonic() - t0
            if bar is not None:
                progress.stop(bar)
        mio.compact(self.manifest_dir(stage), st.schema, f"{self.run_id}-{self._seq + 1:05d}c")
        self._seq += 1
        if st.tables:
            keys = {a: r["key"] for a, r in self.current_rows(stage).items() if r["status"] == STATUS_OK}
            for name, fields in st.tables.items():
                self._seq += 1
                mio.compact_table(self.table_dir(name), table_schema(fields), keys, f"{self.run_id}-{self._seq:05d}c")
        log.info("stage %s done: %s", stage, res.to_dict())
        return res

    def run(self, stage_names: list[str], progress=None) -> dict[str, StageCounts]:
        """Run the named stages in pipeline order, recording the run."""
        self._open_run()
        status = "failed"
        try:
            for name in [s.name for s in self.stages if s.name in stage_names]:
                try:
                    self.run_stage(name, progress)
                except Unavailable as exc:
                    if not (self.by_name[name].optional and len(stage_names) > 1):
                        raise
                    self.results.pop(name, None)
                    self.skipped[name] = str(exc)
                    log.warning("stage %s skipped: %s", name, exc)
            status = "finished"
        except KeyboardInterrupt:
            status = "interrupted"
            raise
        finally:
            self.close(status)
        return self.results
