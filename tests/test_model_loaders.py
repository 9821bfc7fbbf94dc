"""The model backends' adapters against fakes of the upstream image loaders that
resize, crop, pad and pick MapAnything's size from the *average* aspect exactly as
``mapanything.utils.image.load_images`` and ``vggt.utils.load_fn.load_and_preprocess_images``
do (written here from upstream's code, independently of ``stages/reconstruct/loaders.py``).

The fake models report, for every pixel of the grid they were given, whether they
saw the object there; the adapter's background flags must agree with that on
landscape renders, portrait photos and a phone set that mixes orientations.
Offline loading, precision and the checkpoint revision are checked here too;
the real upstream classes are in ``test_model_contracts.py``."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from stages import reconstruct
from stages.base import Unavailable
from stages.reconstruct import models
from stages.reconstruct.backend import View

torch = pytest.importorskip("torch")
Image = pytest.importorskip("PIL.Image")

#: Share of the object's pixels (as the model saw them) whose background flag may
#: disagree: the loaders' Lanczos / bicubic filters blur the silhouette's edge
#: by a pixel or two, which nearest-sampled masks do not follow.
ALIGN_TOL = 0.02
#: The object's grey level: the loaders pad with white and we composite on black,
#: so a grey object is told apart from both.
GREY = 128
#: What the fake model counts as "object" (the grey, on a 0-1 scale).
SEEN_LO, SEEN_HI = 0.25, 0.75
#: DINOv2's normalization, which MapAnything's loader applies.
DINO_MEAN, DINO_STD = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])
#: The offline failure must come at once, not after a network time-out (sockets are refused
#: as well, so no connection is even tried; the bound is loose for a loaded machine).
OFFLINE_SECONDS = 20.0
REPO = Path(__file__).resolve().parent.parent

# ------------------------------------------------------------ upstream-exact fakes
MAPA_518 = {
    1.000: (518, 518),
    1.321: (518, 392),
    1.542: (518, 336),
    1.762: (518, 294),
    2.056: (518, 252),
    3.083: (518, 168),
    0.757: (392, 518),
    0.649: (336, 518),
    0.567: (294, 518),
    0.486: (252, 518),
}


def fake_mapanything_load_images(paths):
    """``load_images(paths)`` (fixed_mapping, 518): one target from the average aspect;
    ``crop_resize_if_necessary``: Lanczos (bicubic when enlarging) to cover it, centre crop."""
    imgs = [Image.open(p).convert("RGB") for p in paths]
    avg = sum(i.size[0] / i.size[1] for i in imgs) / len(imgs)
    tw, th = MAPA_518[min(sorted(MAPA_518), key=lambda k: abs(k - avg))]
    out = []
    for img in imgs:
        s = max(np.array((tw, th)) / img.size) + 1e-8
        size = tuple(np.floor(np.array(img.size) * s).astype(int))
        img = img.resize(size, resample=Image.LANCZOS if s < 1 else Image.BICUBIC)
        left, top = (img.size[0] - tw) // 2, (img.size[1] - th) // 2
        img = img.crop((left, top, left + tw, top + th))
        x = (np.asarray(img, np.float32) / 255 - DINO_MEAN) / DINO_STD
        out.append(
            {
                "img": torch.from_numpy(x.transpose(2, 0, 1)).float()[None],
                "data_norm_type": ["dinov2"],
                "true_shape": np.int32([img.size[::-1]]),
            }
        )
    return out


def fake_vggt_load(paths, mode="crop", as_tuple=False):
    """``load_and_preprocess_images(paths, mode)``: bicubic to width 518 (crop) or longest
    side 518 (pad, then padded white to 518 x 518), centre crop to 518 rows, then
    every image padded white (centred) to the largest shape."""
    ims = []
    for p in paths:
        img = Image.open(p)
        w, h = img.size
        if mode == "pad" and h > w:
            nh, nw = 518, round(w * (518 / h) / 14) * 14
        else:
            nw, nh = 518, round(h * (518 / w) / 14) * 14
        t = torch.from_numpy(np.asarray(img.resize((nw, nh), Image.Resampling.BICUBIC), np.float32) / 255)
        t = t.permute(2, 0, 1)
        if mode == "crop" and nh > 518:
            y = (nh - 518) // 2
            t = t[:, y : y + 518]
        if mode == "pad":
            hp, wp = 518 - t.shape[1], 518 - t.shape[2]
            t = torch.nn.functional.pad(t, (wp // 2, wp - wp // 2, hp // 2, hp - hp // 2), value=1.0)
        ims.append(t)
    mh, mw = max(t.shape[1] for t in ims), max(t.shape[2] for t in ims)
    ims = [
        torch.nn.functional.pad(
            t,
            (
                (mw - t.shape[2]) // 2,
                mw - t.shape[2] - (mw - t.shape[2]) // 2,
                (mh - t.shape[1]) // 2,
                mh - t.shape[1] - (mh - t.shape[1]) // 2,
            ),
            value=1.0,
        )
        for t in ims
    ]
    images = torch.stack(ims)
    return (images, torch.ones(len(ims), 1, mh, mw)) if as_tuple else images


def seen(rgb01: np.ndarray) -> np.ndarray:
    """(H, W, 3) in 0-1 → where the model saw the grey object."""
    g = rgb01.mean(axis=-1)
    return (g > SEEN_LO) & (g < SEEN_HI)


class SeeingMapAnything:
    """``infer`` like MapAnything's: per view pts3d (1, H, W, 3) = (u, v, saw the object),
    conf (1, H, W), mask (1, H, W, 1) all valid; records the precision it was asked for."""

    def infer(self, inputs, **kw):
        self.kw = kw
        out = []
        for d in inputs:
            x = d["img"][0].numpy().transpose(1, 2, 0) * DINO_STD + DINO_MEAN
            s = seen(x)
            vv, uu = np.mgrid[0 : s.shape[0], 0 : s.shape[1]]
            p = np.stack([uu, vv, s], -1).astype(np.float32)
            out.append(
                {
                    "pts3d": torch.from_numpy(p[None]),
                    "conf": torch.from_numpy(1 + s[None].astype(np.float32)),
                    "mask": torch.ones(1, *s.shape, 1),
                }
            )
        return out


class SeeingVGGT:
    """VGGT's forward: world_points (1, S, H, W, 3) = (u, v, saw the object); records autocast."""

    def __call__(self, images):
        self.autocast = (torch.is_autocast_enabled("cpu"), torch.get_autocast_dtype("cpu"))
        x = images.numpy().transpose(0, 2, 3, 1)
        S, H, W = x.shape[:3]
        vv, uu = np.mgrid[0:H, 0:W]
        wp = np.stack([np.stack([uu, vv, seen(x[i])], -1) for i in range(S)]).astype(np.float32)
        return {"world_points": torch.from_numpy(wp[None]), "world_points_conf": torch.ones(1, S, H, W) * 2}


def view(w: int, h: int, seed: int) -> View:
    """A grey ellipse off the image centre (so crops and stretches misplace it), on black."""
    rng = np.random.default_rng(seed)
    cx, cy = w * rng.uniform(0.35, 0.45), h * rng.uniform(0.2, 0.35)
    ax, ay = w * 0.25, h * 0.18
    vv, uu = np.mgrid[0:h, 0:w]
    mask = ((uu - cx) / ax) ** 2 + ((vv - cy) / ay) ** 2 <= 1
    img = np.where(mask[..., None], GREY, 0).astype(np.uint8).repeat(3, axis=-1)
    return View(img, mask, None, np.eye(3), np.eye(4))


SETS = {
    "landscape": [(640, 480)] * 3,  # rendered views (4:3)
    "portrait": [(480, 640)] * 3,  # phone photos held upright
    "mixed": [(640, 480), (480, 640), (480, 640), (400, 300), (300, 400)],  # a phone set, both orientations
}


def disagreement(pred) -> float:
    """Share of the pixels where the model saw the object whose background flag disagrees."""
    saw = pred.points[:, 2] > 0.5
    return float(np.sum(saw != ~pred.background) / max(1, saw.sum()))


@pytest.mark.parametrize("scene", SETS)
def test_mapanything_masks_follow_the_loader(scene):
    views = [view(w, h, i) for i, (w, h) in enumerate(SETS[scene])]
    pred = reconstruct.predict_model(
        "mapanything", SeeingMapAnything(), views, "cpu", load_images=fake_mapanything_load_images
    )
    assert disagreement(pred) < ALIGN_TOL


@pytest.mark.parametrize("mode_tuple", [False, True], ids=["tensor", "tuple"])
@pytest.mark.parametrize("scene", SETS)
def test_vggt_masks_follow_the_loader(scene, mode_tuple):
    views = [view(w, h, i) for i, (w, h) in enumerate(SETS[scene])]
    pred = reconstruct.predict_model(
        "vggt",
        SeeingVGGT(),
        views,
        "cpu",
        load_images=lambda paths, mode="crop": fake_vggt_load(paths, mode, mode_tuple),
    )
    assert disagreement(pred) < ALIGN_TOL


@pytest.mark.parametrize("mode", ["crop", "pad"])
def test_vggt_placements_match_the_loader_in_both_modes(mode):
    """The shared geometry gives the fake loader's grid, and padding is background."""
    from stages.reconstruct.loaders import place_mask, vggt_placements

    views = [view(w, h, i) for i, (w, h) in enumerate(SETS["mixed"])]
    with models.masked_image_files(views) as paths:
        images = fake_vggt_load(paths, mode).numpy().transpose(0, 2, 3, 1)
    for v, p, x in zip(views, vggt_placements(models.image_sizes(views), mode), images, strict=False):
        ours = place_mask(v.mask, p)
        assert ours.shape == x.shape[:2]
        s = seen(x)
        assert np.sum(s != ours) / s.sum() < ALIGN_TOL
        white = x.min(axis=-1) > 0.99  # the loader's padding
        assert not ours[white].any()


def test_loader_geometry_change_fails_loudly():
    views = [view(640, 480, 0)]
    with pytest.raises(RuntimeError, match="loader changed"):
        reconstruct.predict_model(
            "vggt", SeeingVGGT(), views, "cpu", load_images=lambda paths, mode="crop": torch.zeros(1, 3, 280, 518)
        )


# ------------------------------------------------------------ precision
def test_precision_fp32_on_cpu_and_the_override():
    assert models.resolve_dtype("auto", "cpu") == "fp32"
    assert models.resolve_dtype("bf16", "cpu") == "bf16"
    views = [view(640, 480, 0)]
    m = SeeingMapAnything()
    reconstruct.predict_model("mapanything", m, views, "cpu", load_images=fake_mapanything_load_images)
    assert m.kw["use_amp"] is False  # upstream's default amp becomes fp16 autocast on CPU
    reconstruct.predict_model("mapanything", m, views, "cpu", load_images=fake_mapanything_load_images, dtype="bf16")
    assert m.kw["use_amp"] is True and m.kw["amp_dtype"] == "bf16"
    g = SeeingVGGT()
    reconstruct.predict_model("vggt", g, views, "cpu", load_images=fake_vggt_load)
    assert g.autocast[0] is False
    reconstruct.predict_model("vggt", g, views, "cpu", load_images=fake_vggt_load, dtype="bf16")
    assert g.autocast == (True, torch.bfloat16)
    with pytest.raises(Exception, match=r"reconstruct\.dtype"):
        reconstruct.ReconstructConfig(dtype="int8")


def test_auto_precision_on_gpus(monkeypatch):
    """auto on CUDA: bf16 where the GPU has it, else fp16 (no GPU here: the capability is faked)."""
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: True)
    assert models.resolve_dtype("auto", "cuda") == "bf16" and models.resolve_dtype("auto", "cuda:1") == "bf16"
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: False)
    assert models.resolve_dtype("auto", "cuda") == "fp16"
    assert models.resolve_dtype("fp32", "cuda") == "fp32"


# ------------------------------------------------------------ offline, revision
class TinyCheckpointModel(torch.nn.Module):
    """A model class with ``from_pretrained`` reading a released-layout folder."""

    def __init__(self):
        super().__init__()
        self.lin = torch.nn.Linear(2, 2)

    @classmethod
    def from_pretrained(cls, path):
        from safetensors.torch import load_file

        m = cls()
        m.load_state_dict(load_file(str(Path(path) / "model.safetensors")))
        return m


def test_revision_is_the_checkpoint_hash(tmp_path):
    from safetensors.torch import save_file

    ck = tmp_path / "ck"
    ck.mkdir()
    (ck / "config.json").write_text("{}")
    save_file(TinyCheckpointModel().state_dict(), str(ck / "model.safetensors"))
    obj, dev = models.load_pretrained("probe", str(ck), "cpu", lambda: TinyCheckpointModel, "pip install probe")
    rev = obj.volsurf_revision
    assert dev == "cpu" and rev.startswith("sha256:") and len(rev) == 7 + models.REVISION_DIGITS
    assert models.checkpoint_revision(ck) == rev
    save_file(TinyCheckpointModel().state_dict(), str(ck / "model.safetensors"))  # new random weights
    assert models.checkpoint_revision(ck) != rev
    snap = tmp_path / "models--x--y" / "snapshots" / ("ab" * 20)
    snap.mkdir(parents=True)
    assert models.checkpoint_revision(snap) == "ab" * 20


OFFLINE_PROBE = """
import socket, sys, time
def refuse(*a, **k):
    raise SystemExit("network touched")
socket.socket.connect = refuse
socket.create_connection = refuse
from stages import features, reconstruct, segment
from stages.base import Unavailable
t = time.perf_counter()
try:
    eval(sys.argv[1])
except Unavailable as exc:
    print("UNAVAILABLE", round(time.perf_counter() - t, 2), exc)
"""
#: Each model stage asked for a hub id that is not in the (empty) hub cache.
OFFLINE_CALLS = {
    "mapanything": ('reconstruct.load_model("mapanything", "facebook/map-anything", "cpu")', "facebook/map-anything"),
    "vggt": ('reconstruct.load_model("vggt", "facebook/VGGT-1B", "cpu")', "facebook/VGGT-1B"),
    "features": (
        'features.load("facebook/dinov3-vits16-pretrain-lvd1689m", "cpu")',
        "facebook/dinov3-vits16-pretrain-lvd1689m",
    ),
    "segment": (
        'segment.load(segment.SegmentConfig(detector="IDEA-Research/grounding-dino-tiny", '
        'sam="facebook/sam2.1-hiera-tiny", device="cpu"))',
        "IDEA-Research/grounding-dino-tiny",
    ),
}


@pytest.mark.parametrize("stage", OFFLINE_CALLS)
def test_hub_id_with_an_empty_cache_fails_at_once_naming_the_fix(stage, tmp_path):
    """An empty hub cache and no network: a clear Unavailable, no connection attempted."""
    pytest.importorskip("transformers")
    call, model = OFFLINE_CALLS[stage]
    env = {
        **os.environ,
        "HF_HOME": str(tmp_path / "hf"),
        "TORCH_HOME": str(tmp_path / "torch"),
        "PYTHONPATH": str(REPO),
        "HF_HUB_OFFLINE": "0",
    }
    t = time.perf_counter()
    out = subprocess.run(
        [sys.executable, "-c", OFFLINE_PROBE, call], env=env, capture_output=True, text=True, timeout=120
    )
    assert "network touched" not in out.stderr + out.stdout
    assert out.stdout.startswith("UNAVAILABLE"), out.stderr[-2000:]
    assert f"hf download {model}" in out.stdout and (".model=" in out.stdout or ".detector=" in out.stdout)
    assert float(out.stdout.split()[1]) < OFFLINE_SECONDS, out.stdout
    assert time.perf_counter() - t < OFFLINE_SECONDS + 60


def test_a_file_is_not_a_checkpoint(tmp_path):
    f = tmp_path / "model.pt"
    f.write_bytes(b"x")
    with pytest.raises(Unavailable, match="checkpoint folder"):
        reconstruct.load_model("vggt", str(f), "cpu")


@pytest.mark.parametrize("backend", ["mapanything", "vggt"])
def test_backends_declare_torchvision(backend):
    b = reconstruct.BACKENDS[backend]
    assert "torchvision" in b.requires and "--no-deps" in b.install and f"volsurf[{backend}]" in b.install
    import tomllib

    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert "torchvision" in extras[backend] and not any(d.startswith("numpy") for d in extras[backend])


def test_preflight_names_what_upstream_pins_downgraded(monkeypatch):
    import importlib.metadata as md

    real = md.version
    fake = {"numpy": "1.26.1", "rerun-sdk": "0.24.1"}
    monkeypatch.setattr(md, "version", lambda d: fake[d] if d in fake else real(d))
    got = models.dependency_conflicts()
    assert len(got) == 2 and "pip install 'numpy>=2'" in got[0] and "volsurf view" in got[1]
    fake.update({"numpy": "2.4.6", "rerun-sdk": "0.41.0"})
    assert models.dependency_conflicts() == []
