"""The features and segment stages' own preprocessing and post-processing against
transformers' official ``DINOv3ViTImageProcessor``, ``Sam2Processor`` and
``post_process_grounded_object_detection``.

In transformers 5 those image processors are torchvision-backed, and the stages
deliberately do without torchvision; these tests run where it is installed (a
GPU box's CUDA torch wheel brings it) and skip, saying so, elsewhere."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
from test_segment import disc_image, tiny_models  # noqa: F401  (tiny_models is a fixture)

from stages import features, segment

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")
pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("torchvision") is None,
    reason=f"transformers {transformers.__version__}'s Sam2 / DINOv3 image processors need torchvision, which this "
    "venv lacks (the CPU torch pin has no matching torchvision wheel): run where torchvision is installed",
)

#: Mean absolute difference allowed between our and the official pixel values, in
#: ImageNet-normalized units (about 0.5 % of the 0-255 range): PIL's and
#: torchvision's bilinear filters round differently.
PIXEL_MEAN_TOL = 0.02
#: Share of pixels whose SAM mask may differ (the bilinear upsampling's rounding at the edge).
MASK_TOL = 0.005
#: Box corners, in pixels.
BOX_TOL = 1e-3


def test_dinov3_preprocessing_is_the_official_processors():
    from transformers import DINOv3ViTImageProcessor

    img, disc = disc_image(w=160, h=120)
    size = 64
    ours = features.preprocess([img], [disc], size, "squash")
    proc = DINOv3ViTImageProcessor(size={"height": size, "width": size})
    masked = np.where(disc[..., None], img, 0).astype(np.uint8)
    theirs = proc(images=masked, return_tensors="pt")["pixel_values"].numpy()
    assert theirs.shape == ours.shape
    assert np.abs(theirs - ours).mean() < PIXEL_MEAN_TOL


def test_sam2_inputs_and_masks_are_the_official_processors(tiny_models):  # noqa: F811
    from transformers import Sam2ImageProcessor, Sam2Model, Sam2Processor

    sam = Sam2Model.from_pretrained(tiny_models / "sam2").eval()
    size = segment.sam_size(sam)
    img, _disc = disc_image(w=160, h=120)
    box = np.array([60.0, 10.0, 140.0, 90.0])
    proc = Sam2Processor(image_processor=Sam2ImageProcessor(size={"height": size, "width": size}))
    inputs = proc(images=img, input_boxes=[[box.tolist()]], return_tensors="pt")
    ours = segment.sam_input(img, size)
    assert inputs["pixel_values"].shape == ours.shape
    assert np.abs(inputs["pixel_values"].numpy() - ours).mean() < PIXEL_MEAN_TOL
    scaled = box * np.array([size / 160, size / 120, size / 160, size / 120])
    assert np.allclose(inputs["input_boxes"][0, 0].numpy(), scaled, atol=BOX_TOL)
    # the mask: the official post-processing of the same model output
    mask, _ = segment.mask_from_box(sam, img, box, "cpu")
    with torch.inference_mode():
        out = sam(
            pixel_values=torch.from_numpy(ours),
            input_boxes=torch.tensor(scaled[None, None], dtype=torch.float32),
            multimask_output=False,
        )
    theirs = proc.post_process_masks(out.pred_masks, inputs["original_sizes"], binarize=True)[0][0, 0].numpy()
    assert theirs.shape == mask.shape
    assert np.mean(theirs != mask) < MASK_TOL


def test_best_box_is_the_official_post_processing(tiny_models):  # noqa: F811
    from transformers import GroundingDinoForObjectDetection, GroundingDinoProcessor

    det = GroundingDinoForObjectDetection.from_pretrained(tiny_models / "grounding-dino").eval()
    proc = GroundingDinoProcessor.from_pretrained(tiny_models / "grounding-dino")
    img, _ = disc_image(w=160, h=120)
    text = segment.detector_text("pasta")
    box, score = segment.detect(det, proc, img, text, "cpu")
    from PIL import Image

    inputs = proc(images=Image.fromarray(img), text=text, return_tensors="pt")
    with torch.inference_mode():
        out = det(**inputs)
    res = proc.post_process_grounded_object_detection(
        out, input_ids=inputs["input_ids"], threshold=0.0, text_threshold=0.0, target_sizes=[(120, 160)]
    )[0]
    k = int(torch.argmax(res["scores"]))
    theirs = np.clip(res["boxes"][k].numpy(), 0, [160, 120, 160, 120])
    assert score == pytest.approx(float(res["scores"][k]), rel=1e-5)
    assert np.allclose(box, theirs, atol=BOX_TOL * 160)
