"""The reference PyTorch loader over the trainer table.

:class:`VolsurfDataset` is a map-style dataset (any ``DataLoader`` takes it,
with workers): item ``i`` is row ``i`` of ``dataset.parquet`` (one sample:
an asset and a set of its views) as numpy arrays, from
:func:`manifests.trainer.load_sample`. :func:`collate` pads a batch to its
largest cloud and view count and returns tensors with masks::

    from torch.utils.data import DataLoader
    from manifests.torch_dataset import VolsurfDataset, collate
    ds = VolsurfDataset("data/corals", split="train")
    for batch in DataLoader(ds, batch_size=8, shuffle=True, num_workers=2, collate_fn=collate):
        batch["points"]       # (B, N, 4) float32, x y z conf; batch["points_mask"] (B, N) bool
        batch["features"]     # (B, V, D) float32 (zeros where absent); batch["views_mask"] (B, V) bool
        batch["K"], batch["c2w"]  # (B, V, 3, 3), (B, V, 4, 4) OpenCV
        batch["target"]       # (B, 2) normalized volume, area

torch is imported only by :func:`collate`, so this module is importable
without it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from manifests.trainer import TABLE_FILE, load_sample, read_rows


class VolsurfDataset:
    """Samples of a domain folder's ``dataset.parquet``.

    Parameters
    ----------
    root : path
      The domain folder (``<out>/<domain>``).
    split : str, optional
      ``train``, ``val``, ``test``; None for every row.
    images, masks : bool
      Also load the views' RGB images / masks (larger, slower).
    require_features : bool
      Keep only rows with features.
    """

    def __init__(
        self,
        root,
        split: str | None = None,
        images: bool = False,
        masks: bool = False,
        require_features: bool = False,
        table: str = TABLE_FILE,
    ):
        self.root = Path(root)
        rows = read_rows(self.root, split, table)
        self.rows = [r for r in rows if r["has_features"] or not require_features]
        self.images, self.masks = images, masks

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int) -> dict:
        return load_sample(self.root, self.rows[i], self.images, self.masks)


def _pad(arrays: list[np.ndarray | None], n: int, shape: tuple, dtype) -> tuple[np.ndarray, np.ndarray]:
    out = np.zeros((len(arrays), n, *shape), dtype)
    mask = np.zeros((len(arrays), n), bool)
    for i, a in enumerate(arrays):
        if a is None:
            continue
        out[i, : len(a)] = a
        mask[i, : len(a)] = True
    return out, mask


def collate(batch: list[dict]) -> dict:
    """Pad and stack samples from :class:`VolsurfDataset` into tensors."""
    import torch

    n = max(len(b["points"]) for b in batch)
    v = max(len(b["view"]) for b in batch)
    pts, pmask = _pad([b["points"] for b in batch], n, (4,), np.float32)
    dims = {b["features"].shape[1] for b in batch if b["features"] is not None}
    if len(dims) > 1:
        raise ValueError(f"features of different widths in one batch: {sorted(dims)}")
    d = dims.pop() if dims else 0
    feats, _ = _pad([b["features"] for b in batch], v, (d,), np.float32)
    K, vmask = _pad([b["K"] for b in batch], v, (3, 3), np.float32)
    c2w, _ = _pad([b["c2w"] for b in batch], v, (4, 4), np.float32)
    out = {
        "asset_id": [b["asset_id"] for b in batch],
        "sample": torch.tensor([b["sample"] for b in batch]),
        "points": torch.from_numpy(pts),
        "points_mask": torch.from_numpy(pmask),
        "features": torch.from_numpy(feats),
        "has_features": torch.tensor([b["features"] is not None for b in batch]),
        "views_mask": torch.from_numpy(vmask),
        "K": torch.from_numpy(K),
        "c2w": torch.from_numpy(c2w),
        "target": torch.from_numpy(np.stack([b["target"] for b in batch])),
    }
    if all("images" in b for b in batch) and len({b["images"].shape[1:] for b in batch}) == 1:
        h, w = batch[0]["images"].shape[1:3]
        imgs, _ = _pad([b["images"] for b in batch], v, (h, w, 3), np.uint8)
        out["images"] = torch.from_numpy(imgs).permute(0, 1, 4, 2, 3)  # (B, V, 3, H, W) uint8
    return out
