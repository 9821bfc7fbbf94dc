"""The artifact I/O module: every format round-trips, writes are atomic (no temporaries left, a
failed write leaves the old file), and the stages write through it."""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import pytest

from stages import artifacts as art

REPO = Path(__file__).resolve().parent.parent


def test_every_format_round_trips(tmp_path):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (6, 8, 3), dtype=np.uint8)
    mask = rng.uniform(size=(6, 8)) > 0.5
    depth = rng.uniform(size=(6, 8)).astype(np.float32) * mask
    v, f = rng.normal(size=(5, 3)), rng.integers(0, 5, (4, 3))
    colors = rng.integers(0, 256, (5, 4), dtype=np.uint8)
    art.write_image(tmp_path / "a/img.png", rgb)
    art.write_mask(tmp_path / "a/mask.png", mask)
    art.write_depth(tmp_path / f"a/depth{art.DEPTH_SUFFIX}", depth)
    art.write_npy(tmp_path / "a/x.npy", depth.astype(np.float16))
    art.write_npz(tmp_path / "a/x.npz", a=v, b=f)
    art.writer(art.write_mesh, v, f, colors)(tmp_path / "a/mesh.npz")
    art.write_json(tmp_path / "a/x.json", {"k": [1, 2]})
    assert np.array_equal(art.read_image(tmp_path / "a/img.png"), rgb)
    assert np.array_equal(art.read_mask(tmp_path / "a/mask.png"), mask)
    d = art.read_depth(tmp_path / f"a/depth{art.DEPTH_SUFFIX}")
    assert d.dtype == np.float32 and np.abs(d - depth).max() <= art.DEPTH_STEP / 2 + 1e-7
    assert np.array_equal(d > 0, depth > 0)
    assert art.read_npy(tmp_path / "a/x.npy").dtype == np.float16
    z = art.read_npz(tmp_path / "a/x.npz")
    assert np.array_equal(z["a"], v) and np.array_equal(z["b"], f)
    mv, mf = art.read_mesh(tmp_path / "a/mesh.npz")
    assert np.array_equal(mv, v) and np.array_equal(mf, f)
    assert np.array_equal(art.read_mesh_colors(tmp_path / "a/mesh.npz"), colors)
    assert art.read_json(tmp_path / "a/x.json") == {"k": [1, 2]}
    src = tmp_path / "src.bin"
    src.write_bytes(b"source")
    art.write_link(tmp_path / "a/kept.bin", src)
    assert (tmp_path / "a/kept.bin").read_bytes() == b"source"
    assert sorted(p.name for p in (tmp_path / "a").iterdir() if p.name.startswith(".")) == []  # no temporaries


def test_a_failed_write_leaves_the_old_file(tmp_path):
    path = tmp_path / "x.npy"
    art.write_npy(path, np.arange(3))

    class Boom:
        def __array__(self, *a, **k):
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        art.write_npz(path, a=Boom())
    assert np.array_equal(art.read_npy(path), np.arange(3))
    assert [p.name for p in tmp_path.iterdir()] == ["x.npy"]


def test_stages_write_artifacts_through_the_module():
    """No stage or export encodes or writes an artifact file by itself. A line that reads a source file
    (a user's photo, a texture's header) or writes a scratch file in a temporary folder says so with
    ``# not an artifact``."""
    pattern = re.compile(r"np\.save|(?<!art)\.write_bytes\(|\.write_text\(|os\.replace|Image\.open|np\.load")
    files = [p for p in sorted((REPO / "stages").rglob("*.py")) if p.name != "artifacts.py"]
    files.append(REPO / "pipeline" / "export" / "table.py")
    hits = [
        f"{p.relative_to(REPO)}:{n}: {line.strip()}"
        for p in files
        for n, line in enumerate(p.read_text().splitlines(), 1)
        if pattern.search(line) and "# not an artifact" not in line
    ]
    assert hits == [], hits


def test_batch_sync_defers_and_makes_every_file_durable(tmp_path, monkeypatch):
    synced = []
    real_fsync = art.os.fsync
    monkeypatch.setattr(art.os, "fsync", lambda fd: (synced.append(os.readlink(f"/proc/self/fd/{fd}")), real_fsync(fd)))
    with art.batch_sync():
        art.write_npy(tmp_path / "a/x.npy", np.arange(3))
        art.write_image(tmp_path / "a/y.png", np.zeros((2, 2, 3), np.uint8))
        assert synced == []  # nothing yet: one pass at the end
    assert sorted(Path(p).name for p in synced) == ["a", "x.npy", "y.png"]  # the files, then their folder
    synced.clear()
    with pytest.raises(RuntimeError), art.batch_sync():
        art.write_npy(tmp_path / "b/x.npy", np.arange(3))
        raise RuntimeError("the task failed")
    assert synced == []  # a failed task's files are discarded, not synced
    art.write_npy(tmp_path / "c.npy", np.arange(3))  # outside a batch: fsynced at once
    assert synced and synced[0].endswith("c.npy")


def test_png_writer_round_trips_through_pil():
    # our own scanline writer (no filter for RGB, "up" for depth: uint8 wrap-around) must read
    # back bit-exact in any PNG reader; masks are 1-bit
    import io

    from PIL import Image

    rng = np.random.default_rng(4)
    rgb = rng.integers(0, 256, (31, 45, 3), dtype=np.uint8)
    grey = rng.integers(0, 256, (31, 45), dtype=np.uint8)
    mask = rng.random((31, 45)) > 0.5
    assert np.array_equal(np.asarray(Image.open(io.BytesIO(art.encode_png(rgb)))), rgb)
    assert np.array_equal(np.asarray(Image.open(io.BytesIO(art.encode_png(grey)))), grey)
    im = Image.open(io.BytesIO(art.encode_mask(mask)))
    assert im.mode == "1" and np.array_equal(np.asarray(im), mask)
    depth = np.where(mask, rng.uniform(2.0, 4.0, mask.shape), 0.0).astype(np.float32)
    data, _offset, step = art.encode_depth(depth)
    back = art.read_depth_bytes(data)
    assert np.array_equal(back > 0, mask) and np.abs(back - depth).max() <= step / 2 + 1e-6
