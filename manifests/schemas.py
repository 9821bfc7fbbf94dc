"""Column schemas shared by every stage manifest.

Every manifest row starts with the runner's bookkeeping columns
(:data:`COMMON_FIELDS`), followed by the columns the stage declares.
The column-by-column contract is ``manifests/README.md``; a test checks
that every column named here or by a stage is documented there.
"""

from __future__ import annotations

import pyarrow as pa

#: Status values a row can carry.
STATUS_OK = "ok"
STATUS_REJECTED = "rejected"
STATUS_FAILED = "failed"
STATUSES = (STATUS_OK, STATUS_REJECTED, STATUS_FAILED)
#: A row with one of these statuses (and its artifacts present) is done.
DONE_STATUSES = (STATUS_OK, STATUS_REJECTED)
#: Reason of a failed row that used up ``runner.max_attempts``: not retried unless asked.
REASON_GAVE_UP = "gave_up"

COMMON_FIELDS = [
    pa.field("asset_id", pa.string(), nullable=False),
    pa.field("status", pa.string(), nullable=False),
    pa.field("reason", pa.string()),
    pa.field("error", pa.string()),
    pa.field("warnings", pa.list_(pa.string())),
    pa.field("key", pa.string(), nullable=False),
    pa.field("parent_key", pa.string()),
    pa.field("stage_version", pa.int32(), nullable=False),
    pa.field("config_hash", pa.string(), nullable=False),
    pa.field("seed", pa.int64(), nullable=False),
    pa.field("duration_s", pa.float64()),
    pa.field("peak_rss_mb", pa.float64()),
    pa.field("attempts", pa.int32()),
    pa.field("artifacts", pa.list_(pa.string())),
    pa.field("run_id", pa.string(), nullable=False),
    pa.field("finished_at", pa.timestamp("us", tz="UTC"), nullable=False),
]
COMMON_NAMES = tuple(f.name for f in COMMON_FIELDS)


def stage_schema(stage_fields: list[pa.Field]) -> pa.Schema:
    """Full manifest schema: the common columns, then a stage's own.

    Parameters
    ----------
    stage_fields : list of pyarrow.Field
      Columns the stage declares. They must be nullable, since rejected and
      failed rows carry nulls there.

    Returns
    -------
    schema : pyarrow.Schema
    """
    clash = [f.name for f in stage_fields if f.name in COMMON_NAMES]
    if clash:
        raise ValueError(f"stage columns clash with common columns: {clash}")
    names = [f.name for f in stage_fields]
    if len(set(names)) != len(names):
        raise ValueError(f"duplicate stage columns: {names}")
    return pa.schema(COMMON_FIELDS + [f.with_nullable(True) for f in stage_fields])


def vec3() -> pa.DataType:
    """Type of a 3-vector column: a fixed-size list of three float64."""
    return pa.list_(pa.float64(), 3)


#: Columns every row of a stage's extra table starts with (several rows per asset).
TABLE_FIELDS = [
    pa.field("asset_id", pa.string(), nullable=False),
    pa.field("key", pa.string(), nullable=False),
    pa.field("run_id", pa.string(), nullable=False),
    pa.field("finished_at", pa.timestamp("us", tz="UTC"), nullable=False),
]
TABLE_NAMES = tuple(f.name for f in TABLE_FIELDS)


def table_schema(fields: list[pa.Field]) -> pa.Schema:
    """Schema of an extra table: asset id and key, then its own columns."""
    return pa.schema(TABLE_FIELDS + [f.with_nullable(True) for f in fields])
