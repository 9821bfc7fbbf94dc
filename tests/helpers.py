"""Helpers for runner tests, and artifact reads in either layout (through manifests/store.py)."""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np
import pyarrow.dataset as ds
from probe_stage import STAGE as PROBE

from manifests import store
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


# ------------------------------------------------------------------ artifacts, either layout
# A test reads a path a row names (``artifacts/<stage>/<asset_id>/<name>``) through these, never with
# open()/np.load/Image.open on the path itself: in the packed layout (the default) it is a pack's member.


def load_npy(path) -> np.ndarray:
    """An ``.npy`` artifact (a file or a pack member)."""
    with store.open_bytes(path) as fh:
        return np.load(fh)


def open_image(path):
    """A PIL image of a PNG/JPEG artifact (a file or a pack member), loaded."""
    from PIL import Image

    with store.open_bytes(path) as fh:
        im = Image.open(fh)
        im.load()
    return im


def read_text(path) -> str:
    return store.read_bytes(path).decode("utf-8")


def layout_of(folder) -> str | None:
    """``files`` or ``packed``: the layout an asset folder ``artifacts/<stage>/<asset_id>`` is in (None: absent)."""
    folder = Path(folder)
    if folder.is_dir():
        return "files"
    return "packed" if store.pack_path(folder).is_file() else None


def asset_folders(stage_root) -> list[Path]:
    """The asset folders ``artifacts/<stage>/<asset_id>`` of a stage, in either layout (temporaries left out)."""
    root = Path(stage_root)
    ids = {p.name[: -len(store.PACK_SUFFIX)] if p.is_file() else p.name for p in root.iterdir()}
    return [root / a for a in sorted(ids) if not a.startswith(".tmp-") and layout_of(root / a)]


def _rewrite_pack(pack: Path, change) -> None:
    """Rewrite a pack with ``change(name, data)`` applied to each member (None drops it), as a writer would."""
    with zipfile.ZipFile(pack) as zf:
        members = [(i.filename, zf.read(i)) for i in zf.infolist()]
    tmp = pack.with_name(pack.name + ".rewrite")
    pw = store.PackWriter(tmp)
    for name, data in members:
        new = change(name, data)
        if new is not None:
            pw.add(name, new)
    pw.close()
    os.replace(tmp, pack)


def remove_artifact(path) -> None:
    """Delete one artifact: its file, or its member from the pack (the pack rewritten without it)."""
    path = Path(path)
    if path.is_file():
        path.unlink()
        return
    pack, member = store.locate(path)
    _rewrite_pack(pack, lambda name, data: None if name == member else data)


def write_key(folder, key: str) -> None:
    """Overwrite the ``.key`` an asset's artifacts carry: the folder's file, or the pack's member."""
    folder = Path(folder)
    if folder.is_dir():
        (folder / store.KEY_NAME).write_text(key + "\n")
    else:
        new = (key + "\n").encode()
        _rewrite_pack(store.pack_path(folder), lambda name, data: new if name == store.KEY_NAME else data)


#: Columns that say when and how long, not what: they differ between two runs of one config.
RUN_COLUMNS = (
    "run_id",
    "finished_at",
    "duration_s",
    "peak_rss_mb",
    "warnings",
    "tier_seconds",
    "seconds_per_view",
    "seconds",
)


def save_tiny_dinov3(folder: Path) -> Path:
    """A tiny random DINOv3 (2 layers, 48 wide, 64 px) saved with ``save_pretrained`` into ``folder``: the
    real backend's classes, built here because no weights can be downloaded. Seeded, so reproducible."""
    import pytest

    torch = pytest.importorskip("torch")
    transformers = pytest.importorskip("transformers")
    torch.manual_seed(0)
    cfg = transformers.DINOv3ViTConfig(
        hidden_size=48,
        num_hidden_layers=2,
        num_attention_heads=2,
        intermediate_size=96,
        patch_size=16,
        image_size=64,
        num_register_tokens=2,
    )
    transformers.DINOv3ViTModel(cfg).save_pretrained(folder)
    return folder


def spy_part_reads(monkeypatch, what: str, allowed, batch: int) -> list[int]:
    """Make a manifest part read in columns ``allowed(columns)`` refuses (``columns`` None: every column)
    fail the test, and set ``manifests.io.SCAN_BATCH`` to ``batch``; returns the sizes of the batches
    :func:`manifests.scan.part_batches` yields (a list that fills as they are read)."""
    import pytest

    from manifests import io as mio
    from manifests import scan

    real_read_part, real_batches = mio.read_part, scan.part_batches
    sizes: list[int] = []

    def read_part(path, columns=None, assets=None):
        if not allowed(columns):
            pytest.fail(f"{what} read {path} in columns {columns or 'all'}, not a batch at a time")
        return real_read_part(path, columns, assets)

    def part_batches(path, columns, batch_size=None):
        for b in real_batches(path, columns, batch_size):
            sizes.append(b.num_rows)
            yield b

    monkeypatch.setattr(mio, "read_part", read_part)
    monkeypatch.setattr(scan, "part_batches", part_batches)
    monkeypatch.setattr(mio, "SCAN_BATCH", batch)
    return sizes
