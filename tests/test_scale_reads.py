"""The read-only commands' memory at scale: what ``validate``, ``export`` and ``card`` read of a domain
folder, and how much of it they hold as Python at once (``bench/scale_storage.py`` measures the
figures; docs/storage.md, "Measured at scale"). Each test spies on the readers, on the tiny dataset."""

from __future__ import annotations

import pytest
from helpers import spy_part_reads

from pipeline.dataset import Dataset


def _no_whole_reads(monkeypatch, what: str) -> list[int]:
    """Make a whole-part read (every column) or a whole manifest as Python rows fail the test; returns the
    sizes of the batches :func:`manifests.scan.part_batches` yields."""
    sizes = spy_part_reads(monkeypatch, what, lambda columns: columns is not None, 2)
    monkeypatch.setattr(Dataset, "current_rows", lambda *a, **k: pytest.fail(f"{what} read a manifest whole"))
    return sizes


def test_validate_reads_rows_a_batch_at_a_time(tiny_dataset, monkeypatch):
    """``validate`` decodes each part a batch at a time, reads its rows in four columns, a batch at a time,
    and never holds a manifest or an extra table as Python rows."""
    from pipeline.report import validate

    ds = tiny_dataset[0]
    sizes = _no_whole_reads(monkeypatch, "validate")
    assert validate(ds) == []
    assert sizes and max(sizes) <= 2


def test_export_reads_stage_rows_in_the_columns_it_takes(tiny_dataset, monkeypatch):
    """``export`` keeps of each stage's rows the columns the trainer table takes (the manifests an
    ``applies_to`` judges are read whole), and never turns the views or samples table into Python rows at
    once; (the output itself: compared byte for byte with
    the old code's at 300 to 3,000 assets, see the CHANGELOG)."""
    from pipeline.config import ExportConfig
    from pipeline.export.table import SCHEMA, build

    ds = tiny_dataset[0]
    judged = set().union(*(ds._judged(s.name) for s in ds.stages))
    whole: list[str] = []
    real_current_rows = Dataset.current_rows
    monkeypatch.setattr(
        Dataset, "current_rows", lambda self, stage, columns=None: whole.append(stage) or real_current_rows(self, stage)
    )
    monkeypatch.setattr(Dataset, "table_rows", lambda *a, **k: pytest.fail("export read an extra table as rows"))
    table = build(ds, ExportConfig())
    assert set(whole) <= judged, f"read whole: {sorted(set(whole) - judged)}"
    assert table.num_rows > 0 and table.schema.equals(SCHEMA)


def test_card_reads_whole_rows_a_chunk_of_assets_at_a_time(tiny_dataset, tiny_card, tmp_path, monkeypatch):
    """``card`` holds a few columns of every asset (the grid's), and reads the stage rows and views whole
    for :data:`pipeline.card.browser.PAGE_CHUNK` assets at a time: with chunks of 2 assets the pages, the
    grid and card.md are the ones of a card written in one chunk."""
    from card_data import card_copy

    from pipeline.card import browser, write_card
    from pipeline.report import status

    ds = card_copy(tiny_dataset, tmp_path)
    judged = set().union(*(ds._judged(s.name) for s in ds.stages))
    rows_status = status(ds)
    whole: list[str] = []
    real_current_rows = Dataset.current_rows

    def current_rows(self, stage, columns=None, assets=None):
        if columns is None and assets is None:
            whole.append(stage)
        return (
            real_current_rows(self, stage, columns, assets)
            if assets is not None
            else real_current_rows(self, stage, columns)
        )

    monkeypatch.setattr(Dataset, "current_rows", current_rows)
    real_table_rows = Dataset.table_rows

    def table_rows(self, stage, table, columns=None):
        if columns is None:
            pytest.fail(f"card read every column of the {table} table as rows")
        return real_table_rows(self, stage, table, columns)

    monkeypatch.setattr(Dataset, "table_rows", table_rows)
    monkeypatch.setattr(browser, "PAGE_CHUNK", 2)
    folder = write_card(ds, rows_status)
    assert set(whole) <= judged, f"read whole for every asset: {sorted(set(whole) - judged)}"
    pages = sorted(p.relative_to(tiny_card) for p in (tiny_card / "data").rglob("*.js") if p.name != "summary.js")
    assert len(pages) > 6
    for rel in pages:
        assert (folder / rel).read_text() == (tiny_card / rel).read_text().replace(
            str(tiny_dataset[2]), str(tmp_path / "data")
        ), rel
    md = [line for line in (folder / "card.md").read_text().splitlines() if not line.startswith("Folder:")]
    assert md == [line for line in (tiny_card / "card.md").read_text().splitlines() if not line.startswith("Folder:")]
