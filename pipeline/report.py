"""``volsurf status`` and ``volsurf validate``: what a domain folder holds (reads a
:class:`~pipeline.dataset.Dataset` only; a :class:`~pipeline.runner.Runner` is one too)."""

from __future__ import annotations

import collections
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import pyarrow as pa
import pyarrow.compute as pc

from manifests import io as mio
from manifests import remote, scan, store
from manifests.schemas import COMMON_NAMES, DONE_STATUSES, REASON_GAVE_UP, STATUS_FAILED, STATUS_OK, STATUS_REJECTED
from pipeline.dataset import Dataset
from pipeline.errors import ConfigError
from stages.sources import SourceError


@dataclass
class StageStatus:
    """Counts of one stage against the current config."""

    stage: str
    ok: int = 0
    rejected: int = 0
    failed: int = 0
    pending: int | None = 0
    stale: int = 0
    reasons: list = field(default_factory=list)
    note: str = ""
    passing: int = 0  # assets the stage does not apply to (they pass it by)

    @property
    def yield_share(self) -> float | None:
        """Share of the assets this stage decided (ok, rejected or failed) that are ok."""
        done = self.ok + self.rejected + self.failed
        return self.ok / done if done else None


def status(ds: Dataset) -> list[StageStatus]:
    """Per stage: ok / rejected / failed rows with the current key, pending
    inputs (not done yet), stale rows (made under another config), top reasons.
    """
    out = []
    known: dict[str, tuple[dict, dict]] = {}  # stage -> its outcomes, read once: each pack checked once
    for st in ds.stages:
        s = StageStatus(st.name)
        rows, done = known[st.name] = ds.outcomes(st.name)
        try:
            survey = ds.survey(st.name, counts_only=True, known=known)
            items, s.passing = survey.items, survey.passing
        except (ConfigError, SourceError) as exc:
            items, s.pending, s.note = None, None, str(exc)
        expected = {i.asset_id: i.key for i in items} if items is not None else {}
        reasons = collections.Counter()
        for asset_id, row in rows.items():
            key = expected.get(asset_id) or ds.key_chain(asset_id, st.name)[st.name][0]
            if row["key"] != key:
                s.stale += 1
                continue
            if row["status"] == STATUS_FAILED or done.get(asset_id) == key:
                setattr(s, row["status"], getattr(s, row["status"]) + 1)
                if row["reason"]:
                    reasons[row["reason"]] += 1
            else:
                s.stale += 1
        if items is not None:
            s.pending = sum(
                1 for i in items if not (done.get(i.asset_id) == i.key or _gave_up(rows.get(i.asset_id), i.key))
            )
        s.reasons = reasons.most_common(3)
        out.append(s)
        items = expected = survey = None  # not held while the next stage's manifests are read
    return out


def census_line(ds: Dataset) -> str | None:
    """What the latest ingest made of every entry under the source (``census.json``), in one line;
    else the census of the scan ``status`` just made (no ingest run has recorded one yet); else None."""
    from stages.sources.census import summary_line

    recorded = ds.read_census()
    if recorded is not None:
        return summary_line(recorded)
    if ds.census is not None:
        return summary_line(ds.census.to_dict()) + " (scanned now; no ingest run recorded it)"
    return None


def _gave_up(row: dict | None, key: str) -> bool:
    return row is not None and row["key"] == key and row["status"] == STATUS_FAILED and row["reason"] == REASON_GAVE_UP


#: Lines of a failed row's error (its stderr tail) ``volsurf failures`` shows.
ERROR_TAIL_LINES = 12


@dataclass
class FailureGroup:
    """The current failed rows of one stage with one reason."""

    stage: str
    reason: str
    assets: list = field(default_factory=list)
    attempts: list = field(default_factory=list)
    example_error: str = ""
    last_reasons: collections.Counter = field(default_factory=collections.Counter)

    def tail(self, lines: int = ERROR_TAIL_LINES) -> str:
        return "\n".join((self.example_error or "").strip().splitlines()[-lines:])


def _last_reason(error: str | None) -> str:
    # a gave_up row's error reads "after N attempts (runner.max_attempts), last: <reason>: <error>"
    if error and ", last: " in error:
        return error.split(", last: ", 1)[1].split(":", 1)[0].strip()
    return "?"


def failures(ds: Dataset) -> list[FailureGroup]:
    """Failed rows with the current key, grouped by stage and reason (largest group first
    within a stage); for ``gave_up`` the reasons of the last tries are counted too."""
    out = []
    for st in ds.stages:
        groups: dict[str, FailureGroup] = {}
        for asset_id, row in sorted(ds.current_rows(st.name).items()):
            if row["status"] != STATUS_FAILED or row["key"] != ds.key_chain(asset_id, st.name)[st.name][0]:
                continue
            g = groups.setdefault(row["reason"] or "?", FailureGroup(st.name, row["reason"] or "?"))
            if not g.assets:
                g.example_error = row["error"] or ""
            g.assets.append(asset_id)
            g.attempts.append(row.get("attempts") or 1)
            if row["reason"] == REASON_GAVE_UP:
                g.last_reasons[_last_reason(row["error"])] += 1
        out += sorted(groups.values(), key=lambda g: (-len(g.assets), g.reason))
    return out


def stage_command(stage: str, domain: str, out, source: str | None = None, overrides=(), extra=()) -> str:
    """The command line of one stage with a domain, folder, source and ``--set`` values."""
    import shlex

    parts = ["volsurf", stage, "--domain", str(domain), "--out", str(out)]
    if source:
        parts += ["--source", str(source)]
    for o in overrides:
        parts += ["--set", o]
    return shlex.join([*parts, *extra])


def reproduce_command(
    stage: str, asset_id: str, domain: str, out, source: str | None = None, overrides: tuple = ()
) -> str:
    """The command that runs one asset of one stage again, in this process (a debugger works)."""
    return stage_command(stage, domain, out, source, overrides, ["--only", asset_id, "--workers", "0"])


def held_back(results: dict, root, domain: str, out, source: str | None = None, overrides=()) -> list[str]:
    """Lines on what kept a run's stages from assets (``StageCounts.waiting``, ``passing``,
    ``empty``), each naming the command to run first: never a silent ``inputs 0``."""
    lines = []
    for name, r in results.items():
        if r.empty:
            lines.append(
                f"{name}: {r.empty} has no rows in {root} yet: run "
                f"{stage_command(r.empty, domain, out, source, overrides)} first"
            )
        if r.passing:
            lines.append(f"{name}: does not apply to {r.passing} asset{'s' if r.passing > 1 else ''} (they pass it by)")
        for up, n in r.waiting.items():
            lines.append(
                f"{name}: {n} asset{'s wait' if n > 1 else ' waits'} on {up} (no current row there: not run on "
                f"{'them' if n > 1 else 'it'} yet, or run under another config): run "
                f"{stage_command(up, domain, out, source, overrides)} first"
            )
    return lines


#: Packs ``validate`` opens at once on a bucket, each open one ranged GET (one after another, the 6.8 M
#: requests of 1M assets take 38 h at 20 ms a request; 16 at once, about 2.4 h). A local folder: one at a time.
BUCKET_REQUESTS = 16


def _each(ds: Dataset, fn, items: list) -> list:
    """``fn`` of each item, in order; on a bucket :data:`BUCKET_REQUESTS` at a time (threads that wait on
    their requests; the problems come out in the order a serial check gives them)."""
    if not remote.is_remote(ds.root) or BUCKET_REQUESTS < 2 or len(items) < 2:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(min(BUCKET_REQUESTS, len(items)), thread_name_prefix="volsurf-validate") as pool:
        return list(pool.map(fn, items))


def validate(ds: Dataset) -> list[str]:
    """Problems in a domain folder; an empty list means it is valid.

    Checks every manifest part reads and carries its stage's columns, that no
    asset has two rows on disk, that paths are relative and every listed
    artifact exists, and that artifact folders hold the row's key; and for
    every extra table (``views``…) that its parts read, that no natural key
    (asset and, say, view) has two rows on disk, and that no row is stale
    (belongs to no current ok row of its stage).
    """
    problems: list[str] = []
    found_any = False
    for st in ds.stages:
        good = []  # the parts that read and carry the stage's columns, in order
        for path in mio.part_paths(ds.manifest_dir(st.name)):
            found_any = True
            try:
                names = scan.verify_part(path)
            except mio.ManifestError as exc:
                problems.append(str(exc))
                continue
            missing = [n for n in list(COMMON_NAMES) + [f.name for f in st.fields] if n not in names]
            if missing:
                problems.append(f"{path}: missing columns {missing}")
                continue
            good.append(path)
        if not good:
            continue
        seen = collections.Counter()
        for path in good:
            seen.update(mio.read_part(path, ["asset_id"]).column("asset_id").to_pylist())
        for asset_id, n in sorted(seen.items()):
            if n > 1:
                problems.append(
                    f"{st.name}: asset {asset_id} has {n} rows on disk (rerun 'volsurf {st.name}' to compact)"
                )
        seen = None
        for path in good:  # the rows a batch at a time: the artifact lists are never all held
            for batch in scan.part_batches(path, VALIDATE_COLUMNS):
                for got in _each(ds, lambda r, stage=st.name: _row_problems(ds, stage, r), batch.to_pylist()):
                    problems += got
        if st.tables:
            current = _current_ok(ds, st.name)
            for name in st.tables:
                problems += _validate_table(ds, st, name, current)
    if not found_any:
        problems.append(f"{ds.root}: no manifests found (run 'volsurf run --domain {ds.domain.name}' first)")
    return problems


#: What ``validate`` reads of a manifest's rows (every column of a part is decoded once, to check it reads).
VALIDATE_COLUMNS = ("asset_id", "status", "key", "artifacts", "run_id")  # run_id: its pack on a bucket


def _row_problems(ds: Dataset, stage: str, r: dict) -> list[str]:
    """Problems of one manifest row: its status, its artifact paths, its pack and the key it holds."""
    problems = []
    if r["status"] not in (STATUS_OK, STATUS_REJECTED, STATUS_FAILED):
        problems.append(f"{stage}: asset {r['asset_id']} has unknown status {r['status']!r}")
    arts = r["artifacts"] or []
    relative = []
    for a in arts:
        if a.startswith("/") or ".." in a.split("/"):
            problems.append(f"{stage}: asset {r['asset_id']}: artifact path not relative to the domain folder: {a}")
        else:
            relative.append(a)
    for a in _missing(ds, stage, r, relative):
        problems.append(f"{stage}: asset {r['asset_id']}: artifact missing: {a}")
    if arts and r["status"] in DONE_STATUSES:
        folder = ds.row_dir(stage, r)  # on a bucket, the pack this row names
        broken = store.check_pack(folder)
        if broken:
            problems.append(f"{stage}: asset {r['asset_id']}: {broken}")
        k = store.read_key(folder)
        if k != r["key"]:
            problems.append(
                f"{stage}: asset {r['asset_id']}: artifact folder key {k!r} does not match the row's {r['key']!r}"
            )
    return problems


def _missing(ds: Dataset, stage: str, row: dict, paths: list[str]) -> list[str]:
    """The ``paths`` (relative to the domain folder) that are not there, in their order. Those inside the
    asset's own folder or pack (the one ``row`` names; with no ``run_id`` in it, the one its current row
    names) are looked up together (a pack's index answers all of them at once:
    :func:`manifests.store.missing`); any other path by itself."""
    prefix = f"{store.ARTIFACTS_DIR}/{stage}/{row['asset_id']}/"
    own = [p[len(prefix) :] for p in paths if p.startswith(prefix)]
    folder = ds.row_dir(stage, row) if "run_id" in row else ds.asset_dir(stage, row["asset_id"])
    gone = {prefix + n for n in store.missing(folder, own)} if own else set()
    return [p for p in paths if p in gone or (not p.startswith(prefix) and not store.exists(ds.root / p))]


def _current_ok(ds: Dataset, stage: str) -> dict[str, str]:
    try:
        return ds.current_keys(stage)
    except mio.ManifestError:
        return {}


def _validate_table(ds: Dataset, st, name: str, current: dict[str, str]) -> list[str]:
    """Problems of one extra table: unreadable parts, duplicates of a natural key, stale rows, missing
    paths. Read in three passes over its parts, none holding the rows as Python at once: each part decoded
    a batch at a time (does it read?), the natural key's columns counted by pyarrow (duplicates), then the
    rows a batch at a time (stale rows, and the current rows' paths checked asset by asset)."""
    problems: list[str] = []
    natural = st.table_key(name)
    cols = ["asset_id", "key", *natural, *(c for c in st.path_columns if c in {f.name for f in st.tables[name]})]
    good = []
    for path in mio.part_paths(ds.table_dir(name)):
        try:
            names = scan.verify_part(path)
        except mio.ManifestError as exc:
            problems.append(f"table {name}: {exc}")
            continue
        missing = [c for c in cols if c not in names]
        if missing:
            problems.append(f"table {name}: {path}: missing columns {missing}")
            continue
        good.append(path)
    if not good:
        return problems
    ident = ["asset_id", "key", *natural]
    counts = (
        pa.concat_tables([mio.read_part(p, ident).select(ident) for p in good])
        .group_by(ident, use_threads=False)
        .aggregate([([], "count_all")])
    )
    dups = counts.filter(pc.greater(counts.column("count_all"), 1)).to_pylist()
    counts = None
    for d in sorted(dups, key=lambda d: tuple(str(d[c]) for c in ident)):
        what = ", ".join(f"{c} {d[c]}" for c in natural)
        problems.append(
            f"table {name}: asset {d['asset_id']} {what} has {d['count_all']} rows on disk "
            f"(rerun 'volsurf {st.name}' to compact)"
        )
    paths = cols[2 + len(natural) :]
    stale = collections.Counter()
    first: dict[str, int] = {}  # asset -> rank of its first current row: the order its problems are given in
    found: dict[str, list[str]] = {}  # asset -> its missing-path problems, in row order
    for path in good:
        for batch in scan.part_batches(path, ["asset_id", "key", *paths]):
            listed: dict[str, list[tuple[str, str]]] = {}  # asset -> (column, path) of its current rows here
            for r in batch.to_pylist():
                if current.get(r["asset_id"]) != r["key"]:
                    stale[r["asset_id"]] += 1
                    continue
                first.setdefault(r["asset_id"], len(first))
                listed.setdefault(r["asset_id"], []).extend((c, r[c]) for c in paths if r[c])
            assets = list(listed.items())
            gones = _each(  # each asset's missing paths, from its current row's pack
                ds, lambda item: set(_missing(ds, st.name, {"asset_id": item[0]}, [p for _, p in item[1]])), assets
            )
            for (asset_id, entries), gone in zip(assets, gones, strict=True):
                lost = [f"table {name}: asset {asset_id}: {c} missing: {p}" for c, p in entries if p in gone]
                if lost:
                    found.setdefault(asset_id, []).extend(lost)
    for asset_id, n in sorted(stale.items()):
        problems.append(
            f"table {name}: asset {asset_id} has {n} stale rows (their key is not its current ok "
            f"{st.name} row's; rerun 'volsurf {st.name}' to compact)"
        )
    for asset_id in sorted(found, key=first.__getitem__):
        problems += found[asset_id]
    return problems
