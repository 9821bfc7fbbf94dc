"""Reading a manifest part a batch at a time: for readers whose memory must not grow with a part's rows
(``volsurf validate``, the artifact lists of :meth:`pipeline.dataset.Dataset.outcomes`)."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from manifests import io as mio
from manifests import remote
from manifests.io import ManifestError


def verify_part(path: Path) -> list[str]:
    """Decode every column of one part, :data:`manifests.io.SCAN_BATCH` rows at a time (memory: a batch,
    not the part), and return its column names; a part :func:`manifests.io.read_part` cannot read raises
    its ManifestError (the same message)."""
    try:
        with pq.ParquetFile(remote.readable(path)) as f:
            for _ in f.iter_batches(batch_size=mio.SCAN_BATCH):
                pass
            return list(f.schema_arrow.names)
    except (OSError, pa.ArrowException) as exc:
        mio.read_part(path)  # its own message, as a whole read gives it
        raise ManifestError(f"{path}: unreadable manifest part ({exc})") from exc


def part_batches(path: Path, columns: list[str], batch_size: int | None = None):
    """The rows of one part in ``columns`` (those of them it has), as record batches of ``batch_size``
    rows (default :data:`manifests.io.SCAN_BATCH`): a reader that keeps one batch at a time."""
    try:
        with pq.ParquetFile(remote.readable(path)) as f:
            names = [c for c in columns if c in f.schema_arrow.names]
            yield from f.iter_batches(batch_size=batch_size or mio.SCAN_BATCH, columns=names)
    except (OSError, pa.ArrowException) as exc:
        raise ManifestError(f"{path}: unreadable manifest part ({exc})") from exc
