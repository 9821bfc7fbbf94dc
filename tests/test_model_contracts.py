"""Opt-in contract tests against the real upstream code (not on the package index).

They skip, saying why, unless the upstream packages import: install them
(``docs/models.md``) or put source checkouts on ``VOLSURF_UPSTREAM``
(``os.pathsep``-separated: map-anything, UniCeption, vggt). Both loaders' geometry
is compared with volsurf's copy (``stages/reconstruct/loaders.py``); a tiny random
MapAnything built from the real classes is loaded offline (empty torch hub cache,
sockets refused) and run on CPU through the adapter. On a GPU box with the released
weights, ``VOLSURF_MAPANYTHING_CHECKPOINT`` / ``VOLSURF_VGGT_CHECKPOINT`` (folders)
run them on 40 views each and print the throughput.
"""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path

import numpy as np
import pytest
from test_model_loaders import ALIGN_TOL, SETS, view
from upstream_models import add_upstream_paths, save_tiny_mapanything

from stages import reconstruct
from stages.reconstruct import loaders, models

torch = pytest.importorskip("torch")
add_upstream_paths()

#: Views in the real-checkpoint runs (the paper's N_img).
REAL_VIEWS = 40


def _import_or_skip(module: str, what: str):
    try:
        return __import__(module, fromlist=["_"])
    except ImportError as exc:
        pytest.skip(
            f"{what} is not importable ({exc}): install it (docs/models.md) or set VOLSURF_UPSTREAM "
            "to its source checkout"
        )


def _vggt_load_fn():
    """vggt's own loader, else the copy map-anything vendors (same algorithm, older signature)."""
    try:
        from vggt.utils.load_fn import load_and_preprocess_images

        return load_and_preprocess_images, "vggt"
    except ImportError:
        mod = _import_or_skip("mapanything.models.external.vggt.utils.load_fn", "vggt (or map-anything's copy)")
        return mod.load_and_preprocess_images, "mapanything.models.external.vggt"


def _views(scene):
    return [view(w, h, i) for i, (w, h) in enumerate(SETS[scene])]


def test_mapanything_size_table_is_upstreams():
    image = _import_or_skip("mapanything.utils.image", "mapanything")
    assert image.RESOLUTION_MAPPINGS[518] == loaders.MAPANYTHING_SIZES_518


@pytest.mark.parametrize("scene", SETS)
def test_mapanything_geometry_is_upstreams(scene):
    image = _import_or_skip("mapanything.utils.image", "mapanything")
    from mapanything.utils.cropping import crop_resize_if_necessary
    from PIL import Image

    views = _views(scene)
    placements = loaders.mapanything_placements(models.image_sizes(views))
    with models.masked_image_files(views) as paths:
        loaded = image.load_images(paths)
    loaders.check_grid("mapanything", tuple(loaded[0]["img"].shape[-2:]), placements)
    tw, th = placements[0].out
    for v, p in zip(views, placements, strict=False):
        # upstream's own path for per-pixel quantities: nearest resize then the same crop
        _, (theirs,) = crop_resize_if_necessary(
            Image.fromarray(v.image), resolution=(tw, th), additional_quantities=[v.mask.astype(np.uint8)]
        )
        ours = loaders.place_mask(v.mask, p)
        assert theirs.shape == ours.shape
        assert np.sum(ours != (theirs > 0)) / max(1, ours.sum()) < ALIGN_TOL


@pytest.mark.parametrize("mode", loaders.VGGT_MODES)
@pytest.mark.parametrize("scene", SETS)
def test_vggt_geometry_is_upstreams(scene, mode):
    load, _ = _vggt_load_fn()
    views = _views(scene)
    placements = loaders.vggt_placements(models.image_sizes(views), mode)
    with models.masked_image_files(views) as paths:
        images = load(paths, mode=mode)
    images = images[0] if isinstance(images, tuple) else images
    loaders.check_grid("vggt", tuple(images.shape[-2:]), placements)
    x = images.numpy().transpose(0, 2, 3, 1)
    for v, p, xi in zip(views, placements, x, strict=False):
        ours = loaders.place_mask(v.mask, p)
        grey = (xi.mean(-1) > 0.25) & (xi.mean(-1) < 0.75)  # the grey object as the loader resampled it
        assert np.sum(ours != grey) / max(1, grey.sum()) < ALIGN_TOL
        assert not ours[xi.min(-1) > 0.99].any()  # the loader's white padding is background


@pytest.fixture(scope="module")
def tiny_mapanything(tmp_path_factory):
    _import_or_skip("mapanything.models", "mapanything")
    return save_tiny_mapanything(tmp_path_factory.mktemp("tiny-mapanything"))


def test_tiny_mapanything_offline_on_cpu(tiny_mapanything, tmp_path, monkeypatch):
    """The released layout loads with an empty torch hub cache and no network, runs
    in fp32 on CPU (upstream's default amp would be fp16 autocast there), and the
    background flags are our masks on the loader's grid."""
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "empty-torch-home"))
    torch.hub.set_dir(str(tmp_path / "empty-torch-home" / "hub"))

    def refuse(*a, **k):
        raise AssertionError("network touched while loading offline")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    models._LOADED.clear()
    cfg = reconstruct.ReconstructConfig(backend="mapanything", model=str(tiny_mapanything), device="cpu")
    views = _views("mixed")[:2]
    pred = reconstruct.BACKENDS["mapanything"].predict(views, cfg, np.random.default_rng(0))
    assert pred.dtype == "fp32"
    assert pred.model_revision == models.checkpoint_revision(tiny_mapanything)
    placements = loaders.mapanything_placements(models.image_sizes(views))
    want = np.concatenate([~loaders.place_mask(v.mask, p).reshape(-1) for v, p in zip(views, placements, strict=False)])
    assert np.array_equal(pred.background, want)
    assert np.isfinite(pred.points[pred.valid]).all() and len(pred.points) == len(want)
    assert not list(Path(tmp_path / "empty-torch-home").rglob("*.pth"))  # no encoder weights fetched


def _real(backend: str, env: str):
    path = os.environ.get(env)
    if not path:
        pytest.skip(f"{env} is not set: point it at the released {backend} checkpoint folder (GPU box)")
    _import_or_skip(backend if backend == "vggt" else "mapanything", backend)
    models._LOADED.clear()
    cfg = reconstruct.ReconstructConfig(backend=backend, model=path)
    views = [view(640, 480, i) for i in range(REAL_VIEWS)]
    b = reconstruct.BACKENDS[backend]
    b.predict(views[:2], cfg, np.random.default_rng(0))  # load and warm up
    if torch.cuda.is_available():
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    t = time.perf_counter()
    pred = b.predict(views, cfg, np.random.default_rng(0))
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    dt = time.perf_counter() - t
    peak = torch.cuda.max_memory_allocated() / 2**30 if torch.cuda.is_available() else float("nan")
    print(
        f"\n{backend}: {REAL_VIEWS} views in {dt:.2f} s ({REAL_VIEWS / dt:.1f} views/s), dtype {pred.dtype}, "
        f"peak {peak:.1f} GiB, revision {pred.model_revision}"
    )
    assert pred.model_revision and np.isfinite(pred.points[pred.valid]).all()
    return pred


def test_real_mapanything_checkpoint():
    _real("mapanything", "VOLSURF_MAPANYTHING_CHECKPOINT")


def test_real_vggt_checkpoint():
    _real("vggt", "VOLSURF_VGGT_CHECKPOINT")
