"""Backend ``vggt``: Meta's VGGT (not on PyPI), imported lazily, loaded from a
local checkpoint folder or a hub id (``reconstruct.model``)."""

from __future__ import annotations

import numpy as np

from stages.reconstruct.backend import Backend, Prediction, View, register_backend
from stages.reconstruct.models import (
    MODEL_CONF_PERCENTILE,
    load_pretrained,
    masked_image_files,
    model_predict,
    model_preflight,
    resize_mask,
    to_numpy,
)

INSTALL = "pip install 'vggt @ git+https://github.com/facebookresearch/vggt'"


def vggt_prediction(pred: dict, views: list[View]) -> Prediction:
    """Convert VGGT's forward output.

    ``world_points`` (B, S, H, W, 3) and ``world_points_conf`` (B, S, H, W),
    in the first camera's frame. All pixels are predicted; background is
    removed with our masks at VGGT's resolution.
    """
    wp = to_numpy(pred["world_points"])[0]
    wc = to_numpy(pred["world_points_conf"])[0]
    pts, conf, bg, vid = [], [], [], []
    for i, v in enumerate(views):
        ours = resize_mask(v.mask, wp.shape[1:3])
        pts.append(wp[i].reshape(-1, 3))
        conf.append(wc[i].reshape(-1))
        bg.append(~ours.reshape(-1))
        vid.append(np.full(wp.shape[1] * wp.shape[2], i))
    p = np.concatenate(pts)
    return Prediction(p, np.concatenate(conf), np.isfinite(p).all(axis=1), np.concatenate(bg), np.concatenate(vid))


def _import_class():
    from vggt.models.vggt import VGGT

    return VGGT


def load(model: str, device: str):
    return load_pretrained("vggt", model, device, _import_class, INSTALL)


def infer(model_obj, views: list[View], device: str = "cpu", load_images=None) -> Prediction:
    """Run a loaded model (or any callable with its forward); ``load_images`` defaults to
    ``vggt.utils.load_fn.load_and_preprocess_images``."""
    import torch

    with masked_image_files(views) as paths:
        if load_images is None:
            from vggt.utils.load_fn import load_and_preprocess_images as load_images
        with torch.no_grad():
            pred = model_obj(load_images(paths).to(device))
        return vggt_prediction(pred, views)


BACKEND = register_backend(Backend(
    name="vggt",
    predict=lambda views, cfg, rng: model_predict(BACKEND, cfg, views),
    requires=("torch", "vggt"),
    install=INSTALL,
    preflight=lambda cfg: model_preflight(BACKEND, cfg),
    load=load,
    infer=infer,
    conf_percentile=MODEL_CONF_PERCENTILE,
))
