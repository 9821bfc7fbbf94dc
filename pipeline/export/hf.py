"""``--format hf``: a Hugging Face dataset folder, ``export/hf/``.

::

    export/hf/README.md                         dataset card with YAML configs, features, splits
    export/hf/data/<split>-NNNNN-of-MMMMM.parquet

``datasets.load_dataset("export/hf")`` loads every split in one call: the
views and masks are embedded PNGs (``Image`` features, decoded to PIL), the
point cloud and the per-view features are arrays (``Array2D``), cameras
``Array3D`` (V, 3, 3) and (V, 4, 4), and every label and flag column of
``dataset.parquet`` is kept. Shards hold at most ``export.shard_mb`` of
payload. Ready for ``DatasetDict.push_to_hub`` or ``huggingface-cli upload``
(never called here).
"""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa

from pipeline.export.common import (
    feature_dim,
    finish,
    payload,
    payload_bytes,
    scalar_fields,
    shard_bytes,
    split_rows,
    start,
)
from stages.base import Unavailable

FOLDER = "hf"
INSTALL = "pip install 'volsurf[export]' (or pip install datasets)"


def _datasets():
    try:
        import datasets
    except ImportError as exc:
        raise Unavailable(f"--format hf needs the datasets package ({exc}): {INSTALL}") from exc
    return datasets


def features_of(schema: pa.Schema, dim: int | None):
    """The ``datasets.Features`` of the export."""
    ds = _datasets()
    f = ds.Features.from_arrow_schema(pa.schema(scalar_fields(schema)))
    f["view"] = ds.Sequence(ds.Value("int32"))
    f["images"] = ds.Sequence(ds.Image())
    f["masks"] = ds.Sequence(ds.Image())
    f["K"] = ds.Array3D(shape=(None, 3, 3), dtype="float32")
    f["c2w"] = ds.Array3D(shape=(None, 4, 4), dtype="float32")
    f["points"] = ds.Array2D(shape=(None, 4), dtype="float32")
    if dim is not None:
        f["features"] = ds.Array2D(shape=(None, dim), dtype="float32")
    return f


def example(root: Path, row: dict, names: list[str], dim: int | None) -> tuple[dict, int]:
    p = payload(root, row)
    ex = {k: row[k] for k in names}
    ex.update(
        view=p["view"].tolist(),
        images=[{"bytes": b, "path": None} for b in p["image_png"]],
        masks=[{"bytes": b, "path": None} for b in p["mask_png"]],
        K=p["K"],
        c2w=p["c2w"],
        points=p["points"],
    )
    if dim is not None:
        import numpy as np

        ex["features"] = p["features"] if p["features"] is not None else np.zeros((0, dim), np.float32)
    return ex, payload_bytes(p)


def _card(domain: str, features, counts: dict[str, int], files: dict[str, list[str]], nbytes: dict[str, int]) -> str:
    yaml = {
        "configs": [
            {"config_name": "default", "data_files": [{"split": s, "path": f"data/{s}-*.parquet"} for s in files]}
        ],
        "dataset_info": {
            "features": features._to_yaml_list(),
            "splits": [{"name": s, "num_bytes": nbytes[s], "num_examples": counts[s]} for s in files],
        },
        "tags": ["volsurf", "3d", "multi-view", "volume-estimation"],
    }
    import yaml as pyyaml  # a dependency of datasets

    header = "---\n" + pyyaml.safe_dump(yaml, sort_keys=False) + "---\n"
    rows = "\n".join(f"| {s} | {counts[s]} | {len(files[s])} |" for s in files)
    return (
        header
        + f"""
# volsurf — {domain}

Samples of scale-normalized volume and surface area: per sample an object's
chosen views (RGB and mask, OpenCV cameras `K`, `c2w`), its point cloud
(`points`, N x 4: x, y, z, conf in the cloud's own frame) and per-view DINOv3
features when present; targets `volume` and `area` in the normalized frame
(minimum bounding sphere of diameter 1). Columns as in volsurf's
`manifests/README.md` (trainer table).

| split | samples | shards |
|---|---|---|
{rows}

```python
from datasets import load_dataset
ds = load_dataset("PATH/TO/THIS/FOLDER")   # or the hub id after push_to_hub
ds["train"][0]["images"][0]                # PIL image
```
"""
    )


def write(ds, table: pa.Table, cfg):
    """Write ``<domain>/export/hf`` of a :class:`pipeline.dataset.Dataset`; returns the folder (on a bucket,
    the published version's prefix: :func:`pipeline.export.common.finish`)."""
    hf = _datasets()
    hf.disable_progress_bars()
    root = ds.root
    by_split = split_rows(table)
    dim = feature_dim(root, (r for rows in by_split.values() for r in rows))
    features = features_of(table.schema, dim)
    names = [f.name for f in scalar_fields(table.schema)]
    tmp, final = start(ds, FOLDER)
    (tmp / "data").mkdir()
    limit = shard_bytes(cfg.shard_mb)
    files: dict[str, list[str]] = {}
    counts: dict[str, int] = {}
    for split, rows in by_split.items():
        shards, buf, size = [], [], 0
        for r in rows:
            ex, n = example(root, r, names, dim)
            if buf and size + n > limit:
                shards.append(buf)
                buf, size = [], 0
            buf.append(ex)
            size += n
        if buf:
            shards.append(buf)
        files[split] = []
        for i, shard in enumerate(shards):
            name = f"data/{split}-{i:05d}-of-{len(shards):05d}.parquet"
            hf.Dataset.from_list(shard, features=features).to_parquet(str(tmp / name))
            files[split].append(name)
        counts[split] = len(rows)
    nbytes = {s: sum((tmp / f).stat().st_size for f in fs) for s, fs in files.items()}
    (tmp / "README.md").write_text(_card(ds.domain.name, features, counts, files, nbytes))
    return finish(tmp, final)
