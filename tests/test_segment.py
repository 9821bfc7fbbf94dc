"""The segment stage: Grounding DINO box + SAM 2 mask through transformers.

Tiny models are built here from configs and saved with ``save_pretrained``
(nothing is downloaded); the real loading and inference path runs on them.
The box -> mask logic is checked on a disc on a plain background with fake
models that return the documented output formats.
"""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
from helpers import open_image
from PIL import Image

from pipeline.config import load_domain
from pipeline.registry import STAGES
from pipeline.runner import Runner, RunOptions
from stages import artifacts as art
from stages import segment
from stages.base import Unavailable

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

#: Mask IoU the adapter must reach on the synthetic disc (the fake SAM draws the box's inscribed ellipse).
DISC_IOU = 0.97
WORDS = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", "a", "food", "pasta", "disc", "soup", "plate"]


def tiny_detector_processor(folder):
    from transformers import BertTokenizer, GroundingDinoProcessor

    image_cls = getattr(transformers, "GroundingDinoImageProcessorPil", None)  # transformers 5 without torchvision
    image_cls = image_cls or transformers.GroundingDinoImageProcessor
    (folder / "vocab.txt").write_text("\n".join(WORDS) + "\n")
    return GroundingDinoProcessor(
        image_processor=image_cls(size={"shortest_edge": 64, "longest_edge": 96}),
        # the vocab path positionally: transformers 5 ignores vocab_file= and maps
        # every word to [UNK] (4.x takes it as vocab_file, 5 as vocab)
        tokenizer=BertTokenizer(str(folder / "vocab.txt")),
    )


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory):
    """A folder with grounding-dino/ and sam2/, tiny random models saved as a real snapshot would be."""
    from transformers import (
        BertConfig,
        GroundingDinoConfig,
        GroundingDinoForObjectDetection,
        Sam2Config,
        Sam2HieraDetConfig,
        Sam2MaskDecoderConfig,
        Sam2Model,
        Sam2PromptEncoderConfig,
        Sam2VisionConfig,
        SwinConfig,
    )

    torch.manual_seed(0)
    root = tmp_path_factory.mktemp("gsam2")
    det = root / "grounding-dino"
    det.mkdir()
    swin = SwinConfig(
        embed_dim=16,
        depths=[1, 1, 1, 1],
        num_heads=[1, 1, 2, 2],
        window_size=4,
        image_size=64,
        out_features=["stage2", "stage3", "stage4"],
    )
    bert = BertConfig(
        vocab_size=len(WORDS),
        hidden_size=32,
        num_hidden_layers=1,
        num_attention_heads=2,
        intermediate_size=37,
        max_position_embeddings=64,
    )
    cfg = GroundingDinoConfig(
        backbone_config=swin,
        text_config=bert,
        num_queries=20,
        encoder_layers=1,
        decoder_layers=2,
        encoder_ffn_dim=32,
        decoder_ffn_dim=32,
        encoder_attention_heads=2,
        decoder_attention_heads=2,
        d_model=32,
        num_feature_levels=3,
        encoder_n_points=2,
        decoder_n_points=2,
        max_text_len=32,
    )
    GroundingDinoForObjectDetection(cfg).save_pretrained(det)
    tiny_detector_processor(root).save_pretrained(det)
    hiera = Sam2HieraDetConfig(
        hidden_size=12,
        embed_dim_per_stage=[12, 24, 48, 96],
        num_attention_heads_per_stage=[1, 2, 4, 8],
        image_size=[128, 128],
    )
    vision = Sam2VisionConfig(
        backbone_config=hiera,
        backbone_channel_list=[96, 48, 24, 12],
        backbone_feature_sizes=[[32, 32], [16, 16], [8, 8]],
        fpn_hidden_size=32,
    )
    sam_cfg = Sam2Config(
        vision_config=vision,
        prompt_encoder_config=Sam2PromptEncoderConfig(
            hidden_size=32, image_size=128, patch_size=16, mask_input_channels=8
        ),
        mask_decoder_config=Sam2MaskDecoderConfig(
            hidden_size=32, mlp_dim=64, num_attention_heads=2, iou_head_hidden_dim=32
        ),
    )
    Sam2Model(sam_cfg).save_pretrained(root / "sam2")
    return root


# ------------------------------------------------------------------ box -> mask on a disc, fake models
def disc_image(w=160, h=120, c=(100.0, 50.0), r=30.0):
    v, u = np.mgrid[0:h, 0:w]
    disc = (u - c[0]) ** 2 + (v - c[1]) ** 2 <= r**2
    img = np.full((h, w, 3), 40, np.uint8)
    img[disc] = (230, 120, 30)
    return img, disc


class FakeDetector:
    """Grounding DINO's documented output: logits (B, Q, 256) and pred_boxes (B, Q, 4) as (cx, cy, w, h) in [0, 1]."""

    def __init__(self, boxes_scores):
        self.boxes_scores = boxes_scores
        self.config = SimpleNamespace(_commit_hash="")

    def __call__(self, **inputs):
        assert "pixel_values" in inputs and "input_ids" in inputs
        q = len(self.boxes_scores)
        logits = torch.full((1, q, 256), -10.0)
        for i, (_, score) in enumerate(self.boxes_scores):
            logits[0, i, 1] = float(np.log(score / (1 - score)))
        boxes = torch.tensor([[b for b, _ in self.boxes_scores]], dtype=torch.float32)
        return SimpleNamespace(logits=logits, pred_boxes=boxes)


class FakeSam:
    """SAM 2's documented output: pred_masks (B, N, 1, S/4, S/4) logits in the model's square input frame,
    iou_scores (B, N, 1). It draws the ellipse inscribed in the box it is given (input_boxes in that frame)."""

    config = SimpleNamespace(prompt_encoder_config=SimpleNamespace(image_size=1024), _commit_hash="")

    def __call__(self, pixel_values, input_boxes, multimask_output):
        assert pixel_values.shape == (1, 3, 1024, 1024) and not multimask_output
        x0, y0, x1, y1 = input_boxes[0, 0].tolist()
        s = 256 / 1024
        v, u = torch.meshgrid(torch.arange(256) + 0.5, torch.arange(256) + 0.5, indexing="ij")
        cx, cy, rx, ry = (x0 + x1) / 2 * s, (y0 + y1) / 2 * s, (x1 - x0) / 2 * s, (y1 - y0) / 2 * s
        inside = ((u - cx) / rx) ** 2 + ((v - cy) / ry) ** 2 - 1.0
        return SimpleNamespace(pred_masks=(-inside * 20)[None, None, None], iou_scores=torch.tensor([[[0.9]]]))


def test_box_to_mask_on_a_disc(tmp_path):
    img, disc = disc_image()
    h, w = disc.shape
    true_box = [(100 - 30) / w, (50 - 30) / h, (100 + 30) / w, (50 + 30) / h]
    cxcywh = [
        (true_box[0] + true_box[2]) / 2,
        (true_box[1] + true_box[3]) / 2,
        true_box[2] - true_box[0],
        true_box[3] - true_box[1],
    ]
    decoy = [0.2, 0.7, 0.2, 0.2]
    models = (FakeDetector([(decoy, 0.4), (cxcywh, 0.8)]), tiny_detector_processor(tmp_path), FakeSam(), "cpu")
    out = segment.segment_image(models, img, segment.detector_text("Disc"), threshold=0.25)
    assert out["box_score"] == pytest.approx(0.8, abs=1e-6)
    assert np.allclose(out["box"], [70, 20, 130, 80], atol=1e-3)  # best query, pixel corners of the original image
    iou = (out["mask"] & disc).sum() / (out["mask"] | disc).sum()
    assert out["mask"].shape == disc.shape and iou >= DISC_IOU, iou
    # below the threshold: an empty mask, the score kept for QA
    low = (FakeDetector([(cxcywh, 0.1)]), models[1], FakeSam(), "cpu")
    out = segment.segment_image(low, img, "disc.", threshold=0.25)
    assert out["mask"].sum() == 0 and out["box_score"] == pytest.approx(0.1, abs=1e-6)


def test_prompt_sources(tmp_path):
    assert segment.detector_text("Pasta, Soup") == "pasta. soup."
    assert segment.scene_prompt(tmp_path, "food") == ("food", "config")
    (tmp_path / "cameras.json").write_text(json.dumps({"class": "rice"}))
    assert segment.scene_prompt(tmp_path, "food") == ("rice", "cameras.json")
    (tmp_path / "prompt.txt").write_text("fried egg\n")
    assert segment.scene_prompt(tmp_path, "food") == ("fried egg", "prompt.txt")
    assert segment.scene_prompt(tmp_path / "none", "") == ("", "")


def test_no_model_says_how_to_provide_one():
    with pytest.raises(Unavailable, match=r"segment\.model"):
        segment.load(segment.SegmentConfig())
    with pytest.raises(Unavailable, match="not found"):
        segment.load(segment.SegmentConfig(model="/nonexistent/gsam2"))


# ------------------------------------------------------------------ the real path on tiny models
def test_tiny_detector_sees_the_prompt(tiny_models):
    """The saved processor tokenizes the stage's prompt into its words, none unknown
    (under transformers 5 the old tokenizer mapped every word to [UNK])."""
    from transformers import GroundingDinoProcessor

    tok = GroundingDinoProcessor.from_pretrained(tiny_models / "grounding-dino").tokenizer
    words = tok.convert_ids_to_tokens(tok(segment.detector_text("Pasta, soup"))["input_ids"])
    assert words == ["[CLS]", "pasta", ".", "soup", ".", "[SEP]"]


def test_tiny_models_through_the_pipeline(tmp_path, tiny_models):
    from test_photos import VIEWS, make_scene

    scene = tmp_path / "src" / "pasta"
    make_scene(scene)
    for p in sorted((scene / "masks").iterdir())[: VIEWS // 2]:
        p.unlink()  # half the images come without a user mask
    (scene / "prompt.txt").write_text("pasta")
    overrides = (f"segment.model={tiny_models}", "segment.box_threshold=0.0", "render.max_bad_view_share=1.0")
    cfg = load_domain("food", STAGES, overrides, str(tmp_path / "src"))
    r = Runner(cfg, tmp_path / "out", options=RunOptions(workers=0, quiet=True))
    r.run(["ingest", "watertight", "normalize", "metrics", "segment", "sfm", "render"])
    row = next(iter(r.current_rows("segment").values()))
    assert row["status"] == "ok", row
    assert (row["mask_source"], row["prompt"], row["prompt_source"]) == ("mixed", "pasta", "prompt.txt")
    assert (row["masks_user"], row["masks_predicted"]) == (VIEWS - VIEWS // 2, VIEWS // 2)
    segs = art.read_json(r.root / next(a for a in row["artifacts"] if a.endswith("segments.json")))
    assert len(segs) == VIEWS // 2 and all(0.0 <= s["box_score"] <= 1.0 for s in segs.values())
    # the same numbers as the adapter called by hand on the saved models
    models = segment.load(segment.SegmentConfig(model=str(tiny_models), device="cpu"))
    stem = sorted(segs)[0]
    img = np.asarray(Image.open(scene / "images" / f"{stem}.jpg").convert("RGB"))
    ref = segment.segment_image(models, img, "pasta.", 0.0)
    assert ref["box_score"] == pytest.approx(segs[stem]["box_score"], rel=1e-5)
    mask = np.asarray(open_image(r.root / f"artifacts/segment/{row['asset_id']}/masks/{stem}.png")) > 0
    assert mask.shape == img.shape[:2] and np.array_equal(mask, ref["mask"])
    # user masks win; predicted ones carry their box score and QA flag into the views rows
    views = r.table_rows("render", "views")
    assert len(views) == VIEWS
    by_source = {s: [v for v in views if v["mask_source"] == s] for s in ("user", "grounded_sam2")}
    assert len(by_source["user"]) == VIEWS - VIEWS // 2 and len(by_source["grounded_sam2"]) == VIEWS // 2
    assert all(v["box_score"] is None for v in by_source["user"])
    assert all(v["box_score"] is not None and v["mask_area"] >= 0 for v in by_source["grounded_sam2"])
    ren = next(iter(r.current_rows("render").values()))
    assert ren["mask_source"] == "mixed" and ren["views_mask_qa"] == sum(v["mask_qa"] is not None for v in views)


def test_generator_domains_leave_the_photo_stages_out(tmp_path):
    import trimesh

    from pipeline.registry import chain

    cfg = load_domain("primitives", STAGES, ("ingest.count=1",))
    r = Runner(cfg, tmp_path / "a", options=RunOptions(workers=0, quiet=True))
    assert "segment" not in r.by_name and "sfm" not in r.by_name
    assert [s.name for s in chain(r.stages, "render")][-2:] == ["metrics", "render"]  # render's keys as before
    # a folder of meshes: the photo stages step aside for its meshes (no rows), render reads past them
    (tmp_path / "src").mkdir()
    trimesh.creation.box().export(tmp_path / "src" / "box.obj")
    cfg = load_domain("generic", STAGES, (), str(tmp_path / "src"))
    r = Runner(cfg, tmp_path / "b", options=RunOptions(workers=0, quiet=True))
    r.run(["ingest", "watertight", "normalize", "metrics", "segment", "sfm"])
    assert r.current_rows("segment") == {} and r.current_rows("sfm") == {}
    assert (r.results["segment"].passing, r.results["sfm"].passing) == (1, 1)
    assert len(r.inputs("render")) == 1


def test_mask_qa_flags_empty_and_background_masks():
    from stages.render import mask_qa

    _, disc = disc_image()
    assert mask_qa(disc, 0.002, 0.5) == (0.0, None)
    assert mask_qa(np.zeros_like(disc), 0.002, 0.5)[1] == "empty"
    share, flag = mask_qa(~disc, 0.002, 0.5)  # the segmenter took the background
    assert share == 1.0 and flag == "border"
