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

import dataclasses
import logging
import signal
import sys
import time
import uuid
from pathlib import Path

from manifests import compaction, packs, remote, store
from manifests import io as mio
from manifests.schemas import REASON_GAVE_UP, STATUS_FAILED, STATUS_OK, table_schema
from pipeline.config import DomainConfig
from pipeline.dataset import KEY_FILE, Dataset, Item, in_shard  # noqa: F401  (in_shard: re-exported)
from pipeline.errors import ConfigError, OutputUnwritable
from pipeline.executors import EXECUTORS, Outcome, Task, make_executor
from pipeline.faults import (  # noqa: F401  (Terminated: re-exported for the CLI)
    OUTPUT_ERRNOS,
    OUTPUT_REASONS,
    RUN_RECORD_RESERVE,
    SIGTERM_STATE,
    Terminated,
    catch_sigterm,
    is_output_fault,
    output_fault,
)
from pipeline.plan import FailFast, Plan, RunOptions, StageCounts, expected_cost
from pipeline.registry import stage_ref
from pipeline.rows import RowWriter
from pipeline.run_record import RunRecord, utcnow
from stages.base import Unavailable, require

log = logging.getLogger("volsurf")


class Runner(RunRecord, RowWriter, Dataset):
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
        self._said: set[str] = set()  # keys of the executor notes this run has said
        self.skipped: dict[str, str] = {}
        self._lock: Path | None = None
        self._current: dict[str, dict] = {}  # each stage's rows as its plan saw them (attempt counts)
        self.surveys: dict = {}  # stage -> dataset.Survey its plan saw
        self._wrote: dict[str, set] = {}  # stage -> assets this run placed artifacts of (in artifacts.layout)
        if remote.is_remote(self.root) and self.domain.artifacts.layout != "packed":
            raise ConfigError(
                f"--out {self.root}: on object storage an asset's artifacts are one pack per stage (a bucket has "
                "no rename to publish a folder of files with): --set artifacts.layout=packed"
            )

    def staging(self, stage: str) -> Path:
        """Where a stage's workers write an asset's pack before it is placed: beside the artifacts on a local
        output (placed by rename), in this machine's temp folder for a bucket (placed by one upload); one
        folder per output and stage, so the next run sweeps a killed writer's temporaries."""
        if not remote.is_remote(self.root):
            return self.artifact_root(stage)
        return remote.staging(self.root, stage)

    def workers_upload(self) -> bool:
        """Whether this run's workers upload their packs to the bucket themselves (a bucket output on an
        executor whose workers run elsewhere: Ray), so the driver's staging folder holds no pack."""
        workers = self.domain.runner.workers if self.opts.workers is None else self.opts.workers
        factory = EXECUTORS.get(self.domain.runner.executor)
        return remote.is_remote(self.root) and workers != 0 and getattr(factory, "uploads", False)

    def inputs(self, stage: str) -> list[Item]:
        """The dataset's inputs of ``stage``, restricted by ``--only``, ``--shard`` and ``--limit``
        (the survey, with what holds the other assets back, kept in ``surveys``)."""
        survey = self.survey(stage, self.opts.shard, None if self.opts.only else self.opts.limit)
        self.surveys[stage] = survey
        if self.opts.only:
            wanted = set(self.opts.only)
            return [i for i in survey.items if i.asset_id in wanted][: self.opts.limit]
        return survey.items

    def gave_up(self, row: dict | None, key: str) -> bool:
        """Whether ``row`` records that ``key`` used up its attempts (and is not to be retried)."""
        if row is None or row["key"] != key or row["status"] != STATUS_FAILED or row["reason"] != REASON_GAVE_UP:
            return False
        return not (self.opts.retry_failed or self.opts.only or self.opts.force)

    # -------------------------------------------------------------- stages
    def plan(self, stage: str) -> Plan:
        """Sweep what a crashed run left behind and pick the inputs that are not done."""
        art_root, uploads = self.staging(stage), self.workers_upload()
        if not uploads:  # else each worker writes in its own node's staging folder and sweeps it (ray_worker)
            art_root.mkdir(parents=True, exist_ok=True)
        folders = (
            ([] if uploads else [art_root])
            + [self.manifest_dir(stage)]
            + [self.table_dir(t) for t in self.by_name[stage].tables or {}]
        )
        for folder in folders:  # a killed run may leave a part in any of the stage's manifests
            for removed in mio.sweep_orphans(folder):
                log.info("removed leftover of a crashed run: %s", removed)
        items = self.inputs(stage)
        if self.by_name[stage].needs is None and self.census is not None:  # what became of each source entry
            from stages.sources.census import CENSUS_FILE

            mio.atomic_write_json(self.root / CENSUS_FILE, {"source": self.domain.source, **self.census.to_dict()})
        if self.by_name[stage].needs is None and self.scan_cache is not None and self.scan_cache.changed:
            from stages.sources.bucket_cache import SCAN_CACHE_FILE

            mio.atomic_write_bytes(self.root / SCAN_CACHE_FILE, self.scan_cache.to_bytes())
            log.info(
                "source scan: %d items from the cache, %d hashed from downloads",
                self.scan_cache.hits,
                self.scan_cache.misses,
            )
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
        layout = self.domain.artifacts.layout
        suffix = store.PACK_SUFFIX if layout == "packed" else ""
        # workers that upload themselves write where they run (Task.dest): the driver names no temporary
        tmps = [None if uploads else art_root / mio.tmp_name(item.asset_id + suffix) for item in todo]
        tasks = [
            Task(n, ref, item.inp, cfg, item.seed, str(tmp or ""), layout, item.key, self._dest(stage, item, uploads))
            for n, (item, tmp) in enumerate(zip(todo, tmps, strict=False))
        ]
        log.info("stage %s: %d inputs, %d done, %d to run", stage, len(items), len(items) - len(todo), len(todo))
        return Plan(stage, len(items), todo, tasks, tmps)

    def _dest(self, stage: str, item: Item, uploads: bool) -> str:
        """The object a worker that uploads its pack itself writes it to ('' when the driver places it)."""
        return str(self.new_pack(stage, item)) if uploads else ""

    def new_pack(self, stage: str, item: Item):
        """Where this run puts the asset's new pack: ``<asset_id>.zip`` locally (renamed in), on a bucket
        its unique name (:func:`manifests.packs.unique_pack`: never written twice)."""
        if remote.is_remote(self.root):
            return packs.unique_pack(self.artifact_root(stage), item.asset_id, item.key, self.run_id)
        return store.pack_path(self.asset_dir(stage, item.asset_id))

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

    def prestart(self) -> None:
        """Let the executor start what its workers need (a fork server, a cluster's workers) while this
        process plans: an executor factory's optional ``prestart(runner_cfg)``."""
        workers = self.domain.runner.workers if self.opts.workers is None else self.opts.workers
        start = getattr(EXECUTORS.get(self.domain.runner.executor), "prestart", None)
        if start is not None and workers != 0:
            start(self.domain.runner)

    def executor_for(self, plan: Plan):
        """The executor ``runner.executor`` names (in-process for ``--workers 0`` or no work)."""
        workers = self.domain.runner.workers if self.opts.workers is None else self.opts.workers
        name = self.domain.runner.executor
        if name not in EXECUTORS:
            raise ConfigError(f"runner.executor={name!r} is not registered; registered: {', '.join(EXECUTORS)}")
        if (
            getattr(EXECUTORS[name], "checks_nodes", False)
            and self.opts.workers is None
            and self.domain.runner.workers == type(self.domain.runner)().workers
        ):
            workers = None  # a cluster's own slots: the default (this machine's CPU count) caps nothing there
        return make_executor(name, workers if plan.todo else 0, self.domain.runner)

    def _say(self, executor, res: StageCounts) -> None:
        """Record the executor's slots on the stage; say each of its notes once a run (log, record, stderr)."""
        res.slots = getattr(executor, "slots", None)
        res.slots_limited_by = getattr(executor, "slots_limited_by", None)
        for key, text in getattr(executor, "notes", {}).items():
            self._note(key, text)

    def _note(self, key: str, text: str) -> None:
        if key not in self._said:
            self._said.add(key)
            log.warning("%s", text)
            self.extra_info.setdefault("notes", []).append(text)
            print(f"note: {text}", file=sys.stderr, flush=True)

    def _say_mixed(self, stage: str) -> None:
        """Say so when this run wrote assets of ``stage`` in ``artifacts.layout`` while others stay in the
        other layout (a folder run before the default became packed): the folder then holds both, which
        every reader reads (docs/storage.md), and the note names how to keep one."""
        wrote = self._wrote.get(stage, set())
        layout = self.domain.artifacts.layout
        stay = [a for a, held in self.layouts(stage).items() if held != layout] if wrote else []
        if stay:
            other = "files" if layout == "packed" else "packed"
            self._note(
                f"layout-{stage}",
                f"{stage}: {len(stay)} assets done earlier stay in the {other} layout while this run wrote "
                f"{len(wrote)} in the {layout} layout (artifacts.layout); every reader reads both. For one "
                f"layout: --force rewrites them all as {layout}, or --set artifacts.layout={other} keeps "
                f"writing {other}.",
            )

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
        if plan.todo:
            self._say(executor, res)
        buffer: list[dict] = []
        extra: dict[str, list[dict]] = {name: [] for name in st.tables}
        last_flush = time.monotonic()
        bar = progress.start(stage, len(plan.todo), res.skipped) if progress is not None else None
        try:
            for outcome in executor.run(plan.tasks):
                item, tmp = plan.todo[outcome.task_id], plan.tmps[outcome.task_id]
                if outcome.reason in OUTPUT_REASONS:  # the worker could not write: stop, charge nothing
                    _remove(tmp)
                    exc = OSError(OUTPUT_REASONS[outcome.reason], outcome.error, str(tmp))
                    raise self._full(stage, exc, plan, res)
                SIGTERM_STATE["filing"] = True  # a SIGTERM now waits until the placed asset's row is buffered
                try:
                    self._place(stage, item, tmp, outcome)
                except OSError as exc:
                    _remove(tmp)
                    if is_output_fault(exc, self.root):
                        raise self._full(stage, exc, plan, res) from None
                    outcome = Outcome(outcome.task_id, STATUS_FAILED, "artifact_write", f"{type(exc).__name__}: {exc}")
                finally:
                    SIGTERM_STATE["filing"] = False
                row = self._row(stage, item, outcome)
                for name, trows in self._table_rows(stage, item, outcome, row).items():
                    extra[name].extend(trows)
                buffer.append(row)
                self._say(executor, res)  # a note the executor came to mid-stage (Ray: measured memory)
                if SIGTERM_STATE.pop("pending", False):
                    raise Terminated("terminated by SIGTERM")
                if row["status"] == STATUS_OK and row["artifacts"]:
                    pack = self.new_pack(stage, item)
                    res.bytes += store.asset_bytes(pack.parent / pack.name[: -len(store.PACK_SUFFIX)])
                    self._wrote.setdefault(stage, set()).add(item.asset_id)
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
                    self._safe_flush(stage, buffer, extra, plan, res)
                    last_flush = time.monotonic()
                if self.opts.fail_fast and row["status"] == STATUS_FAILED:
                    raise FailFast(f"{stage} failed on {item.asset_id}: {row['reason']}: {row['error']}")
        finally:
            executor.close()
            if plan.todo:
                self._say(executor, res)
            if hasattr(executor, "info"):
                self.extra_info.setdefault("executor", {})[stage] = executor.info()
            try:
                self._safe_flush(stage, buffer, extra, plan, res)
            finally:
                for tmp in plan.tmps:
                    _remove(tmp)
            if bar is not None:
                progress.stop(bar)

    def _full(self, stage: str, exc: OSError, plan: Plan, res: StageCounts) -> OutputUnwritable:
        """The stop error of a full or read-only output, with the space the rest of the stage needs."""
        left = len(plan.todo) - sum(res.counts.values())
        per = res.bytes_per_asset()
        hint = (
            f"Stage {stage} wrote about {per / 1e6:.1f} MB per asset and {left} assets remain: "
            f"free at least {per * left / 1e6:.0f} MB"
            if per
            else ""
        )
        log.error("stage %s stopped: %s", stage, exc)
        return output_fault(exc, self.artifact_root(stage), hint, self.root) or OutputUnwritable(str(exc))

    def _safe_flush(self, stage: str, rows: list[dict], extra: dict, plan: Plan, res: StageCounts) -> None:
        """:meth:`_flush`, a full or read-only disk raised as :class:`OutputUnwritable` (the rows not
        written are redone by the next run, whose rows are then a clean run's)."""
        try:
            self._flush(stage, rows, extra)
        except OSError as exc:
            if not is_output_fault(exc, self.root):
                raise
            rows.clear()
            raise self._full(stage, exc, plan, res) from None

    def commit(self, stage: str) -> None:
        """Compact the stage's manifest and extra tables to one current row per asset; on a bucket, then
        delete the packs no current row names and abort the multipart uploads killed writers left, both
        once older than ``LOCK_STALE_S`` (:meth:`collect_garbage`)."""
        st = self.by_name[stage]
        compaction.compact(self.manifest_dir(stage), st.schema, f"{self.run_id}-{self._seq + 1:05d}c")
        self._seq += 1
        self.collect_garbage(stage)
        if st.tables:
            # keys are read under each table's lock; rows of other live runs (shards) stay, their main
            # rows may still be on the way
            live = mio.live_runs(self.root, exclude=self.run_id)
            for name, fields in st.tables.items():
                self._seq += 1
                compaction.compact_table(
                    self.table_dir(name),
                    table_schema(fields),
                    lambda: self.current_keys(stage),
                    f"{self.run_id}-{self._seq:05d}c",
                    st.table_key(name),
                    live,
                )

    def collect_garbage(self, stage: str, now: float | None = None) -> None:
        """On a bucket: delete the stage's packs that no current row names (a rerun's predecessors, a
        killed writer's), each once it is older than ``LOCK_STALE_S`` and its asset's current row too (a
        live writer's pack has no row yet; a reader of the older rows keeps its pack that long), and abort
        the incomplete multipart uploads under the domain older than that (docs/storage.md). ``now``:
        the time the ages are taken at (default: the clock when called)."""
        if not remote.is_remote(self.root):
            return
        rows = self.current_rows(stage, ["asset_id", "key", "run_id", "finished_at"])
        when = {a: (r["key"], r["run_id"], _epoch(r["finished_at"])) for a, r in rows.items()}
        now = time.time() if now is None else now
        for pack in packs.collect(self.artifact_root(stage), when, mio.LOCK_STALE_S, now):
            log.info("removed a pack no current row names: %s", pack)
        for key in remote.abort_stale_uploads(self.root, mio.LOCK_STALE_S, now):
            log.info("aborted an abandoned multipart upload: %s", key)

    def run_stage(self, stage: str, progress=None) -> StageCounts:
        """Run ``stage`` on every input that is not done: plan, preflight, execute, commit."""
        res = StageCounts(stage)
        self.results[stage] = res
        t0 = time.monotonic()
        plan = self.plan(stage)
        res.inputs, res.skipped = plan.inputs, plan.inputs - len(plan.todo)
        if stage in self.surveys:
            sv = self.surveys[stage]
            res.waiting, res.passing, res.empty = sv.waiting, sv.passing, sv.empty
        try:
            plan, missing = self.preflight(stage, plan)
            self.execute(plan, res, progress)
            self._say_mixed(stage)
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
        self.prestart()
        try:
            self._lock = mio.register_run(self.root, self.run_id, self.opts.shard)
        except OSError as exc:
            raise output_fault(exc, self.root) or exc from None
        try:
            self._open_run(stage_names)
        except BaseException as exc:
            fault = output_fault(exc, self.root)
            if fault is None:
                mio.release_run(self._lock)
                raise
            try:  # never a record stuck at running; the disk may refuse even these
                (self.root / "runs" / f"{self.run_id}.json").unlink(missing_ok=True)
                mio.release_run(self._lock)
            except OSError:
                pass
            if self._log_handler is not None:
                log.removeHandler(self._log_handler)
                self._log_handler.close()
                self._log_handler = None
            raise fault from None
        status = "failed"
        previous = catch_sigterm()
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
        except OSError as exc:
            fault = output_fault(exc, self.root)
            if fault is None:
                raise
            raise fault from None
        except KeyboardInterrupt:  # Ctrl-C, or SIGTERM (Terminated): what is done was flushed on the way out
            status = "interrupted"
            raise
        finally:
            if previous is not None:
                signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second SIGTERM must not cut the close short
            try:
                self.close(status)
            finally:
                if previous is not None:
                    signal.signal(signal.SIGTERM, previous)
        return self.results


def _remove(tmp) -> None:
    """Remove a task's temporary artifacts (None: the worker wrote them on its own machine and removed them)."""
    if tmp is not None:
        store.remove(tmp)


def _epoch(t) -> float | None:
    """Seconds since the epoch of a row's timestamp (None when it has none)."""
    if t is None:
        return None
    return t.timestamp() if hasattr(t, "timestamp") else float(t)
