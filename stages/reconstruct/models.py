"""What the model backends (``mapanything``, ``vggt``) share: loading a checkpoint
lazily, the masked views as image files, tensor conversion."""

from __future__ import annotations

import os
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from stages.base import Unavailable, cached_model

#: Default low-confidence filter of the model backends: the lowest 10 % of a
#: sample's points by the model's own confidence are dropped (the paper filters
#: low-confidence points without giving the cut; this is volsurf's choice).
MODEL_CONF_PERCENTILE = 10.0


def to_numpy(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().float().cpu().numpy()
    return np.asarray(x)


def resize_mask(mask: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    from PIL import Image

    if mask.shape == shape:
        return mask
    return np.asarray(Image.fromarray(mask.astype(np.uint8) * 255).resize((shape[1], shape[0]), Image.NEAREST)) > 0


def load_pretrained(backend: str, model: str, device: str, import_class, install: str):
    """``import_class()`` → the model class; returns (model on its device, device).

    Raises :class:`Unavailable` naming the fix when no model is configured or the
    package is not installed."""
    if not model:
        raise Unavailable(f"reconstruct.backend={backend} needs reconstruct.model: "
                          "a local checkpoint folder or a hub id")
    if Path(model).exists():
        # a local checkpoint: never reach for the network (MapAnything otherwise
        # fetches DINOv2 code through torch hub and stalls offline)
        os.environ.setdefault("HF_HUB_OFFLINE", "1")
    try:
        import torch

        cls = import_class()
    except ImportError as exc:
        raise Unavailable(f"reconstruct backend {backend!r} is not installed ({exc}): {install}") from exc
    dev = ("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else device
    # once per process: a worker or a Ray actor serves many assets with one load
    return cached_model((backend, model, dev), lambda: cls.from_pretrained(model).to(dev).eval()), dev


@contextmanager
def masked_image_files(views):
    """The views' masked RGB composited on black, as PNG files (RGB: VGGT composites RGBA onto white)."""
    from PIL import Image

    with tempfile.TemporaryDirectory(prefix="volsurf-recon-") as tmp:
        paths = []
        for i, v in enumerate(views):
            p = Path(tmp) / f"{i:03d}.png"
            Image.fromarray(np.where(v.mask[..., None], v.image, 0).astype(np.uint8)).save(p)
            paths.append(str(p))
        yield paths


_LOADED: dict = {}  # (backend, model, device) -> (model, device): one load per process, reused by every sample


def model_predict(backend, cfg, views):
    """Load the backend's model (``cfg.model``, ``cfg.device``) once and run it; the revision goes in the prediction."""
    key = (backend.name, cfg.model, cfg.device)
    if key not in _LOADED:
        _LOADED[key] = backend.load(cfg.model, cfg.device)
    model_obj, dev = _LOADED[key]
    pred = backend.infer(model_obj, views, dev)
    revision = str(getattr(getattr(model_obj, "config", None), "_commit_hash", "") or "")
    pred.model_revision = revision or pred.model_revision
    return pred


def model_preflight(backend, cfg) -> dict:
    """Fail before any asset when the model is not installed or configured."""
    _, dev = backend.load(cfg.model, cfg.device)
    return {"backend": backend.name, "model": cfg.model, "device": dev}
