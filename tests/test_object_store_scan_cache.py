"""A bucket source's scan cache (``source_scan.parquet``, :mod:`stages.sources.bucket_cache`), against the
local S3 server: a rerun over an unchanged prefix downloads nothing, a changed object is hashed again.

Every download of a source object (the scan's, to hash it; the worker's, to ingest it) goes through
:func:`stages.sources.bucket.download`, which a spy records.
"""

from __future__ import annotations

import pyarrow.parquet as pq
import pytest
from test_hostile import obj
from test_object_store_sources import _png
from typer.testing import CliRunner

from manifests import remote
from pipeline.cli import app
from stages.sources import bucket as sb
from stages.sources.bucket_cache import SCAN_CACHE_FILE, ScanCache
from stages.sources.census import Census

cli = CliRunner()


def _tree() -> dict[str, bytes]:
    return {
        "plain.obj": obj(tag="plain").encode(),
        "textured/box.obj": obj("mtllib box.mtl", tag="textured").encode(),
        "textured/box.mtl": b"newmtl m\nKd 1 1 1\nmap_Kd tex.png\n",
        "textured/tex.png": _png((200, 30, 30)),
        "later/box.obj": obj("mtllib later.mtl", tag="names an MTL not there yet").encode(),
        "plate/images/0.png": _png((10, 200, 10)),
        "plate/masks/0.png": _png((255, 255, 255)),
        "plate/prompt.txt": b"a box\n",
    }


@pytest.fixture
def downloads(monkeypatch) -> list[str]:
    """The source keys every download of this test asks for (relative to the source prefix)."""
    asked = []
    real = sb.download

    def spy(fs, key, dest):
        asked.append(key.split("/src/", 1)[1])
        return real(fs, key, dest)

    monkeypatch.setattr(sb, "download", spy)
    return asked


def _ingest(url: str, out) -> None:
    res = cli.invoke(app, ["ingest", "--domain", "generic", "--source", url, "--out", str(out), "--workers", "0"])
    assert res.exit_code == 0, res.output


def _items(url: str, cache: ScanCache | None = None) -> dict[str, tuple]:
    """{source path: (asset id, spec, columns)} of a scan of ``url``."""
    return {
        i.columns["source_path"]: (i.asset_id, i.spec, i.columns) for i in sb.scan_bucket(url, Census(), cache=cache)
    }


def test_a_rerun_lists_only_and_a_changed_object_is_hashed_again(bucket, tmp_path, downloads):
    fs, base = remote.filesystem("s3"), f"{bucket[5:]}/src"
    for rel, data in _tree().items():
        fs.pipe_file(f"{base}/{rel}", data)
    url, out = f"{bucket}/src", tmp_path / "out"
    _ingest(url, out)
    first = sorted(set(downloads))
    assert first == sorted(_tree()), first  # each object hashed (and ingested) once, nothing else asked for
    cache_file = out / "generic" / SCAN_CACHE_FILE
    entries = pq.read_table(cache_file).to_pylist()
    assert {(e["kind"], e["key"]) for e in entries} == {
        ("mesh", "plain.obj"),
        ("mesh", "textured/box.obj"),
        ("mesh", "later/box.obj"),
        ("scene", "plate/"),
    }
    listed = sb.listing(remote.ObjectPath(url))
    for e in entries:
        if e["kind"] == "mesh":
            assert [e["size"], e["etag"], e["version_id"]] == sb.object_identity(listed[e["key"]])

    downloads.clear()
    _ingest(url, out)  # nothing changed: the listing, then every item from the cache, every asset done
    assert downloads == []
    fresh = _items(url)
    cached = ScanCache.read(cache_file, url)
    assert _items(url, cached) == fresh and cached.hits == 4 and cached.misses == 0
    assert set(downloads) == set(_tree())  # the fresh scan (no cache) downloaded every object
    before = {p: v[0] for p, v in fresh.items()}

    fs.pipe_file(f"{base}/textured/tex.png", _png((1, 2, 3)))  # a sidecar replaced: a new ETag
    fs.pipe_file(f"{base}/later/later.mtl", b"newmtl m\nKd 0 0 1\n")  # the name that was missing, there now
    fs.pipe_file(f"{base}/plate/images/1.png", _png((9, 9, 9)))  # a scene's new photo
    downloads.clear()
    _ingest(url, out)
    redone = {"textured/box.obj", "textured/box.mtl", "textured/tex.png", "later/box.obj", "later/later.mtl"}
    redone |= {"plate/images/0.png", "plate/images/1.png", "plate/masks/0.png", "plate/prompt.txt"}
    assert set(downloads) == redone, sorted(downloads)  # plain.obj is neither hashed nor ingested again
    now = ScanCache.read(cache_file, url)
    after = {p: v[0] for p, v in _items(url, now).items()}
    assert now.hits == 4 and after == {p: v[0] for p, v in _items(url).items()}
    assert after["plain.obj"] == before["plain.obj"]
    for path in ("textured/box.obj", "later/box.obj", "plate"):
        assert after[path] != before[path], path


def test_a_cache_of_another_source_or_version_is_not_used(bucket, tmp_path):
    fs, base = remote.filesystem("s3"), f"{bucket[5:]}/src"
    fs.pipe_file(f"{base}/plain.obj", obj(tag="plain").encode())
    cache = ScanCache(f"{bucket}/src")
    _items(f"{bucket}/src", cache)
    path = tmp_path / SCAN_CACHE_FILE
    path.write_bytes(cache.to_bytes())
    assert ScanCache.read(path, f"{bucket}/src").old and not ScanCache.read(path, f"{bucket}/other").old
    path.write_bytes(b"not parquet")
    assert not ScanCache.read(path, f"{bucket}/src").old
    assert not ScanCache.read(tmp_path / "missing.parquet", f"{bucket}/src").old
