"""A domain folder as data: its layout, tables, keys, done-ness and reads.

Layout of a domain folder (``<out>/<domain>/``)::

    config.json                      resolved config the folder was built with: each stage's
                                     section from the latest run of it (pipeline.recorded)
    census.json                      what the latest ingest made of every entry under the source
    source_scan.parquet              a bucket source's items by object identity: what the next scan
                                     takes instead of downloading (stages.sources.bucket_cache)
    manifests/<stage>/part-*.parquet one row per asset (see manifests/README.md)
    manifests/<table>/part-*.parquet a stage's extra tables (e.g. ``views``)
    artifacts/<stage>/<asset_id>.zip the files a stage wrote, as the members of one pack, plus ``.key``
                                     (artifacts.layout = packed, the default; manifests.store)
    artifacts/<stage>/<asset_id>/…   the same as files in a folder (artifacts.layout = files)
    runs/<run_id>.json, .log         what ran, with versions and counts
    locks/run-<run_id>.json          runs working on the folder now (manifests.io.register_run)

A row is done when its key is the expected one, its status is ``ok`` or
``rejected``, and its artifact folder (or pack) exists holding every listed
file and a ``.key`` with that key.

:class:`Dataset` only reads: the read-only commands (``status``,
``validate``, ``export``, ``card``, ``failures``, ``view``) use it alone,
under the folder's recorded config (:mod:`pipeline.recorded`), and never
create a run id or a run log. :class:`pipeline.runner.Runner` schedules and writes on top
of it.
"""

from __future__ import annotations

import collections
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow.compute as pc

from manifests import io as mio
from manifests import packs, remote, scan, store
from manifests.schemas import DONE_STATUSES, STATUS_FAILED, STATUS_OK, STATUS_REJECTED, table_schema
from pipeline.config import DomainConfig
from pipeline.errors import ConfigError
from pipeline.keys import asset_seed, stage_key
from pipeline.registry import STAGES, chain, domain_stages
from stages.base import AssetInput

#: File in each artifact folder holding the key of the row that made it.
KEY_FILE = ".key"
#: The columns that say what a row decided (:meth:`Dataset.outcomes`).
OUTCOME_COLUMNS = ("asset_id", "key", "status", "reason")
#: Those and the ones that say whether it is done (:meth:`Dataset.row_done`: its artifacts, and the run
#: that wrote it, which names its pack on a bucket): all that ``volsurf status`` reads of a manifest whose
#: rows no ``Stage.applies_to`` judges.
DONE_COLUMNS = (*OUTCOME_COLUMNS, "artifacts", "run_id")
#: What every row :meth:`Dataset.chained_rows` keeps holds.
CHAIN_COLUMNS = ("asset_id", "key", "status", "parent_key")
#: Rows turned into Python at a time by :meth:`Dataset.outcomes` (the artifact lists of a batch only).
OUTCOME_BATCH = 1024


@dataclass
class Item:
    """One asset a stage can run on: its expected key and seed, its input, and
    the columns the source gave it (first stage only)."""

    asset_id: str
    key: str
    seed: int
    inp: AssetInput
    base: dict
    parent_key: str = ""


@dataclass
class Survey:
    """The inputs of one stage, and what holds the other upstream assets back.

    Attributes
    ----------
    items : list of Item
      Assets the stage can run on (after ``--shard`` and ``--limit``).
    waiting : Counter of str to int
      Assets without a current done row in an upstream stage, by the first such
      stage (not run on them yet, or run under another config).
    passing : int
      Assets the stage does not apply to (``Stage.applies_to``): they pass it by.
    empty : str or None
      The first stage, when it holds no row at all yet (nothing to wait on by asset).
    """

    stage: str
    items: list = field(default_factory=list)
    waiting: collections.Counter = field(default_factory=collections.Counter)
    passing: int = 0
    empty: str | None = None


def in_shard(asset_id: str, shard: tuple[int, int] | None) -> bool:
    """Whether an asset belongs to shard ``(i, n)`` (0 <= i < n)."""
    if shard is None:
        return True
    i, n = shard
    return int(asset_id[:12], 16) % n == i


class Dataset:
    """The domain folder ``<out>/<domain.name>`` of a resolved config.

    Parameters
    ----------
    domain : DomainConfig
    out : Path
      Dataset root; the domain folder is ``out / domain.name``.
    stages : list of Stage, optional
      Pipeline order (default: the registry's), less the stages that do not
      apply to the domain (``Stage.applies``).
    """

    def __init__(self, domain: DomainConfig, out: Path, stages: list | None = None):
        self.domain = domain
        self.stages = domain_stages(list(stages or STAGES), domain)
        self.by_name = {s.name: s for s in self.stages}
        self.root = remote.as_root(out) / domain.name  # a local folder, or a prefix on a bucket (s3://)
        self.census = None  # the census of the latest scan of the source (stages.sources.census)
        self.scan_cache = None  # a bucket source's scan cache, as the latest scan left it (bucket_cache)

    # ----------------------------------------------------------------- paths
    def manifest_dir(self, stage: str) -> Path:
        return self.root / "manifests" / stage

    def table_dir(self, table: str) -> Path:
        return self.root / "manifests" / table

    def artifact_root(self, stage: str) -> Path:
        return self.root / "artifacts" / stage

    def asset_dir(self, stage: str, asset_id: str) -> Path:
        return self.artifact_root(stage) / asset_id

    def row_dir(self, stage: str, row: dict) -> Path:
        """The artifact folder of ``row``: :meth:`asset_dir`, or on a bucket the folder named after the
        row's own pack (``<asset_id>~<key16>~<run_id>``, :func:`manifests.packs.row_folder`)."""
        if not remote.is_remote(self.root):
            return self.asset_dir(stage, row["asset_id"])
        return packs.row_folder(self.artifact_root(stage), row["asset_id"], row["key"], row.get("run_id"))

    def _bind(self, stage: str, table) -> None:
        """On a bucket: list the stage's packs once, now that its rows are read, and resolve each asset's
        paths to the pack its row names (:func:`manifests.packs.bind`)."""
        if remote.is_remote(self.root) and table is not None and {"key", "run_id"} <= set(table.column_names):
            cols = [table.column(c).to_pylist() for c in ("asset_id", "key", "run_id")]
            packs.bind(self.artifact_root(stage), zip(*cols, strict=True))

    def layouts(self, stage: str) -> dict[str, str]:
        """Asset id -> the layout (``files``, ``packed``) its artifacts of ``stage`` are in, from one listing
        of the stage's folder (no stat per asset); temporaries left out."""
        out: dict[str, str] = {}
        if remote.is_remote(self.root):  # a bucket holds packs only: the files layout is refused there
            return out
        try:
            entries = list(os.scandir(self.artifact_root(stage)))
        except FileNotFoundError:
            return out
        for e in entries:
            if e.name.startswith(mio.TMP_PREFIX):
                continue
            if e.name.endswith(store.PACK_SUFFIX) and e.is_file():
                out[e.name[: -len(store.PACK_SUFFIX)]] = "packed"
            elif e.is_dir():
                out[e.name] = "files"
        return out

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

    # ----------------------------------------------------------------- reads
    def current_rows(self, stage: str, columns=None, assets=None) -> dict[str, dict]:
        """The latest manifest row of every asset of ``stage`` (``columns``: only those, and the ones
        that pick the latest row; the others are never read; ``assets``, a pyarrow array of ids: only theirs)."""
        table = mio.read_stage(self.manifest_dir(stage), self.by_name[stage].schema, columns, assets)
        if table is None:
            return {}
        self._bind(stage, table)
        return {r["asset_id"]: r for r in table.to_pylist()}

    def outcomes(self, stage: str) -> tuple[dict[str, dict], dict[str, str]]:
        """The latest row of every asset of ``stage`` in :data:`OUTCOME_COLUMNS`, and asset id -> key of
        those that are done (:meth:`row_done` with their own key). The artifact lists are checked
        :data:`OUTCOME_BATCH` rows at a time and not kept: memory a few hundred bytes an asset."""
        rows: dict[str, dict] = {}
        done: dict[str, str] = {}
        for r in self._with_artifacts(stage, OUTCOME_COLUMNS):
            if self.row_done(stage, r, r["key"]):
                done[r["asset_id"]] = r["key"]
            rows[r["asset_id"]] = {c: r[c] for c in OUTCOME_COLUMNS}
        return {a: rows[a] for a in sorted(rows)}, {a: done[a] for a in sorted(done)}

    def _with_artifacts(self, stage: str, columns, ok_only: bool = False):
        """The latest row of every asset of ``stage`` (``ok_only``: of those ok) in ``columns`` and
        ``artifacts``, part by part (not in asset order): the artifact lists are read
        :data:`manifests.io.SCAN_BATCH` rows of a part at a time, and only the latest rows' turned into Python."""
        import numpy as np
        import pyarrow as pa

        paths: list = []
        extra = [c for c in ("key", "run_id") if c not in columns]  # what names an asset's pack on a bucket
        table = mio.read_stage(
            self.manifest_dir(stage), self.by_name[stage].schema, [*columns, *extra], paths_out=paths
        )
        if table is None:
            return
        self._bind(stage, table)
        table = table.drop_columns([c for c in extra if c in table.column_names])
        if ok_only:
            table = table.filter(pc.equal(table.column("status"), STATUS_OK))
        parts, numbers = table.column("_part").to_numpy(), table.column("_row").to_numpy()
        lean = table.drop_columns(["_part", "_row"])
        for p in np.unique(parts):
            at = np.flatnonzero(parts == p)
            at = at[np.argsort(numbers[at], kind="stable")]
            want, k, offset = numbers[at], 0, 0
            for batch in scan.part_batches(paths[p], ["artifacts"]):
                hi = int(np.searchsorted(want, offset + batch.num_rows))
                if hi > k:
                    rows = lean.take(pa.array(at[k:hi])).to_pylist()
                    if batch.num_columns:
                        arts = batch.column(0).take(pa.array(want[k:hi] - offset)).to_pylist()
                    else:  # a part written before the column existed
                        arts = [None] * len(rows)
                    for r, a in zip(rows, arts, strict=True):
                        r["artifacts"] = a
                        yield r
                k, offset = hi, offset + batch.num_rows

    def table_rows(self, stage: str, table: str, columns=None) -> list[dict]:
        """Rows of a stage's extra table that belong to each asset's current ok row
        (paths relative to the domain folder); ``columns``: only those (see :meth:`current_table`)."""
        t = self.current_table(stage, table, columns)
        return [] if t is None else t.to_pylist()

    def current_table(self, stage: str, table: str, columns=None, assets=None, keys=None):
        """:meth:`table_rows` as a pyarrow table, sorted by asset, key and natural key; None when the table has
        no part. ``columns``: only those, with ``asset_id`` (the columns that pick the rows are read, then
        dropped); ``assets`` (a pyarrow array of ids): only theirs; ``keys``: :meth:`current_keys`, if read."""
        st = self.by_name[stage]
        natural = st.table_key(table)
        picks = None if columns is None else ["asset_id", "key", "run_id", "finished_at", *natural, *columns]
        picks = None if picks is None else list(dict.fromkeys(picks))
        t = mio.read_raw(self.table_dir(table), table_schema(st.tables[table]), picks, assets)
        if t is None:
            return None
        t = mio.current_table(t, self.current_keys(stage) if keys is None else keys, natural).drop_columns(["_part"])
        return t if columns is None else t.select(list(dict.fromkeys(["asset_id", *columns])))

    def current_keys(self, stage: str) -> dict[str, str]:
        """Asset id to the key of its current ok row in ``stage``'s manifest."""
        table = mio.read_stage(self.manifest_dir(stage), self.by_name[stage].schema, ("key", "status"))
        if table is None:
            return {}
        ok = table.filter(pc.equal(table.column("status"), STATUS_OK))
        return dict(zip(ok.column("asset_id").to_pylist(), ok.column("key").to_pylist(), strict=True))

    def input_table(self, stage: str, table: str) -> dict[str, list[dict]]:
        """A stage's extra-table rows by asset, as a downstream stage reads them:
        path columns relative to the producing stage's asset folder."""
        cols = self.by_name[stage].path_columns
        grouped: dict[str, list] = {}
        for r in self.table_rows(stage, table):
            prefix = f"artifacts/{stage}/{r['asset_id']}/"
            for c in cols:
                if isinstance(r.get(c), str) and r[c].startswith(prefix):
                    r[c] = r[c][len(prefix) :]
            grouped.setdefault(r["asset_id"], []).append(r)
        return grouped

    def row_done(self, stage: str, row: dict | None, key: str) -> bool:
        """Whether ``row`` records ``key`` as done with its artifacts in place."""
        if row is None or row["key"] != key or row["status"] not in DONE_STATUSES:
            return False
        arts = row.get("artifacts") or []
        if not arts:
            return True
        folder = self.row_dir(stage, row)
        if remote.is_remote(self.root) and packs.listed_own(folder, row["asset_id"], key, row.get("run_id")):
            return True  # the row's own pack, listed: no request reads it (``validate`` still opens every pack)
        if store.read_key(folder) != key:  # the folder's .key, or the pack's (None: absent, or a cut pack)
            return False
        prefix = f"artifacts/{stage}/{row['asset_id']}/"
        if all(a.startswith(prefix) for a in arts):
            return store.has_all(folder, [a[len(prefix) :] for a in arts])
        return all(store.exists(self.root / a) for a in arts)

    def applies_to(self, stage: str, asset_id: str, rows: dict[str, dict]) -> bool:
        """Whether ``stage`` applies to an asset (``Stage.applies_to``), judged on the asset's
        rows of the stages before it in ``rows`` (stage -> asset id -> row)."""
        test = self.by_name[stage].applies_to
        if test is None:
            return True
        ups = chain(self.stages, stage)[:-1]
        before = {s.name: rows[s.name][asset_id] for s in ups if asset_id in rows.get(s.name, {})}
        try:
            return bool(test(AssetInput(asset_id=asset_id, rows=before)))
        except KeyError:  # the rows it judges by are not there: count the stage in
            return True

    def chained_rows(self, columns: dict[str, tuple] | None = None) -> dict[str, dict[str, dict]]:
        """Per stage, the ok rows with their artifacts in place that continue their asset's
        chain: a row's ``parent_key`` is the key of the asset's row so chained in the stage
        before, or, past a stage that does not apply to the asset, the key that stage would
        have. A chain made in one piece, whatever ``--set`` flags made it: a stage re-run
        upstream without its downstream breaks it there.

        ``columns`` (stage -> columns): each row holds only those, with ``asset_id``, ``key``, ``status`` and
        ``parent_key`` (a stage not named: only those), its artifact list checked :data:`OUTCOME_BATCH` rows at
        a time and dropped; the rows an ``applies_to`` judges are whole. Default: every row whole."""
        judged = set().union(*(self._judged(s.name) for s in self.stages))
        cur: dict[str, dict] = {}
        head: dict[str, str] | None = None  # asset -> key of its chain so far
        for st in self.stages:
            keep = None if columns is None or st.name in judged else columns.get(st.name, ())
            rows = self._chain_candidates(st.name, keep)
            if head is None:
                cur[st.name], head = rows, {a: r["key"] for a, r in rows.items()}
                continue
            kept = {}
            for a, parent in list(head.items()):
                if not self.applies_to(st.name, a, cur):
                    head[a] = stage_key(st, self.cfg(st.name), asset_seed(self.domain.seed, a, st.name), parent)
                elif a in rows and rows[a].get("parent_key") == parent:
                    kept[a], head[a] = rows[a], rows[a]["key"]
                else:
                    del head[a]
            cur[st.name] = kept
        return cur

    def _chain_candidates(self, stage: str, keep) -> dict[str, dict]:
        """The latest ok rows of ``stage`` with their artifacts in place, by asset: whole (``keep`` None), or
        in ``keep`` and :data:`CHAIN_COLUMNS` only (:meth:`_with_artifacts`)."""
        if keep is None:
            rows = self.current_rows(stage)
            return {a: r for a, r in rows.items() if r["status"] == STATUS_OK and self.row_done(stage, r, r["key"])}
        wanted = list(dict.fromkeys([*CHAIN_COLUMNS, *keep]))
        out: dict[str, dict] = {}
        for r in self._with_artifacts(stage, [c for c in wanted if c != "artifacts"], ok_only=True):
            if self.row_done(stage, r, r["key"]):
                out[r["asset_id"]] = {c: r[c] for c in wanted}
        return {a: out[a] for a in sorted(out)}

    # ---------------------------------------------------------------- inputs
    def source_items(self):
        from stages.ingest import enumerate_source

        if not self.domain.source:
            raise ConfigError(
                f"domain {self.domain.name!r} has no source: pass --source PATH (a folder of meshes) "
                f"or set source in {self.domain.preset}"
            )
        from stages.sources.census import Census

        census = Census()
        # the dataset (this domain's folder and --out) is never read back as source when it lies inside it
        exclude = (self.root, self.root.parent)  # a folder's scan skips a bucket's prefixes, and the reverse
        cache = None
        if remote.is_url(self.domain.source):
            from stages.sources.bucket_cache import SCAN_CACHE_FILE, ScanCache

            # what the last scan of the bucket hashed: unchanged objects are not downloaded again
            cache = ScanCache.read(self.root / SCAN_CACHE_FILE, self.domain.source)
        cfg = self.cfg(self.stages[0].name)
        items = enumerate_source(self.domain.source, cfg, self.domain.seed, census, exclude, cache)
        self.census = census if not self.domain.source.startswith("generator:") else None
        self.scan_cache = cache
        return items

    def read_census(self) -> dict | None:
        """The census the latest ingest run recorded (``census.json``), or None."""
        from stages.sources.census import CENSUS_FILE

        try:
            return json.loads((self.root / CENSUS_FILE).read_text())
        except (OSError, ValueError):
            return None

    def inputs(self, stage: str, shard: tuple[int, int] | None = None, limit: int | None = None) -> list[Item]:
        """Assets ``stage`` can run on: for the first stage, the source items;
        for the others, assets whose every upstream row that applies to them
        is current and ok (see :meth:`survey`)."""
        return self.survey(stage, shard, limit).items

    def survey(
        self,
        stage: str,
        shard: tuple[int, int] | None = None,
        limit: int | None = None,
        counts_only: bool = False,
        known: dict | None = None,
    ) -> Survey:
        """The inputs of ``stage`` and, of the assets upstream holds, why the others are not
        inputs: waiting on an upstream stage (no current done row there), or passing
        ``stage`` by (it does not apply to them, ``Stage.applies_to``). An upstream stage
        that does not apply to an asset is stepped over for it. Assets an upstream stage
        rejected or failed are neither: they are decided.

        ``counts_only`` (``volsurf status``): the same items, counts and keys, but their inputs hold
        no extra tables and no artifact folders; an upstream manifest no ``applies_to`` judges is
        taken from ``known`` (stage -> :meth:`outcomes`, read once by the caller; else read in
        :data:`DONE_COLUMNS`), and every stage's done-ness in ``known`` is taken from there: memory
        that does not grow with the views of an asset or the columns of a stage, and a pack checked
        once per command. Not for running a stage."""
        st = self.by_name[stage]
        out = Survey(stage)
        if st.needs is None:
            for src in self.source_items():
                key, seed = self.key_chain(src.asset_id, stage)[stage]
                inp = AssetInput(asset_id=src.asset_id, source=src.spec)
                out.items.append(Item(src.asset_id, key, seed, inp, dict(src.columns), src.asset_id))
        else:
            ups = [s.name for s in chain(self.stages, stage)[:-1]]
            judged = self._judged(stage) if counts_only else set(ups)
            known = {u: v for u, v in (known or {}).items() if u in ups}
            rows = {
                u: self.current_rows(u, None if u in judged else DONE_COLUMNS)
                if u in judged or u not in known
                else known[u][0]
                for u in ups
            }
            done = {u: known[u][1] for u in known}  # a judged stage's rows are whole, its done-ness known
            tables = {} if counts_only else {n: self.input_table(u, n) for u in ups for n in self.by_name[u].tables}
            out.empty = None if rows[ups[0]] else ups[0]
            for asset_id in sorted(rows[ups[0]]):
                keys = self.key_chain(asset_id, stage)
                upstream = self._upstream(asset_id, ups, rows, keys, out, done)
                if upstream is None:
                    continue
                if st.applies_to is not None and not st.applies_to(AssetInput(asset_id=asset_id, rows=upstream)):
                    out.passing += 1
                    continue
                key, seed = keys[stage]
                inp = AssetInput(
                    asset_id=asset_id,
                    rows=upstream,
                    artifact_dirs={} if counts_only else {u: self.row_dir(u, r) for u, r in upstream.items()},
                    tables={name: grouped.get(asset_id, []) for name, grouped in tables.items()},
                )
                out.items.append(Item(asset_id, key, seed, inp, {}, keys[ups[-1]][0]))
        out.items = [i for i in out.items if in_shard(i.asset_id, shard)]
        if limit is not None:
            out.items = out.items[:limit]
        return out

    def _done(self, stage: str, row: dict, key: str, done: dict) -> bool:
        """:meth:`row_done`, from ``done`` (stage -> asset id -> key of its done row) where it holds the stage."""
        return done[stage].get(row["asset_id"]) == key if stage in done else self.row_done(stage, row, key)

    def _judged(self, stage: str) -> set[str]:
        """The stages before ``stage`` whose rows an ``applies_to`` of a stage after them (down to
        ``stage``) judges: their rows are read whole."""
        names = [s.name for s in chain(self.stages, stage)]
        out: set[str] = set()
        for i, s in enumerate(chain(self.stages, stage)):
            if s.applies_to is not None:
                out.update(names[:i])
        return out

    def _upstream(
        self, asset_id: str, ups: list[str], rows: dict, keys: dict, survey: Survey, done: dict
    ) -> dict | None:
        """The asset's upstream rows that apply to it, all current and ok; None (counted in
        ``survey.waiting`` when not decided) at the first one that is not. ``done``: stage -> asset id
        -> key of its done row (:meth:`outcomes`), for the stages whose rows lack their artifacts."""
        upstream: dict[str, dict] = {}
        for u in ups:
            applies_to = self.by_name[u].applies_to
            if applies_to is not None and not applies_to(AssetInput(asset_id=asset_id, rows=upstream)):
                continue  # transparent for this asset
            r = rows[u].get(asset_id)
            if r is not None and r["key"] == keys[u][0] and r["status"] in (STATUS_REJECTED, STATUS_FAILED):
                return None  # decided upstream
            if r is None or r["status"] != STATUS_OK or not self._done(u, r, keys[u][0], done):
                survey.waiting[u] += 1
                return None
            upstream[u] = r
        return upstream
