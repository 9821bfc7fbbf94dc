"""Backend ``mapanything``: Meta's MapAnything (not on PyPI), imported lazily,
loaded offline from a local checkpoint folder or a cached hub id
(``reconstruct.model``).

Offline: upstream builds its DINOv2 encoder with ``torch.hub.load`` (network,
then the 4.5 GB DINOv2-giant weights) before the checkpoint overwrites every
weight. Here ``torch.hub.load`` is replaced while the model is built by
MapAnything's own vendored DINOv2 (``mapanything.models.external.dinov2``)
without pretrained weights; any other hub request is :class:`Unavailable`.
"""

from __future__ import annotations

from contextlib import contextmanager

import numpy as np

from stages.base import Unavailable
from stages.reconstruct.backend import Backend, Prediction, View, register_backend
from stages.reconstruct.loaders import check_grid, mapanything_placements, place_mask, resample_mask
from stages.reconstruct.models import (
    MODEL_CONF_PERCENTILE,
    image_sizes,
    load_pretrained,
    masked_image_files,
    model_predict,
    model_preflight,
    to_numpy,
)

# --no-deps: mapanything pins rerun-sdk~=0.24.1 (below what `volsurf view` needs) for its own viewer
# only; the extra holds its runtime needs (torchvision: its image loader imports it).
INSTALL = (
    "pip install 'volsurf[mapanything]' && "
    "pip install --no-deps 'mapanything @ git+https://github.com/facebookresearch/map-anything'"
)
#: torch hub repository of the encoder MapAnything asks for.
DINOV2_HUB = "facebookresearch/dinov2"


def mapanything_prediction(outputs: list[dict], views: list[View], placements=None) -> Prediction:
    """Convert MapAnything's ``infer`` output (one dict per view).

    Per view: ``pts3d`` (B, H, W, 3) world points, ``conf`` (B, H, W),
    ``mask`` (B, H, W, 1). Masked pixels come back as zeros, not dropped:
    select with the model's mask (validity) and with our mask sent through the
    loader's resize and crop (``placements``, :func:`mapanything_placements`
    of the views' sizes unless given) to the model's grid (background).
    """
    placements = placements or mapanything_placements(image_sizes(views))
    pts, conf, valid, bg, vid = [], [], [], [], []
    for i, (out, v) in enumerate(zip(outputs, views, strict=False)):
        p = to_numpy(out["pts3d"])[0]
        c = to_numpy(out["conf"])[0]
        m = to_numpy(out["mask"])[0].reshape(p.shape[:2]) > 0.5 if "mask" in out else np.ones(p.shape[:2], bool)
        ours = resample_mask(place_mask(v.mask, placements[i]), p.shape[:2])
        pts.append(p.reshape(-1, 3))
        conf.append(c.reshape(-1))
        valid.append(m.reshape(-1))
        bg.append(~ours.reshape(-1))
        vid.append(np.full(p.shape[0] * p.shape[1], i))
    return Prediction(
        np.concatenate(pts), np.concatenate(conf), np.concatenate(valid), np.concatenate(bg), np.concatenate(vid)
    )


def _import_class():
    from mapanything.models import MapAnything
    from mapanything.utils.image import load_images  # noqa: F401  (torchvision: fail at load, not per asset)

    return MapAnything


@contextmanager
def hub_free_encoder():
    """While building MapAnything: ``torch.hub.load("facebookresearch/dinov2", name)``
    builds the vendored DINOv2 without weights (the checkpoint holds them); any other
    torch hub request is refused (``Unavailable``), never fetched."""
    import torch
    from mapanything.models.external.dinov2.hub import backbones

    real = torch.hub.load

    def load(repo_or_dir, model, *args, **kwargs):
        if str(repo_or_dir).split(":")[0].rstrip("/") == DINOV2_HUB and hasattr(backbones, model):
            return getattr(backbones, model)(pretrained=False)
        raise Unavailable(
            f"the MapAnything checkpoint asks torch hub for {repo_or_dir}:{model}, which volsurf "
            "does not fetch at run time; use a checkpoint whose encoder is DINOv2 (the released "
            "facebook/map-anything and facebook/map-anything-apache are)"
        )

    torch.hub.load = load
    try:
        yield
    finally:
        torch.hub.load = real


def _build(cls, path):
    with hub_free_encoder():
        return cls.from_pretrained(str(path))


def load(model: str, device: str):
    return load_pretrained("mapanything", model, device, _import_class, INSTALL, build=_build)


def infer(model_obj, views: list[View], device: str = "cpu", load_images=None, dtype: str = "fp32") -> Prediction:
    """Run a loaded model (or any object with its ``infer``) in ``dtype`` (fp32, bf16
    or fp16 autocast: upstream's ``use_amp`` / ``amp_dtype``); ``load_images`` defaults
    to ``mapanything.utils.image.load_images``."""
    placements = mapanything_placements(image_sizes(views))
    with masked_image_files(views) as paths:
        if load_images is None:
            from mapanything.utils.image import load_images
        inputs = load_images(paths)
        check_grid("mapanything", tuple(inputs[0]["img"].shape[-2:]), placements)
        out = model_obj.infer(
            inputs,
            apply_mask=True,
            mask_edges=True,
            apply_confidence_mask=False,
            use_amp=dtype != "fp32",
            amp_dtype=dtype,
        )
        return mapanything_prediction(out, views, placements)


BACKEND = register_backend(
    Backend(
        name="mapanything",
        predict=lambda views, cfg, rng: model_predict(BACKEND, cfg, views),
        requires=("torch", "torchvision", "mapanything", "uniception"),
        install=INSTALL,
        preflight=lambda cfg: model_preflight(BACKEND, cfg),
        load=load,
        infer=infer,
        conf_percentile=MODEL_CONF_PERCENTILE,
    )
)
