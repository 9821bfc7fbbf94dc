"""Stage ``features``: one frozen DINOv3 descriptor per masked view.

DINOv3 ViT-S/16 through Hugging Face transformers (``DINOv3ViTModel``,
transformers >= 4.56), weights from a local folder or a hub id
(``features.model``); nothing is downloaded by tests or CI. Preprocessing
is ours (no torchvision): the view composited on black, fitted into an
``image_size`` square (a multiple of the patch size) without distortion —
``aspect = "pad"`` resizes the longer side to ``image_size`` and pads the
shorter one with black, centred (the background is black already);
``"squash"`` resizes both sides to ``image_size`` as earlier versions did —
then scaled to [0, 1] and normalized with the ImageNet mean and std. Descriptors are the pooler
(CLS) output, or the mean of the patch tokens under the mask
(``pooling = "mask_mean"``); stored as float16 (V, D) in ``features.npy``.

With no model configured the stage cannot run: ``volsurf features`` says how
to provide one, and ``volsurf run`` skips it with that message, leaving the
assets pending (not failed, not faked).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from stages import artifacts as art
from stages.base import (
    ConfigValueError,
    Rejected,
    Stage,
    StageResult,
    Unavailable,
    cached_model,
    check_config,
    option,
    require,
)
from stages.checkpoints import checkpoint_revision, offline_checkpoint

ARTIFACT = art.FEATURES_ARTIFACT
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
HOW_TO = (
    "set features.model to a local DINOv3 folder (saved with save_pretrained, e.g. a snapshot of "
    "facebook/dinov3-vits16-pretrain-lvd1689m) or a hub id on a machine that can reach the hub: "
    "--set features.model=/path/to/dinov3-vits16; it needs pip install torch 'transformers>=4.56'"
)
#: What the stage imports beyond the core dependencies, and how to install it.
REQUIRES = ("torch", "transformers")
INSTALL = "pip install torch 'transformers>=4.56'"
ASPECTS = ("pad", "squash")


@dataclass(frozen=True)
class FeaturesConfig:
    model: str = option("", "Local DINOv3 folder or hub id (empty: the stage waits, assets stay pending).")
    pooling: str = option(
        "cls",
        "Descriptor: cls (pooler output) or mask_mean (mean of patch tokens under the mask).",
        choices=("cls", "mask_mean"),
    )
    image_size: int = option(224, "Square input size in pixels (a multiple of the patch size).")
    aspect: str = option(
        "pad",
        "pad (keep the aspect ratio: longer side to image_size, black padding) or squash (distorts).",
        choices=ASPECTS,
    )
    batch_size: int = option(16, "Views per forward pass.", significant=False)
    device: str = option("auto", "auto (GPU when present), cpu or cuda.", significant=False)

    def __post_init__(self):
        check_config(self, "features", image_size=(1, 8192), batch_size=(1, None))


FIELDS = [
    pa.field("model", pa.string()),
    pa.field("model_revision", pa.string()),
    pa.field("pooling", pa.string()),
    pa.field("aspect", pa.string()),
    pa.field("num_views", pa.int32()),
    pa.field("dim", pa.int32()),
    pa.field("dtype", pa.string()),
    pa.field("device", pa.string()),
]


def _require():
    require("features stage", REQUIRES, INSTALL)
    import torch

    try:
        from transformers import DINOv3ViTModel
    except ImportError as exc:
        raise Unavailable(f"features stage needs transformers>=4.56 ({exc}): {INSTALL}") from exc
    return torch, DINOv3ViTModel


def load(model: str, device: str = "auto"):
    """The DINOv3 model (cached per process) and the device it is on."""
    if not model:
        raise Unavailable(f"features: no model configured; {HOW_TO}")
    path = offline_checkpoint(model, "features.model")  # a folder or a cached hub id: never the network
    torch, cls = _require()
    dev = ("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else device

    def _load():
        m = cls.from_pretrained(str(path), local_files_only=True).to(dev).eval()
        m.volsurf_revision = checkpoint_revision(path)
        return m

    return cached_model(("features", model, dev), _load), dev


def fit(image, size: int, aspect: str = "pad", resample=None):
    """A PIL image fitted into a ``size`` square: padded (aspect kept) or squashed."""
    from PIL import Image

    resample = Image.BILINEAR if resample is None else resample
    if aspect == "squash":
        return image.resize((size, size), resample)
    if aspect != "pad":
        raise ValueError(f"features.aspect must be one of {ASPECTS}, got {aspect!r}")
    w, h = image.size
    s = size / max(w, h)
    nw, nh = max(1, round(w * s)), max(1, round(h * s))
    canvas = Image.new(image.mode, (size, size), 0)
    canvas.paste(image.resize((nw, nh), resample), ((size - nw) // 2, (size - nh) // 2))
    return canvas


def preprocess(images: list[np.ndarray], masks: list[np.ndarray], size: int, aspect: str = "pad") -> np.ndarray:
    """(V, 3, size, size) float32: masked views on black, fitted (:func:`fit`), ImageNet-normalized."""
    from PIL import Image

    out = np.empty((len(images), 3, size, size), np.float32)
    mean, std = np.array(IMAGENET_MEAN, np.float32), np.array(IMAGENET_STD, np.float32)
    for i, (img, m) in enumerate(zip(images, masks, strict=False)):
        rgb = np.where(m[..., None], img, 0).astype(np.uint8)
        x = np.asarray(fit(Image.fromarray(rgb), size, aspect), np.float32) / 255.0
        out[i] = ((x - mean) / std).transpose(2, 0, 1)
    return out


def patch_masks(masks: list[np.ndarray], size: int, patch: int, aspect: str = "pad") -> np.ndarray:
    """(V, P) bool: patches whose fitted mask is mostly object (same geometry as :func:`preprocess`)."""
    from PIL import Image

    g = size // patch
    out = []
    for m in masks:
        full = fit(Image.fromarray(m.astype(np.uint8) * 255), size, aspect)
        small = np.asarray(full.resize((g, g), Image.BOX), np.float32) / 255.0
        out.append((small >= 0.5).ravel())
    return np.array(out)


def embed(model, dev: str, batch: np.ndarray, masks: list[np.ndarray], cfg: FeaturesConfig) -> np.ndarray:
    """(V, D) float32 descriptors of preprocessed views."""
    import torch

    feats = []
    patch = int(model.config.patch_size)
    pm = patch_masks(masks, cfg.image_size, patch, cfg.aspect) if cfg.pooling == "mask_mean" else None
    with torch.inference_mode():
        for s in range(0, len(batch), cfg.batch_size):
            x = torch.from_numpy(batch[s : s + cfg.batch_size]).to(dev)
            out = model(pixel_values=x)
            if cfg.pooling == "cls":
                f = out.pooler_output
            else:
                tokens = out.last_hidden_state[:, 1 + int(getattr(model.config, "num_register_tokens", 0)) :]
                w = torch.from_numpy(pm[s : s + cfg.batch_size].astype(np.float32)).to(dev)
                w = torch.where(w.sum(1, keepdim=True) > 0, w, torch.ones_like(w))  # empty mask: plain mean
                f = (tokens * w[..., None]).sum(1) / w.sum(1, keepdim=True)
            feats.append(f.float().cpu().numpy())
    return np.concatenate(feats)


def run(inp, cfg: FeaturesConfig, rng) -> StageResult:
    if cfg.image_size <= 0:
        raise Rejected("bad_config", "features.image_size must be positive")
    model, dev = load(cfg.model, cfg.device)
    patch = int(model.config.patch_size)
    if cfg.image_size % patch:
        raise Rejected(
            "bad_config", f"features.image_size={cfg.image_size} is not a multiple of the patch size {patch}"
        )
    views = sorted(inp.tables["views"], key=lambda r: r["view"])
    if any(not v.get("image") or not v.get("mask") for v in views):
        raise Rejected("no_images", "features need the views' images and masks: keep rgb and mask in render.outputs")
    images = [art.read_image(inp.path("render", v["image"])) for v in views]
    masks = [art.read_mask(inp.path("render", v["mask"])) for v in views]
    feats = embed(model, dev, preprocess(images, masks, cfg.image_size, cfg.aspect), masks, cfg).astype(np.float16)
    cols = {
        "model": cfg.model,
        "model_revision": getattr(model, "volsurf_revision", "") or None,
        "pooling": cfg.pooling,
        "aspect": cfg.aspect,
        "num_views": len(views),
        "dim": int(feats.shape[1]),
        "dtype": "float16",
        "device": dev,
    }
    return StageResult(columns=cols, artifacts={ARTIFACT: art.writer(art.write_npy, feats)})


def preflight(cfg: FeaturesConfig) -> dict:
    model, dev = load(cfg.model, cfg.device)
    patch = int(model.config.patch_size)
    if cfg.image_size % patch:
        raise ConfigValueError(
            f"features.image_size = {cfg.image_size}: must be a multiple of the model's patch size {patch}"
        )
    return {"model": cfg.model, "device": dev}


STAGE = Stage(
    name="features",
    version=2,
    needs="reconstruct",
    config=FeaturesConfig,
    fields=FIELDS,
    run=run,
    doc="One frozen DINOv3 ViT-S/16 descriptor per masked view (float16, V x 384).",
    preflight=preflight,
    optional=True,
    requires=REQUIRES,
    install=INSTALL,
    accelerated=lambda cfg: True,
)
