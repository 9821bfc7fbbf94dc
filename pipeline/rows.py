"""Placing a finished asset: its artifacts renamed into place, its row and extra-table rows built and
flushed in one manifest part. A mixin of :class:`pipeline.runner.Runner`."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import pyarrow as pa

from manifests import io as mio
from manifests import remote, store
from manifests.schemas import REASON_GAVE_UP, STATUS_FAILED, STATUS_OK, table_schema
from pipeline.dataset import KEY_FILE, Item
from pipeline.executors import Outcome
from pipeline.keys import config_hash
from pipeline.run_record import utcnow
from stages import artifacts as art

log = logging.getLogger("volsurf")


class RowWriter:
    """Rows of finished assets (reads the runner's dataset layout and options)."""

    def _place(self, stage: str, item: Item, tmp: Path | None, outcome: Outcome) -> None:
        """Move a finished asset's artifacts into place (or clear stale ones): its folder, or its pack
        (``tmp`` a pack when the task wrote one). The asset's old artifacts, in either layout, are moved
        aside before the new ones are renamed in, so one layout is there at a time (on a bucket the new
        pack gets a name of its own and the old one is left to compaction's garbage collection). ``tmp``
        None: the worker uploaded its pack to the bucket itself (``Task.dest``), and an ok pack has nothing
        to place."""
        final = self.asset_dir(stage, item.asset_id)
        if remote.is_remote(final):  # a bucket: a new object under the pack's unique name (packed layout only)
            if outcome.status == STATUS_OK and outcome.artifacts:
                if tmp is not None:
                    store.upload(tmp, self.new_pack(stage, item))
            elif tmp is not None:
                store.remove(tmp)
            return  # the old pack stays for its readers; compaction deletes it later (manifests.packs.collect)
        pack = store.pack_path(final)
        if outcome.status == STATUS_OK and outcome.artifacts:
            packed = tmp.is_file()
            if not packed:
                art.write_bytes(tmp / KEY_FILE, (item.key + "\n").encode())
            olds = []
            for existing in (final, pack):
                if os.path.lexists(existing):
                    olds.append(final.parent / mio.tmp_name(f"old-{existing.name}"))
                    os.replace(existing, olds[-1])
            os.replace(tmp, pack if packed else final)
            mio.fsync_dir(final.parent)
            for old in olds:
                store.remove(old)
        else:
            store.remove(tmp)
            store.remove(final)
            store.remove(pack)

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
