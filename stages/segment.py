"""Stage ``segment``: object masks for real photos that come without them.

Photo scenes only (the food domain); mesh assets step over the stage
(``applies_to``: no row, render reads them past it; rendered masks are
exact), and scenes whose every image has a user mask pass through
(``mask_source = "user"``): user ``masks/`` always win, image by image.

Backend ``grounded_sam2`` (Grounded-SAM 2, as the paper segmented MetaFood)
through Hugging Face transformers: ``GroundingDinoForObjectDetection`` with
its ``GroundingDinoProcessor`` finds the box of the text prompt, ``Sam2Model``
turns the box into a mask. Weights from local folders (``segment.model``
holding ``grounding-dino/`` and ``sam2/``, or ``segment.detector`` and
``segment.sam`` each), never downloaded by tests or CI.

The box: per detector query the score is the highest sigmoid of its text
logits (as ``post_process_grounded_object_detection``); the best query wins
when its score reaches ``box_threshold``, else the view gets an empty mask.
Boxes come as (cx, cy, w, h) relative to the image and are turned into
pixel corners. SAM 2's input is ours (no torchvision): the image resized to
the model's square input (``prompt_encoder_config.image_size``), scaled to
[0, 1], ImageNet-normalized; the box scaled to that square; the low-resolution
mask logits resized bilinearly to the photo and thresholded at 0 (as
``Sam2Processor.post_process_masks``).

The prompt: the scene's ``prompt.txt``, else a ``class`` field in its
``cameras.json``, else ``segment.prompt``.

Artifacts: ``masks/<stem>.png`` (255 = object) for each image without a user
mask, and ``segments.json`` (per image stem: box, box score, mask area, SAM's
IoU estimate), which the ``render`` stage reads into the ``views`` rows.

With no model configured the stage cannot run on the scenes that need it:
``volsurf segment`` exits 2 naming the fix, ``volsurf run`` skips them and
they stay pending; everything else goes on.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from manifests.remote import url_protocol
from stages import artifacts as art
from stages.base import Rejected, Stage, StageResult, Unavailable, option
from stages.checkpoints import checkpoint_revision, offline_checkpoint
from stages.photos import (
    CAMERAS_FILE,
    PROMPT_FILE,
    SEGMENTS,
    check_copy,
    is_photo,
    photo_domain,
    read_photo,
    scene_dir,
    scene_images,
)

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
HOW_TO = (
    "set segment.model to a local folder holding grounding-dino/ and sam2/ (each saved with save_pretrained, e.g. "
    "snapshots of IDEA-Research/grounding-dino-tiny and facebook/sam2.1-hiera-tiny): "
    "--set segment.model=/path/to/gsam2 (or segment.detector=... and segment.sam=...); "
    "it needs pip install 'volsurf[segment]' (torch, transformers>=4.56); "
    "or give the scene masks/ of its own"
)
_MODELS: dict = {}  # (detector, sam, device) -> loaded models, one load per worker process


@dataclass(frozen=True)
class SegmentConfig:
    backend: str = option(
        "grounded_sam2", "Segmenter: grounded_sam2 (Grounding DINO box, SAM 2 mask).", choices=("grounded_sam2",)
    )
    model: str = option("", "Local folder with grounding-dino/ and sam2/ (empty: scenes without masks stay pending).")
    detector: str = option("", "Grounding DINO folder or hub id (overrides model/grounding-dino).")
    sam: str = option("", "SAM 2 folder or hub id (overrides model/sam2).")
    prompt: str = option("", "Text prompt when a scene has no prompt.txt and no class in cameras.json.")
    box_threshold: float = option(0.25, "Below this detector score the view gets an empty mask (flagged for QA).")
    device: str = option("auto", "auto (GPU when present), cpu or cuda.", significant=False)


FIELDS = [
    pa.field("mask_source", pa.string()),
    pa.field("prompt", pa.string()),
    pa.field("prompt_source", pa.string()),
    pa.field("masks_user", pa.int32()),
    pa.field("masks_predicted", pa.int32()),
    pa.field("masks_empty", pa.int32()),
    pa.field("box_score_min", pa.float64()),
    pa.field("model", pa.string()),
    pa.field("model_revision", pa.string()),
    pa.field("device", pa.string()),
]


# ------------------------------------------------------------------ scene
def wants(inp) -> bool:
    """A photo scene with at least one image lacking a user mask needs the model."""
    return is_photo(inp) and any(m is None for _, m in scene_images(scene_dir(inp)))


def scene_prompt(scene: Path, default: str) -> tuple[str, str]:
    """(prompt, where it came from): prompt.txt, cameras.json's class, segment.prompt."""
    p = scene / PROMPT_FILE
    if p.is_file() and p.read_text(errors="replace").strip():
        return p.read_text(errors="replace").strip(), "prompt.txt"
    c = scene / CAMERAS_FILE
    if c.is_file():
        try:
            cls = json.loads(c.read_text()).get("class")
        except (ValueError, AttributeError):
            cls = None
        if isinstance(cls, str) and cls.strip():
            return cls.strip(), "cameras.json"
    return default.strip(), "config" if default.strip() else ""


def detector_text(prompt: str) -> str:
    """Grounding DINO's text form: lower case, each class ended by a period."""
    parts = [p.strip().lower() for p in prompt.replace(",", ".").split(".") if p.strip()]
    return " ".join(f"{p}." for p in parts)


# ------------------------------------------------------------------ models
def model_paths(cfg: SegmentConfig) -> tuple[str, str]:
    def under(name: str) -> str:  # a folder, or a prefix on a bucket (Path would fold s3:// to s3:/)
        return f"{cfg.model.rstrip('/')}/{name}" if url_protocol(cfg.model) else str(Path(cfg.model) / name)

    det = cfg.detector or (under("grounding-dino") if cfg.model else "")
    sam = cfg.sam or (under("sam2") if cfg.model else "")
    return det, sam


def _require():
    try:
        import torch
        from transformers import GroundingDinoForObjectDetection, GroundingDinoProcessor, Sam2Model
    except ImportError as exc:
        raise Unavailable(
            f"segment stage needs torch and transformers>=4.56 ({exc}): pip install 'volsurf[segment]'"
        ) from exc
    return torch, GroundingDinoForObjectDetection, GroundingDinoProcessor, Sam2Model


def load(cfg: SegmentConfig):
    """(detector, its processor, SAM 2, device), cached per process."""
    det, sam = model_paths(cfg)
    if not det or not sam:
        raise Unavailable(f"segment: no model configured; {HOW_TO}")
    for p in (det, sam):
        if Path(p).is_absolute() and not Path(p).exists():
            raise Unavailable(f"segment: model folder {p} not found; {HOW_TO}")
    # a folder or a cached hub id each: never the network
    det_path, sam_path = offline_checkpoint(det, "segment.detector"), offline_checkpoint(sam, "segment.sam")
    torch, gd_cls, gd_proc, sam_cls = _require()
    dev = ("cuda" if torch.cuda.is_available() else "cpu") if cfg.device == "auto" else cfg.device
    key = (det, sam, dev)
    if key not in _MODELS:
        try:
            d = gd_cls.from_pretrained(str(det_path), local_files_only=True).to(dev).eval()
            proc = gd_proc.from_pretrained(str(det_path), local_files_only=True)
            s = sam_cls.from_pretrained(str(sam_path), local_files_only=True).to(dev).eval()
        except OSError as exc:
            raise Unavailable(f"segment: cannot load the models ({exc}); {HOW_TO}") from exc
        d.volsurf_revision, s.volsurf_revision = checkpoint_revision(det_path), checkpoint_revision(sam_path)
        _MODELS[key] = (d, proc, s, dev)
    return _MODELS[key]


def best_box(logits, pred_boxes, width: int, height: int) -> tuple[np.ndarray, float]:
    """The highest-scoring query's box as pixel corners (x0, y0, x1, y1) and its score.

    ``logits`` (Q, T) text logits per query, ``pred_boxes`` (Q, 4) as
    (cx, cy, w, h) relative to the image (Grounding DINO's output format).
    """
    with np.errstate(over="ignore"):  # masked text positions are -inf
        scores = 1.0 / (1.0 + np.exp(-np.asarray(logits, np.float64)))
    per_query = scores.max(axis=-1)
    q = int(np.argmax(per_query))
    cx, cy, w, h = np.asarray(pred_boxes, np.float64)[q]
    box = np.array([(cx - w / 2) * width, (cy - h / 2) * height, (cx + w / 2) * width, (cy + h / 2) * height])
    box = np.clip(box, 0, [width, height, width, height])
    return box, float(per_query[q])


def detect(detector, processor, image: np.ndarray, text: str, device: str) -> tuple[np.ndarray, float]:
    """Grounding DINO's best box for ``text`` in one image (pixel corners, score)."""
    import torch
    from PIL import Image

    inputs = processor(images=Image.fromarray(image), text=text, return_tensors="pt")
    inputs = {k: v.to(device) for k, v in inputs.items()}
    with torch.inference_mode():
        out = detector(**inputs)
    logits = out.logits[0].float().cpu().numpy()
    return best_box(logits, out.pred_boxes[0].float().cpu().numpy(), image.shape[1], image.shape[0])


def sam_input(image: np.ndarray, size: int) -> np.ndarray:
    """(1, 3, size, size) float32: SAM 2's input, resized and ImageNet-normalized."""
    from PIL import Image

    x = np.asarray(Image.fromarray(image).resize((size, size), Image.BILINEAR), np.float32) / 255.0
    x = (x - np.array(IMAGENET_MEAN, np.float32)) / np.array(IMAGENET_STD, np.float32)
    return x.transpose(2, 0, 1)[None].astype(np.float32)


def sam_size(sam) -> int:
    return int(sam.config.prompt_encoder_config.image_size)


def mask_from_box(sam, image: np.ndarray, box: np.ndarray, device: str) -> tuple[np.ndarray, float]:
    """SAM 2's mask (H, W) bool for a pixel box, and its IoU estimate."""
    import torch

    h, w = image.shape[:2]
    size = sam_size(sam)
    scaled = np.asarray(box, np.float64) * np.array([size / w, size / h, size / w, size / h])
    pix = torch.from_numpy(sam_input(image, size)).to(device)
    boxes = torch.tensor(scaled[None, None], dtype=torch.float32, device=device)
    with torch.inference_mode():
        out = sam(pixel_values=pix, input_boxes=boxes, multimask_output=False)
    low = out.pred_masks[0, 0, 0].float()[None, None]
    up = torch.nn.functional.interpolate(low, (h, w), mode="bilinear", align_corners=False)[0, 0]
    iou = float(out.iou_scores[0, 0, 0]) if getattr(out, "iou_scores", None) is not None else float("nan")
    return (up > 0).cpu().numpy(), iou


def segment_image(models, image: np.ndarray, text: str, threshold: float) -> dict:
    """Box and mask of one photo: {mask, box, box_score, iou}."""
    detector, processor, sam, dev = models
    box, score = detect(detector, processor, image, text, dev)
    if score < threshold or box[2] <= box[0] or box[3] <= box[1]:
        return {"mask": np.zeros(image.shape[:2], bool), "box": box.tolist(), "box_score": score, "iou": None}
    mask, iou = mask_from_box(sam, image, box, dev)
    return {"mask": mask, "box": box.tolist(), "box_score": score, "iou": iou}


# ------------------------------------------------------------------ stage
def run(inp, cfg: SegmentConfig, rng) -> StageResult:
    if not is_photo(inp):
        return StageResult(columns={"mask_source": "render"})
    scene = check_copy(inp)  # ingest's copy, checked against its hashes (source_copy_changed)
    pairs = scene_images(scene)
    todo = [img for img, m in pairs if m is None]
    cols = {"masks_user": len(pairs) - len(todo), "masks_predicted": len(todo)}
    if not todo:
        return StageResult(columns={**cols, "mask_source": "user"})
    prompt, where = scene_prompt(scene, cfg.prompt)
    if not prompt:
        raise Rejected(
            "no_prompt",
            "no text prompt: write the object's class in the scene's prompt.txt, a \"class\" "
            "in cameras.json, or --set segment.prompt=...; or give the scene masks/",
            cols,
        )
    models = load(cfg)
    text = detector_text(prompt)
    artifacts, segs, empty = {}, {}, 0
    for img_path in todo:
        image = read_photo(img_path)  # upright (EXIF orientation): masks live in that frame
        out = segment_image(models, image, text, cfg.box_threshold)
        area = int(out["mask"].sum())
        empty += area == 0
        segs[img_path.stem] = {
            "backend": cfg.backend,
            "box": out["box"],
            "box_score": out["box_score"],
            "iou": out["iou"],
            "mask_area": area,
            "mask": f"masks/{img_path.stem}.png",
        }
        artifacts[f"masks/{img_path.stem}.png"] = art.writer(art.write_mask, out["mask"])
    artifacts[SEGMENTS] = art.writer(art.write_json, segs)
    det, sam = model_paths(cfg)
    revision = " + ".join(getattr(m, "volsurf_revision", "") or "?" for m in (models[0], models[2]))
    cols.update(
        mask_source=cfg.backend if cols["masks_user"] == 0 else "mixed",
        prompt=prompt,
        prompt_source=where,
        masks_empty=empty,
        box_score_min=min(s["box_score"] for s in segs.values()),
        model=f"{det} + {sam}",
        model_revision=revision or None,
        device=models[3],
    )
    return StageResult(columns=cols, artifacts=artifacts)


def preflight(cfg: SegmentConfig) -> dict:
    det, sam = model_paths(cfg)
    *_, dev = load(cfg)
    return {"detector": det, "sam": sam, "device": dev}


STAGE = Stage(
    name="segment",
    version=1,
    needs="metrics",
    config=SegmentConfig,
    fields=FIELDS,
    run=run,
    doc="Masks for photos without them: Grounding DINO box from a text prompt, SAM 2 mask (photo domains only).",
    preflight=preflight,
    optional=True,
    wants=wants,
    applies=photo_domain,
    applies_to=is_photo,
)
