"""What the model backends (``mapanything``, ``vggt``) share: finding a checkpoint
offline, loading it once per process, precision, the masked views as image files,
tensor conversion.

Offline first: ``reconstruct.model`` is a local checkpoint folder (the released
layout: ``config.json`` + ``model.safetensors``) or a hub id already in the local
hub cache; nothing is fetched at run time, and a missing checkpoint is
:class:`Unavailable` naming the fix, never a network time-out.
"""

from __future__ import annotations

import re
import tempfile
from contextlib import contextmanager, nullcontext
from pathlib import Path

import numpy as np

from stages.base import Unavailable, cached_model
from stages.checkpoints import REVISION_DIGITS, checkpoint_revision, offline_checkpoint  # noqa: F401 (re-exported)

#: Default low-confidence filter of the model backends: the lowest 10 % of a
#: sample's points by the model's own confidence are dropped (the paper filters
#: low-confidence points without giving the cut; this is volsurf's choice).
MODEL_CONF_PERCENTILE = 10.0

#: ``reconstruct.dtype`` values. auto: fp32 on CPU; bf16 autocast on a GPU that has
#: it, else fp16 (what both upstream demos do).
DTYPES = ("auto", "fp32", "bf16", "fp16")


def to_numpy(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().float().cpu().numpy()
    return np.asarray(x)


def resolve_dtype(requested: str, device: str) -> str:
    """The precision a model runs in: ``requested`` unless auto; auto is fp32 on
    CPU (MapAnything's own default becomes fp16 autocast there, which a review saw
    break its ray-direction encoder) and bf16 (fp16 where the GPU lacks bf16) on CUDA."""
    if requested not in DTYPES:
        raise ValueError(f"reconstruct.dtype = {requested!r}: one of {DTYPES}")
    if requested != "auto":
        return requested
    if not str(device).startswith("cuda"):
        return "fp32"
    import torch

    return "bf16" if torch.cuda.is_bf16_supported() else "fp16"


def autocast(device: str, dtype: str):
    """Mixed precision for ``dtype`` on ``device`` (none for fp32)."""
    if dtype == "fp32":
        return nullcontext()
    import torch

    return torch.autocast(
        device_type=str(device).split(":")[0], dtype={"bf16": torch.bfloat16, "fp16": torch.float16}[dtype]
    )


def resolve_checkpoint(backend: str, model: str) -> Path:
    """The checkpoint folder of ``reconstruct.model`` (:func:`stages.checkpoints.offline_checkpoint`)."""
    if not model:
        raise Unavailable(
            f"reconstruct.backend={backend} needs reconstruct.model: a local checkpoint folder "
            "(config.json + model.safetensors) or a hub id in the local hub cache"
        )
    return offline_checkpoint(model, "reconstruct.model")


def load_pretrained(backend: str, model: str, device: str, import_class, install: str, build=None):
    """``import_class()`` → the model class; returns (model on its device, device).

    ``build(cls, path)`` builds the model from the checkpoint folder (default
    ``cls.from_pretrained``). The model carries ``volsurf_revision``. Raises
    :class:`Unavailable` naming the fix when no checkpoint is found offline or the
    package is not installed."""
    path = resolve_checkpoint(backend, model)
    try:
        import torch

        cls = import_class()
    except ImportError as exc:
        raise Unavailable(f"reconstruct backend {backend!r} is not installed ({exc}): {install}") from exc
    dev = ("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else device

    def _load():
        obj = (build or (lambda c, p: c.from_pretrained(str(p))))(cls, path).to(dev).eval()
        obj.volsurf_revision = checkpoint_revision(path)
        return obj

    # once per process: a worker or a Ray actor serves many assets with one load
    return cached_model((backend, str(path), dev), _load), dev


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


def image_sizes(views) -> list[tuple[int, int]]:
    """(w, h) of each view's image, the loaders' input."""
    return [(int(v.mask.shape[1]), int(v.mask.shape[0])) for v in views]


_LOADED: dict = {}  # (backend, model, device) -> (model, device): one load per process, reused by every sample


def model_predict(backend, cfg, views):
    """Load the backend's model (``cfg.model``, ``cfg.device``) once and run it in
    ``cfg.dtype``; the revision and precision go in the prediction."""
    key = (backend.name, cfg.model, cfg.device)
    if key not in _LOADED:
        _LOADED[key] = backend.load(cfg.model, cfg.device)
    model_obj, dev = _LOADED[key]
    dtype = resolve_dtype(cfg.dtype, dev)
    pred = backend.infer(model_obj, views, dev, None, dtype=dtype)
    pred.model_revision = getattr(model_obj, "volsurf_revision", "") or pred.model_revision
    pred.dtype = dtype
    return pred


#: What the upstream packages' own pins break when installed with their dependencies:
#: (distribution, lowest version volsurf needs, what needs it, the pin that downgrades it).
PINNED_BELOW = (
    ("numpy", "2", "volsurf's extras (numpy 2 wheels)", "vggt pins numpy<2"),
    ("rerun-sdk", "0.41", "volsurf view", "mapanything pins rerun-sdk~=0.24.1"),
)


def _version_tuple(v: str) -> tuple:
    return tuple(int(x) for x in re.findall(r"\d+", v)[:3])


def dependency_conflicts() -> list[str]:
    """Installed versions that an upstream model package's pins pulled below what
    volsurf needs (each with the fix); empty when none."""
    from importlib.metadata import PackageNotFoundError, version

    out = []
    for dist, need, who, why in PINNED_BELOW:
        try:
            have = version(dist)
        except PackageNotFoundError:
            continue
        if _version_tuple(have) < _version_tuple(need):
            out.append(f"{dist} {have} < {need}, which {who} needs ({why}): pip install '{dist}>={need}'")
    return out


def model_preflight(backend, cfg) -> dict:
    """Fail before any asset when the model is not installed or not found offline;
    report installed versions an upstream pin downgraded (``conflicts``)."""
    model_obj, dev = backend.load(cfg.model, cfg.device)
    return {
        "backend": backend.name,
        "model": cfg.model,
        "device": dev,
        "dtype": resolve_dtype(cfg.dtype, dev),
        "model_revision": getattr(model_obj, "volsurf_revision", ""),
        "conflicts": dependency_conflicts(),
    }
