"""Helpers for runner tests."""

from __future__ import annotations

from pathlib import Path

import pyarrow.dataset as ds
from probe_stage import STAGE as PROBE

from pipeline.config import load_domain
from pipeline.runner import Runner, RunOptions
from stages.ingest import STAGE as INGEST

STAGES = [INGEST, PROBE]
TIMING = ("duration_s", "peak_rss_mb", "run_id", "finished_at")


def runner(preset, out, overrides=(), **opts) -> Runner:
    cfg = load_domain(str(preset), STAGES, tuple(overrides))
    return Runner(cfg, Path(out), STAGES, RunOptions(quiet=True, **opts))


def glob_rows(folder: Path) -> list[dict]:
    """Rows as an outside reader sees them: every part-*.parquet by glob."""
    files = sorted(str(p) for p in Path(folder).glob("part-*.parquet"))
    return ds.dataset(files, format="parquet").to_table().to_pylist() if files else []


def stable(rows: list[dict]) -> list[dict]:
    """Rows without timing columns, sorted by asset."""
    return sorted(({k: v for k, v in r.items() if k not in TIMING} for r in rows), key=lambda r: r["asset_id"])
