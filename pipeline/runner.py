"""The runner: schedules stages on a :class:`pipeline.dataset.Dataset` and records every asset.

A stage run is four named steps: :meth:`Runner.plan` (sweep leftovers of a
crashed run, pick the inputs that are not done), :meth:`Runner.preflight`
(check the environment once, before any asset), :meth:`Runner.execute`
(run the tasks on the executor ``runner.executor`` names, place artifacts,
write rows) and :meth:`Runner.commit` (compact the manifests). Artifacts
are written by the worker into a hidden temporary folder and renamed into
place by the runner; the row is written afterwards, in a manifest part
committed by rename. A crash at any point therefore loses only work in
flight. The folder layout and what "done" means are the dataset's.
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
from manifests.schemas import REASON_GAVE_UP, STATUS_FAILED, STATUS_OK, STATUS_REJECTED, table_schema
from pipeline import __version__
from pipeline.config import ConfigError, DomainConfig
from pipeline.dataset import KEY_FILE, Dataset, Item, in_shard  # noqa: F401  (in_shard: re-exported)
from pipeline.executors import EXECUTORS, Outcome, Task, make_executor
from pipeline.keys import config_hash
from pipeline.registry import stage_ref
from pipeline.report import folder_bytes
from stages import artifacts as art
from stages.base import Unavailable, require

log = logging.getLogger("volsurf")
#: Packages whose versions are recorded in every run's metadata.
RECORDED_PACKAGES = (
    "numpy",
    "scipy",
    "trimesh",
    "manifold3d",
    "pyvista",
    "vtk",
    "pymeshlab",
    "pyarrow",
    "typer",
    "embreex",
    "ray",
)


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
    retry_failed: bool = False
    only: tuple[str, ...] | None = None

    def __post_init__(self):
        if self.workers is not None and self.workers < 0:
            raise ConfigError(f"--workers {self.workers}: must be >= 0 (0 runs in this process)")
        if self.limit is not None and self.limit < 0:
            raise ConfigError(f"--limit {self.limit}: must be >= 0 (leave it out to process every asset)")
        if self.shard is not None and not (len(self.shard) == 2 and 0 <= self.shard[0] < self.shard[1]):
            raise ConfigError(f"--shard {self.shard}: need I/N with 0 <= I < N")


@dataclass
class StageCounts:
    """What one stage run did."""

    stage: str
    inputs: int = 0
    skipped: int = 0
    counts: collections.Counter = field(default_factory=collections.Counter)
    reasons: collections.Counter = field(default_factory=collections.Counter)
    seconds: float = 0.0
    bytes: int = 0  # artifacts written by this run's ok assets

    def bytes_per_asset(self) -> float | None:
        return self.bytes / self.counts[STATUS_OK] if self.counts.get(STATUS_OK) else None

    def to_dict(self) -> dict:
        return {
            "inputs": self.inputs,
            "skipped_done": self.skipped,
            "ran": sum(self.counts.values()),
            **{s: self.counts.get(s, 0) for s in (STATUS_OK, STATUS_REJECTED, STATUS_FAILED)},
            "reasons": dict(self.reasons),
            "seconds": round(self.seconds, 3),
            "bytes": self.bytes,
            "bytes_per_asset": self.bytes_per_asset(),
        }


def expected_cost(item) -> float:
    """An asset's seconds in the upstream stages (0 for the first stage): the
    order to submit a stage's assets in, longest first, so that no slot idles
    at the stage's end behind one late large asset (a sort by size that keeps
    the given order among equals)."""
    return float(sum(r.get("duration_s") or 0.0 for r in item.inp.rows.values()))


@dataclass
class Plan:
    """What a stage run will do: the inputs it saw and, of those, the items to run
    with their tasks and temporary artifact folders (index-aligned)."""

    stage: str
    inputs: int
    todo: list
    tasks: list
    tmps: list


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


def git_revision() -> str | None:
    """Git commit of the volsurf checkout, with ``-dirty`` when modified."""
    here = Path(__file__).resolve().parent.parent
    try:
        rev = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
        if rev.returncode != 0:
            return None
        dirty = subprocess.run(
            ["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
        )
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


class Runner(Dataset):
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
        super().__init__(domain, out, stages)
        # absolute: workers on other nodes (Ray) or in other working directories read these paths
        self.root = self.root.absolute()
        self.opts = options or RunOptions()
        self.run_id = f"{utcnow():%Y%m%dT%H%M%SZ}-{uuid.uuid4().hex[:6]}"
        self._seq = 0
        self.results: dict[str, StageCounts] = {}
        self.started_at = utcnow()
        self._log_handler: logging.Handler | None = None
        self.extra_info: dict = {}
        self.skipped: dict[str, str] = {}
        self._lock: Path | None = None
        self._current: dict[str, dict] = {}  # each stage's rows as its plan saw them (attempt counts)

    def inputs(self, stage: str) -> list[Item]:
        """The dataset's inputs of ``stage``, restricted by ``--only``, ``--shard`` and ``--limit``."""
        if self.opts.only:
            wanted = set(self.opts.only)
            return [i for i in super().inputs(stage, self.opts.shard) if i.asset_id in wanted][: self.opts.limit]
        return super().inputs(stage, self.opts.shard, self.opts.limit)

    def gave_up(self, row: dict | None, key: str) -> bool:
        """Whether ``row`` records that ``key`` used up its attempts (and is not to be retried)."""
        if row is None or row["key"] != key or row["status"] != STATUS_FAILED or row["reason"] != REASON_GAVE_UP:
            return False
        return not (self.opts.retry_failed or self.opts.only or self.opts.force)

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
        try:
            self._write_run_info(status)
        finally:
            mio.release_run(self._lock)
            self._lock = None
            if self._log_handler is not None:
                log.removeHandler(self._log_handler)
                self._log_handler.close()
                self._log_handler = None

    def _place(self, stage: str, item: Item, tmp: Path, outcome: Outcome) -> None:
        """Move a finished asset's artifacts into place (or clear stale ones)."""
        final = self.asset_dir(stage, item.asset_id)
        if outcome.status == STATUS_OK and outcome.artifacts:
            art.write_bytes(tmp / KEY_FILE, (item.key + "\n").encode())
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

    def _attempts(self, stage: str, item: Item, outcome: Outcome) -> int:
        """Tries under this key: one more than the previous row's when that row failed with the same key."""
        prev = self._current.get(stage, {}).get(item.asset_id)
        n = 1
        if prev is not None and prev["key"] == item.key and prev["status"] == STATUS_FAILED:
            n = (prev.get("attempts") or 1) + 1
        if outcome.status == STATUS_FAILED and n >= self.domain.runner.max_attempts:
            last = f"{outcome.reason}: {outcome.error}" if outcome.error else str(outcome.reason)
            outcome.reason, outcome.error = REASON_GAVE_UP, f"after {n} attempts (runner.max_attempts), last: {last}"
        return n

    def _row(self, stage, item: Item, outcome: Outcome) -> dict:
        st = self.by_name[stage]
        names = {f.name for f in st.fields}
        cols = {**item.base, **outcome.columns}
        unknown = sorted(set(cols) - names)
        attempts = self._attempts(stage, item, outcome)  # first: a last failed try becomes gave_up
        row = {
            "asset_id": item.asset_id,
            "status": outcome.status,
            "reason": outcome.reason,
            "error": outcome.error,
            "warnings": outcome.warnings,
            "key": item.key,
            "parent_key": item.parent_key,
            "stage_version": st.version,
            "config_hash": config_hash(self.cfg(stage)),
            "seed": item.seed,
            "duration_s": outcome.duration_s,
            "peak_rss_mb": outcome.peak_rss_mb,
            "attempts": attempts,
            "artifacts": [f"artifacts/{stage}/{item.asset_id}/{a}" for a in outcome.artifacts],
            "run_id": self.run_id,
            "finished_at": utcnow(),
        }
        if unknown:
            return {
                **row,
                "status": STATUS_FAILED,
                "reason": "bad_columns",
                "artifacts": [],
                "error": f"stage {stage} returned undeclared columns {unknown}",
            }
        try:
            pa.Table.from_pylist([{**row, **cols}], schema=st.schema)
        except (pa.ArrowException, TypeError, ValueError) as exc:
            return {
                **row,
                **item.base,
                "status": STATUS_FAILED,
                "reason": "bad_columns",
                "artifacts": [],
                "error": f"stage {stage} returned columns that do not fit its schema: {exc}",
            }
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
        mio.touch_run(self._lock)

    def _table_rows(self, stage: str, item: Item, outcome: Outcome, row: dict) -> dict[str, list[dict]]:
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
                r = {
                    **r,
                    "asset_id": item.asset_id,
                    "key": item.key,
                    "run_id": self.run_id,
                    "finished_at": row["finished_at"],
                }
                for c in st.path_columns:
                    if r.get(c):
                        r[c] = prefix + r[c]
                fixed.append(r)
            out[name] = fixed
        return out

    # ------------------------------------------------------------ a stage
    def plan(self, stage: str) -> Plan:
        """Sweep what a crashed run left behind and pick the inputs that are not done."""
        art_root = self.artifact_root(stage)
        art_root.mkdir(parents=True, exist_ok=True)
        for removed in mio.sweep_orphans(art_root) + mio.sweep_orphans(self.manifest_dir(stage)):
            log.info("removed leftover of a crashed run: %s", removed)
        items = self.inputs(stage)
        current = self.current_rows(stage)
        self._current[stage] = current
        todo = [
            i
            for i in items
            if self.opts.force
            or not (
                self.row_done(stage, current.get(i.asset_id), i.key) or self.gave_up(current.get(i.asset_id), i.key)
            )
        ]
        todo.sort(key=expected_cost, reverse=True)  # longest first: the stage's last asset ends soonest
        ref, cfg = stage_ref(self.by_name[stage]), self.cfg(stage)
        tmps = [art_root / mio.tmp_name(item.asset_id) for item in todo]
        tasks = [Task(n, ref, item.inp, cfg, item.seed, str(tmp)) for n, (item, tmp) in enumerate(zip(todo, tmps))]
        log.info("stage %s: %d inputs, %d done, %d to run", stage, len(items), len(items) - len(todo), len(todo))
        return Plan(stage, len(items), todo, tasks, tmps)

    def preflight(self, stage: str, plan: Plan) -> tuple[Plan, Unavailable | None]:
        """Check the environment once, before any asset (only when an asset to do
        needs it, see ``Stage.wants``): the modules the stage and its plugins
        declare, then the stage's own check. Raises :class:`Unavailable` with the
        fix. When some assets do not need what is missing, returns the plan without
        the ones that do and the error (marked ``partial``) to raise after the rest ran."""
        st = self.by_name[stage]
        wanted = [i for i in plan.todo if st.wants is None or st.wants(i.inp)]
        if not wanted:
            return plan, None
        workers = self.domain.runner.workers if self.opts.workers is None else self.opts.workers
        if workers != 0 and getattr(EXECUTORS.get(self.domain.runner.executor), "checks_nodes", False):
            return plan, None  # a cluster executor runs these checks on every node itself (execute)
        try:
            for what, modules, install in st.dependencies(self.cfg(stage)):
                require(what, modules, install)
            if st.preflight is not None:
                self.extra_info.setdefault("preflight", {})[stage] = st.preflight(self.cfg(stage))
        except Unavailable as exc:
            if st.wants is None or len(wanted) == len(plan.todo):
                raise
            exc.partial = True
            exc.args = (f"{exc} ({len(wanted)} of {len(plan.todo)} assets need it and stay pending)",)
            keep = [n for n, i in enumerate(plan.todo) if not st.wants(i.inp)]
            tasks = [dataclasses.replace(plan.tasks[n], task_id=k) for k, n in enumerate(keep)]
            return Plan(stage, plan.inputs, [plan.todo[n] for n in keep], tasks, [plan.tmps[n] for n in keep]), exc
        return plan, None

    def executor_for(self, plan: Plan):
        """The executor ``runner.executor`` names (in-process for ``--workers 0`` or no work)."""
        workers = self.domain.runner.workers if self.opts.workers is None else self.opts.workers
        name = self.domain.runner.executor
        if name not in EXECUTORS:
            raise ConfigError(f"runner.executor={name!r} is not registered; registered: {', '.join(EXECUTORS)}")
        return make_executor(name, workers if plan.todo else 0, self.domain.runner)

    def execute(self, plan: Plan, res: StageCounts, progress=None) -> None:
        """Run the plan's tasks, place each asset's artifacts and buffer its rows,
        flushing manifest parts as it goes."""
        stage = plan.stage
        st = self.by_name[stage]
        executor = self.executor_for(plan)
        if plan.todo and hasattr(executor, "preflight"):
            try:  # every node runs the stage's preflight and checks it sees the output folder
                self.extra_info.setdefault("preflight", {})[stage] = executor.preflight(
                    st, self.cfg(stage), self.artifact_root(stage)
                )
            except BaseException:
                executor.close()
                raise
        buffer: list[dict] = []
        extra: dict[str, list[dict]] = {name: [] for name in st.tables}
        last_flush = time.monotonic()
        bar = progress.start(stage, len(plan.todo), res.skipped) if progress is not None else None
        try:
            for outcome in executor.run(plan.tasks):
                item, tmp = plan.todo[outcome.task_id], plan.tmps[outcome.task_id]
                try:
                    self._place(stage, item, tmp, outcome)
                except OSError as exc:
                    outcome = Outcome(outcome.task_id, STATUS_FAILED, "artifact_write", f"{type(exc).__name__}: {exc}")
                    shutil.rmtree(tmp, ignore_errors=True)
                row = self._row(stage, item, outcome)
                for name, trows in self._table_rows(stage, item, outcome, row).items():
                    extra[name].extend(trows)
                buffer.append(row)
                if row["status"] == STATUS_OK and row["artifacts"]:
                    res.bytes += folder_bytes(self.asset_dir(stage, item.asset_id))
                res.counts[row["status"]] += 1
                if row["reason"]:
                    res.reasons[row["reason"]] += 1
                if row["status"] != STATUS_OK:
                    log.warning("%s %s %s: %s", stage, item.asset_id, row["status"], row["reason"])
                if bar is not None:
                    progress.advance(bar, row["status"])
                if (
                    len(buffer) >= self.domain.runner.flush_rows
                    or time.monotonic() - last_flush > self.domain.runner.flush_seconds
                ):
                    self._flush(stage, buffer, extra)
                    last_flush = time.monotonic()
                if self.opts.fail_fast and row["status"] == STATUS_FAILED:
                    raise FailFast(f"{stage} failed on {item.asset_id}: {row['reason']}: {row['error']}")
        finally:
            executor.close()
            if hasattr(executor, "info"):
                self.extra_info.setdefault("executor", {})[stage] = executor.info()
            self._flush(stage, buffer, extra)
            for tmp in plan.tmps:
                if tmp.exists():
                    shutil.rmtree(tmp, ignore_errors=True)
            if bar is not None:
                progress.stop(bar)

    def commit(self, stage: str) -> None:
        """Compact the stage's manifest and extra tables to one current row per asset."""
        st = self.by_name[stage]
        mio.compact(self.manifest_dir(stage), st.schema, f"{self.run_id}-{self._seq + 1:05d}c")
        self._seq += 1
        if st.tables:
            # keys are read under each table's lock; rows of other live runs (shards) stay, their main
            # rows may still be on the way
            live = mio.live_runs(self.root, exclude=self.run_id)
            for name, fields in st.tables.items():
                self._seq += 1
                mio.compact_table(
                    self.table_dir(name),
                    table_schema(fields),
                    lambda: self.current_keys(stage),
                    f"{self.run_id}-{self._seq:05d}c",
                    st.table_key(name),
                    live,
                )

    def run_stage(self, stage: str, progress=None) -> StageCounts:
        """Run ``stage`` on every input that is not done: plan, preflight, execute, commit."""
        res = StageCounts(stage)
        self.results[stage] = res
        t0 = time.monotonic()
        plan = self.plan(stage)
        res.inputs, res.skipped = plan.inputs, plan.inputs - len(plan.todo)
        try:
            plan, missing = self.preflight(stage, plan)
            self.execute(plan, res, progress)
        finally:
            res.seconds = time.monotonic() - t0
        self.commit(stage)
        log.info("stage %s done: %s", stage, res.to_dict())
        if missing is not None:
            raise missing
        return res

    def run(self, stage_names: list[str], progress=None) -> dict[str, StageCounts]:
        """Run the named stages in pipeline order, recording the run.

        Raises :class:`manifests.io.RunConflict`, before anything is written,
        when a live run on this folder works on overlapping assets.
        """
        self._lock = mio.register_run(self.root, self.run_id, self.opts.shard)
        try:
            self._open_run()
        except BaseException:
            mio.release_run(self._lock)
            raise
        status = "failed"
        try:
            if len(stage_names) == 1 and stage_names[0] not in self.by_name:
                self.skipped[stage_names[0]] = f"not part of domain {self.domain.name!r} (photo scenes only)"
            for name in [s.name for s in self.stages if s.name in stage_names]:
                try:
                    self.run_stage(name, progress)
                except Unavailable as exc:
                    if not (self.by_name[name].optional and len(stage_names) > 1):
                        raise
                    if not exc.partial:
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
