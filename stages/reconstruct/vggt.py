"""Backend ``vggt``: Meta's VGGT (not on PyPI), imported lazily, loaded offline
from a local checkpoint folder or a cached hub id (``reconstruct.model``)."""

from __future__ import annotations

import numpy as np

from stages.reconstruct.backend import Backend, Prediction, View, register_backend
from stages.reconstruct.loaders import check_grid, place_mask, resample_mask, vggt_placements
from stages.reconstruct.models import (
    MODEL_CONF_PERCENTILE,
    autocast,
    image_sizes,
    load_pretrained,
    masked_image_files,
    model_predict,
    model_preflight,
    to_numpy,
)

# --no-deps: vggt pins numpy<2 (volsurf and its other extras use numpy 2); the extra holds its
# runtime needs (torchvision: vggt's image loader imports it and the vggt package does not declare it).
INSTALL = "pip install 'volsurf[vggt]' && pip install --no-deps 'vggt @ git+https://github.com/facebookresearch/vggt'"
#: The loader mode the adapter uses (upstream's default: width 518, portraits centre-cropped).
LOADER_MODE = "crop"


def vggt_prediction(pred: dict, views: list[View], placements=None) -> Prediction:
    """Convert VGGT's forward output.

    ``world_points`` (B, S, H, W, 3) and ``world_points_conf`` (B, S, H, W),
    in the first camera's frame. All pixels are predicted; background is
    removed with our masks sent through the loader's resize, crop and pad
    (``placements``, :func:`vggt_placements` of the views' sizes unless given).
    """
    placements = placements or vggt_placements(image_sizes(views), LOADER_MODE)
    wp = to_numpy(pred["world_points"])[0]
    wc = to_numpy(pred["world_points_conf"])[0]
    pts, conf, bg, vid = [], [], [], []
    for i, v in enumerate(views):
        ours = resample_mask(place_mask(v.mask, placements[i]), wp.shape[1:3])
        pts.append(wp[i].reshape(-1, 3))
        conf.append(wc[i].reshape(-1))
        bg.append(~ours.reshape(-1))
        vid.append(np.full(wp.shape[1] * wp.shape[2], i))
    p = np.concatenate(pts)
    return Prediction(p, np.concatenate(conf), np.isfinite(p).all(axis=1), np.concatenate(bg), np.concatenate(vid))


def _import_class():
    from vggt.models.vggt import VGGT
    from vggt.utils.load_fn import load_and_preprocess_images  # noqa: F401  (torchvision: fail at load)

    return VGGT


def load(model: str, device: str):
    return load_pretrained("vggt", model, device, _import_class, INSTALL)


def infer(model_obj, views: list[View], device: str = "cpu", load_images=None, dtype: str = "fp32") -> Prediction:
    """Run a loaded model (or any callable with its forward) in ``dtype`` (fp32, or
    bf16 / fp16 autocast as upstream's demo); ``load_images`` defaults to
    ``vggt.utils.load_fn.load_and_preprocess_images`` (a tensor, or (images, masks)
    from newer upstream)."""
    import torch

    placements = vggt_placements(image_sizes(views), LOADER_MODE)
    with masked_image_files(views) as paths:
        if load_images is None:
            from vggt.utils.load_fn import load_and_preprocess_images as load_images
        images = load_images(paths, mode=LOADER_MODE)
        if isinstance(images, (tuple, list)):  # newer upstream: (images, alpha masks)
            images = images[0]
        check_grid("vggt", tuple(images.shape[-2:]), placements)
        with torch.no_grad(), autocast(device, dtype):
            pred = model_obj(images.to(device))
        return vggt_prediction(pred, views, placements)


BACKEND = register_backend(
    Backend(
        name="vggt",
        predict=lambda views, cfg, rng: model_predict(BACKEND, cfg, views),
        requires=("torch", "torchvision", "vggt"),
        install=INSTALL,
        preflight=lambda cfg: model_preflight(BACKEND, cfg),
        load=load,
        infer=infer,
        conf_percentile=MODEL_CONF_PERCENTILE,
    )
)
