"""Backend ``mapanything``: Meta's MapAnything (not on PyPI), imported lazily,
loaded from a local checkpoint folder or a hub id (``reconstruct.model``)."""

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

INSTALL = "pip install 'mapanything @ git+https://github.com/facebookresearch/map-anything'"


def mapanything_prediction(outputs: list[dict], views: list[View]) -> Prediction:
    """Convert MapAnything's ``infer`` output (one dict per view).

    Per view: ``pts3d`` (B, H, W, 3) world points, ``conf`` (B, H, W),
    ``mask`` (B, H, W, 1). Masked pixels come back as zeros, not dropped:
    select with the model's mask (validity) and with our mask resized to the
    model's resolution (background).
    """
    pts, conf, valid, bg, vid = [], [], [], [], []
    for i, (out, v) in enumerate(zip(outputs, views)):
        p = to_numpy(out["pts3d"])[0]
        c = to_numpy(out["conf"])[0]
        m = to_numpy(out["mask"])[0].reshape(p.shape[:2]) > 0.5 if "mask" in out else np.ones(p.shape[:2], bool)
        ours = resize_mask(v.mask, p.shape[:2])
        pts.append(p.reshape(-1, 3))
        conf.append(c.reshape(-1))
        valid.append(m.reshape(-1))
        bg.append(~ours.reshape(-1))
        vid.append(np.full(p.shape[0] * p.shape[1], i))
    return Prediction(np.concatenate(pts), np.concatenate(conf), np.concatenate(valid), np.concatenate(bg),
                      np.concatenate(vid))


def _import_class():
    from mapanything.models import MapAnything

    return MapAnything


def load(model: str, device: str):
    return load_pretrained("mapanything", model, device, _import_class, INSTALL)


def infer(model_obj, views: list[View], device: str = "cpu", load_images=None) -> Prediction:
    """Run a loaded model (or any object with its ``infer``); ``load_images`` defaults to
    ``mapanything.utils.image.load_images``."""
    with masked_image_files(views) as paths:
        if load_images is None:
            from mapanything.utils.image import load_images
        out = model_obj.infer(load_images(paths), apply_mask=True, mask_edges=True, apply_confidence_mask=False)
        return mapanything_prediction(out, views)


BACKEND = register_backend(Backend(
    name="mapanything",
    predict=lambda views, cfg, rng: model_predict(BACKEND, cfg, views),
    requires=("torch", "mapanything"),
    install=INSTALL,
    preflight=lambda cfg: model_preflight(BACKEND, cfg),
    load=load,
    infer=infer,
    conf_percentile=MODEL_CONF_PERCENTILE,
))
