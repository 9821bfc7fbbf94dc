"""``volsurf export --format``: the trainer table in the layouts trainers load.

* ``parquet`` — ``dataset.parquet`` alone (:mod:`pipeline.export.table`): paths to
  the views, points and features; :mod:`manifests.torch_dataset` reads it.
* ``hf`` — ``export/hf/``: a Hugging Face dataset folder
  (:mod:`pipeline.export.hf`), ``datasets.load_dataset(PATH)`` in one call.
* ``webdataset`` — ``export/webdataset/``: tar shards of bounded size
  (:mod:`pipeline.export.wds`).

Every format writes ``dataset.parquet`` first; the others are built from it
and written into a temporary folder that replaces the old one by rename, or on a bucket
(``--out s3://…``) is published as a new version that ``export/<format>/CURRENT`` names
(:mod:`manifests.publish`).

Formats are a registry like the executors' (:data:`FORMATS`, name -> the module that writes it, imported only
when used): a new format is a module with ``write(ds, table, cfg) -> folder`` and one
:func:`register_format` call.
"""

from __future__ import annotations

import importlib

import pyarrow as pa

from pipeline.config import ExportConfig
from pipeline.dataset import Dataset
from pipeline.export.table import EXPORT_FILE, QA_METADATA_KEY, SCHEMA, apply_qa, build, export

__all__ = [
    "EXPORT_FILE",
    "FORMATS",
    "QA_METADATA_KEY",
    "SCHEMA",
    "apply_qa",
    "build",
    "export",
    "export_as",
    "register_format",
]

#: format name -> the module (dotted path) whose ``write(ds, table, cfg)`` writes it; None: the trainer
#: table ``dataset.parquet`` itself, which every export writes first.
FORMATS: dict[str, str | None] = {}


def register_format(name: str, module: str | None) -> None:
    """Add (or replace) an export format: ``module`` names a module with ``write(ds, table, cfg) -> folder``
    (imported when the format is asked for, so its optional dependency is needed only then)."""
    FORMATS[name] = module


register_format("parquet", None)
register_format("hf", "pipeline.export.hf")
register_format("webdataset", "pipeline.export.wds")


def export_as(ds: Dataset, table: pa.Table, fmt: str, cfg: ExportConfig) -> str | None:
    """Write ``table`` in ``fmt`` beside ``dataset.parquet``; the folder, or None for parquet."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown export format {fmt!r}; known: {', '.join(FORMATS)}")
    if FORMATS[fmt] is None:
        return None
    return str(importlib.import_module(FORMATS[fmt]).write(ds, table, cfg))
