"""``--source s3://bucket/prefix`` and model folders on a bucket, against a real S3 server on localhost.

The server is moto's standalone S3 server (:mod:`object_store`). Each test builds one source tree
twice: in a local folder, and uploaded object by object to a prefix on the bucket, with the same
decoys outside it (``outside/`` locally, other keys of the bucket and another bucket remotely), and
compares what volsurf makes of the two.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pyarrow.dataset as pads
import pytest
from helpers import RUN_COLUMNS, save_tiny_dinov3
from test_hostile import obj
from typer.testing import CliRunner

from manifests import remote, store
from pipeline.cli import app
from stages.sources import bucket as sb
from stages.sources.census import Census

HERE = Path(__file__).resolve().parent
SHARED = HERE.parent.parent / "shared" / "meshes" / "generic"
#: Small third-party meshes from ../shared, used when it is there (a box OBJ and an STL).
SHARED_MESHES = ("ods_cube_no_bottom.obj", "tri_7_8ths_cube.stl")
#: The bytes no file of a dataset may hold: the decoys outside the source.
SECRET = b"newmtl m\nKd 1 0 0\n# not for datasets\n"
BUFFER = bytes(range(256)) * 4
cli = CliRunner()


def _gltf_with_buffers() -> dict[str, bytes]:
    """A box as a .gltf with its buffers in separate .bin files (trimesh's exporter)."""
    import trimesh

    files = trimesh.creation.box(extents=(1.0, 2.0, 3.0)).export(file_type="gltf")
    return {f"box/{k}": v for k, v in files.items()}


def _png(color) -> bytes:
    from io import BytesIO

    from PIL import Image

    out = BytesIO()
    Image.new("RGB", (16, 16), color).save(out, format="PNG")
    return out.getvalue()


def _tree(other_bucket: str) -> dict[str, bytes]:
    """The source's files by relative name: real meshes, sidecars, ignored files and hostile ones."""
    from io import BytesIO

    from PIL import Image

    tex = BytesIO()
    Image.new("RGB", (16, 16), (200, 30, 30)).save(tex, format="PNG")
    good = {"asset": {"version": "2.0"}, "scenes": [{"nodes": []}], "nodes": []}
    files = {
        "textured/box.obj": obj("mtllib box.mtl", tag="textured").encode(),
        "textured/box.mtl": b"newmtl m\nKd 1 1 1\nmap_Kd tex.png\n",
        "textured/tex.png": tex.getvalue(),
        "plain.obj": obj(tag="plain").encode(),
        "copy/plain.obj": obj(tag="plain").encode(),  # a duplicate
        **_gltf_with_buffers(),
        # a photo scene: photos, a mask, a prompt and its ground-truth mesh with a material beside it
        "plate/images/0.png": tex.getvalue(),
        "plate/images/1.png": _png((10, 200, 10)),
        "plate/masks/0.png": _png((255, 255, 255)),
        "plate/prompt.txt": b"a box\n",
        "plate/mesh.obj": obj("mtllib ../textured/box.mtl", tag="ground truth").encode(),
        "README.md": b"a readme: ignored by design\n",
        "thumb.png": tex.getvalue()[:-1] + b"\0",  # an image no mesh names
        "notes.xyz": b"a format nothing reads\n",
        # hostile: names that leave the prefix
        "evil/up.obj": obj("mtllib ../../secret.mtl", tag="mtllib up").encode(),
        "evil/abs.obj": obj("mtllib /secret.mtl", tag="mtllib absolute").encode(),
        "evil/other.obj": obj(f"mtllib {other_bucket}/secret.mtl", tag="another bucket").encode(),
        "evil/uri_up.gltf": json.dumps({**good, "buffers": [{"uri": "../../x.bin", "byteLength": 1024}]}).encode(),
        "evil/uri_url.gltf": json.dumps(
            {**good, "buffers": [{"uri": f"{other_bucket}/x.bin", "byteLength": 1024}]}
        ).encode(),
    }
    for name in SHARED_MESHES if SHARED.is_dir() else ():
        files[f"shared/{name}"] = (SHARED / name).read_bytes()
    return files


def _world(tmp_path: Path, bucket: str) -> tuple[Path, str, str]:
    """(local source folder, bucket source URL, the other bucket's URL), both trees with their decoys."""
    fs = remote.filesystem("s3")
    other = f"{bucket}-other"
    fs.mkdir(other[len("s3://") :])
    local = tmp_path / "world" / "src"
    files = _tree(other)
    for rel, data in files.items():
        (local / rel).parent.mkdir(parents=True, exist_ok=True)
        (local / rel).write_bytes(data)
        fs.pipe_file(f"{bucket[5:]}/src/{rel}", data)
    (tmp_path / "world" / "secret.mtl").write_bytes(SECRET)  # the decoys ../../ leads to, locally
    (tmp_path / "world" / "x.bin").write_bytes(BUFFER)
    for key in (f"{bucket[5:]}/secret.mtl", f"{bucket[5:]}/x.bin", f"{other[5:]}/secret.mtl", f"{other[5:]}/x.bin"):
        fs.pipe_file(key, SECRET if key.endswith(".mtl") else BUFFER)
    return local, f"{bucket}/src", other


def _rows(out: Path) -> list[dict]:
    files = sorted(str(p) for p in (out / "generic" / "manifests" / "ingest").glob("part-*.parquet"))
    return pads.dataset(files, format="parquet").to_table().to_pylist()


def _ingest(source: str, out: Path, workers: str = "1"):
    res = cli.invoke(
        app,
        ["run", "--to", "ingest", "--domain", "generic", "--source", source, "--out", str(out), "--workers", workers],
    )
    assert res.exit_code == 0, res.output
    return {r["source_path"]: r for r in _rows(out)}


def _hashes(out: Path) -> set[str]:
    """The sha256 of every file and every pack member under ``out``."""
    found = set()
    for p in out.rglob("*"):
        if p.is_file():
            found.add(hashlib.sha256(p.read_bytes()).hexdigest())
            if p.suffix == store.PACK_SUFFIX and p.parent.parent.name == store.ARTIFACTS_DIR:
                found |= {
                    hashlib.sha256(store.read_bytes(p.with_suffix("") / n)).hexdigest()
                    for n in store.names(p.with_suffix(""))
                }
    return found


def test_a_bucket_source_ingests_like_the_same_local_folder(bucket, tmp_path):
    """`run --to ingest` on s3://…/src gives the local folder's rows, warnings and census, the hostile
    files the local rows and reasons, and no byte of a decoy anywhere in the dataset."""
    local, url, _ = _world(tmp_path, bucket)
    a, b = _ingest(str(local), tmp_path / "local"), _ingest(url, tmp_path / "remote")
    assert sorted(a) == sorted(b)
    for path in a:
        x = {k: v for k, v in a[path].items() if k not in RUN_COLUMNS}
        y = {k: v for k, v in b[path].items() if k not in RUN_COLUMNS}
        assert x == y, (path, {k: (x[k], y.get(k)) for k in x if x[k] != y.get(k)})
        assert a[path]["warnings"] == b[path]["warnings"], path  # run columns, but these name the same refusals
    ok = {p for p, r in b.items() if r["status"] == "ok"}
    assert {"textured/box.obj", "copy/plain.obj", "box/model.gltf", "plate"} <= ok and "plain.obj" not in b
    assert b["plate"]["photos"] == 2 and b["plate"]["has_texture"]  # the mesh's MTL and texture, from beside
    assert b["copy/plain.obj"]["duplicate_paths"] == ["plain.obj"] and b["textured/box.obj"]["has_texture"]
    for path in ("evil/up.obj", "evil/abs.obj", "evil/other.obj"):  # the material dropped, the box read
        assert b[path]["status"] == "ok" and not b[path]["has_texture"], b[path]
    assert any("outside the source root, not read" in w for w in b["evil/up.obj"]["warnings"])
    assert any("outside the source root, not read" in w for w in b["evil/abs.obj"]["warnings"])
    assert any("not found" in w for w in b["evil/other.obj"]["warnings"])  # a name inside the prefix: no such key
    for path in ("evil/uri_up.gltf", "evil/uri_url.gltf"):  # a buffer it cannot have: the local failure
        assert b[path]["status"] == "failed" and b[path]["reason"] == a[path]["reason"], b[path]
    assert any("outside the source root" in w for w in b["evil/uri_up.gltf"]["warnings"])
    assert (b["notes.xyz"]["status"], b["notes.xyz"]["reason"]) == ("rejected", "unsupported_format")

    census = [json.loads((tmp_path / o / "generic" / "census.json").read_text()) for o in ("local", "remote")]
    assert census[0].pop("source") == str(local) and census[1].pop("source") == url
    assert census[0] == census[1]
    assert census[1]["counts"]["ignored:docs"] == 1 and census[1]["counts"]["sidecar"] == 4  # mtl, png, 2 .bin
    assert census[1]["counts"]["photo_scene"] == 5
    decoys = {hashlib.sha256(d).hexdigest() for d in (SECRET, BUFFER)}
    assert not decoys & _hashes(tmp_path / "remote"), "a decoy outside the prefix reached the dataset"

    from pipeline.config import load_domain
    from pipeline.registry import STAGES
    from pipeline.runner import Runner, RunOptions

    again = Runner(load_domain("generic", STAGES, (), source=url), tmp_path / "remote", options=RunOptions(quiet=True))
    again.run(["ingest"])  # the same listing, the same ids: every asset is done but the failed (retried)
    failed = [r for r in b.values() if r["status"] == "failed"]
    assert again.results["ingest"].skipped == len(b) - len(failed) and again.results["ingest"].counts == {
        "failed": len(failed)
    }


@pytest.fixture
def downloads(monkeypatch) -> list[str]:
    """The keys every bucket download of this test asks for, in order (a spy on ``bucket.download``)."""
    asked = []
    real = sb.download

    def spy(fs, key, dest):
        asked.append(key)
        return real(fs, key, dest)

    monkeypatch.setattr(sb, "download", spy)
    return asked


def test_nothing_outside_the_prefix_is_ever_asked_for(bucket, tmp_path, downloads):
    """Every object the scan and the worker download lies under the source prefix; the decoys (beside
    the prefix, in another bucket) are never requested."""
    _, url, _ = _world(tmp_path, bucket)
    asked = downloads
    items = sb.scan_bucket(url, Census())
    with store.task_scratch():
        for item in items:
            if item.spec.get("scanned"):
                root, spec = sb.local_copy(item.spec)
                assert root.is_relative_to(store.scratch()) and spec["root"] == str(root)
                assert sorted(spec["scanned"]) == sorted(item.spec["scanned"])
    prefix = remote.ObjectPath(url).path + "/"
    assert asked and all(k.startswith(prefix) for k in asked), [k for k in asked if not k.startswith(prefix)]
    assert not [k for k in asked if "secret" in k or k.endswith("x.bin")]


def _worker(item, tmp: Path):
    """The ingest stage on ``item`` as a worker runs it (test_hostile's helper)."""
    from test_hostile import ingest_in_worker

    return ingest_in_worker(item, tmp)


def test_an_object_replaced_after_the_scan_is_source_changed(bucket, tmp_path):
    """A mesh rewritten, a texture replaced, a sidecar deleted or a photo scene's prompt rewritten between
    the scan and the worker's
    download fails that asset with ``source_changed`` (its ETag, size or presence differ from the scan's),
    as a local file edited after the scan does; an untouched object still ingests."""
    _, url, _ = _world(tmp_path, bucket)
    items = {i.columns["source_path"]: i for i in sb.scan_bucket(url, Census())}
    fs, base = remote.filesystem("s3"), remote.ObjectPath(url).path
    fs.pipe_file(f"{base}/copy/plain.obj", obj(tag="plain, edited").encode())  # same key, new bytes
    from io import BytesIO

    from PIL import Image

    tex = BytesIO()
    Image.new("RGB", (16, 16), (1, 2, 3)).save(tex, format="PNG")
    fs.pipe_file(f"{base}/textured/tex.png", tex.getvalue())  # a sidecar replaced
    fs.rm_file(f"{base}/box/gltf_buffer_1.bin")  # a sidecar gone
    fs.pipe_file(f"{base}/plate/prompt.txt", b"a pear\n")  # a photo scene's prompt rewritten
    for path in ("copy/plain.obj", "textured/box.obj", "box/model.gltf", "plate"):
        outcome, out = _worker(items[path], tmp_path)
        assert (outcome.status, outcome.reason) == ("failed", "source_changed"), (path, outcome)
        assert not out.exists() or not any(p.is_file() for p in out.rglob("*")), path
    assert "was replaced or edited" in _worker(items["copy/plain.obj"], tmp_path)[0].error
    assert "no longer on the bucket" in _worker(items["box/model.gltf"], tmp_path)[0].error
    outcome, _ = _worker(items["evil/up.obj"], tmp_path)
    assert outcome.status == "ok", outcome


def test_unsafe_keys_are_rows_and_outputs_are_not_sources(bucket, tmp_path):
    """Keys no folder can hold (``a//b``, ``..``) each get a row with a reason, never a silent skip or a
    download outside the scratch folder; an output prefix inside the source is counted, never read."""
    fs, base = remote.filesystem("s3"), f"{bucket[5:]}/src"
    fs.pipe_file(f"{base}/ok.obj", obj(tag="ok").encode())
    fs.pipe_file(f"{base}/a//b.obj", obj(tag="empty part").encode())
    fs.pipe_file(f"{base}/a/../../up.obj", obj(tag="dot dot").encode())
    fs.pipe_file(f"{base}/out/generic/artifacts/ingest/x.obj", obj(tag="an output").encode())
    census = Census()
    out = remote.ObjectPath(f"{bucket}/src/out")  # --out inside the source: never listed as source
    items = {i.columns["source_path"]: i for i in sb.scan_bucket(f"{bucket}/src", census, (out / "generic", out))}
    assert set(items) == {"ok.obj", "a//b.obj", "a/../../up.obj"}
    for path in ("a//b.obj", "a/../../up.obj"):
        assert items[path].spec["refused_reason"] == "unsafe_key", items[path].spec
    assert census.counts["refused"] == 2 and census.counts["read"] == 1
    assert census.counts["skipped:output_folder"] == 1 and census.examples["skipped:output_folder"] == ["out"]
    outcome, _ = _worker(items["a/../../up.obj"], tmp_path)
    assert (outcome.status, outcome.reason) == ("rejected", "unsafe_key")


def test_source_url_errors_name_the_fix(bucket, tmp_path):
    def said(source):
        res = cli.invoke(app, ["ingest", "--domain", "generic", "--source", source, "--out", str(tmp_path / "o")])
        return res.exit_code, " ".join(res.output.replace("│", " ").split())

    code, text = said(f"{bucket}/nothing-here")
    assert code == 2 and "holds no object" in text and "nothing-here" in text
    code, text = said("ftp://host/x")
    assert code == 2 and "ftp:// is not a supported source" in text
    code, text = said("s3://bkt/../x")
    assert code == 2 and "no empty, . or .. parts" in text
    try:
        import gcsfs  # noqa: F401
    except ImportError:
        code, text = said("gs://b/x")
        assert code == 2 and "--source gs://... needs gcsfs: pip install gcsfs" in text


def test_file_url_sources_are_local_folders(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    (src / "plain.obj").write_text(obj(tag="file url"))
    a = _ingest(f"file://{src}", tmp_path / "a", workers="0")
    b = _ingest(str(src), tmp_path / "b", workers="0")
    assert a["plain.obj"]["status"] == "ok" and a["plain.obj"]["asset_id"] == b["plain.obj"]["asset_id"]


# ---------------------------------------------------------------- model folders
@pytest.fixture
def tiny_dinov3_on_the_bucket(bucket, tmp_path):
    """A tiny DINOv3 saved with save_pretrained (as test_reconstruct builds it), locally and on the bucket."""
    local = save_tiny_dinov3(tmp_path / "dino")
    url = f"{bucket}/models/dino"
    for p in local.iterdir():
        remote.upload(p, remote.ObjectPath(url) / p.name)
    return local, url


def test_a_model_folder_on_a_bucket_is_downloaded_once_and_loads_as_the_local_one(
    tiny_dinov3_on_the_bucket, tmp_path, monkeypatch, downloads
):
    import torch

    from stages import checkpoints, features

    local, url = tiny_dinov3_on_the_bucket
    monkeypatch.setenv(checkpoints.MODEL_CACHE_ENV, str(tmp_path / "cache"))
    asked = downloads
    m_local, _ = features.load(str(local), "cpu")
    m_remote, _ = features.load(url, "cpu")
    assert m_remote.volsurf_revision == m_local.volsurf_revision == checkpoints.checkpoint_revision(local)
    x = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        assert torch.equal(m_local(pixel_values=x).last_hidden_state, m_remote(pixel_values=x).last_hidden_state)
    n = len(asked)
    assert n == len(list(local.iterdir())) and all(k.startswith(remote.ObjectPath(url).path + "/") for k in asked)
    path = checkpoints.offline_checkpoint(url, "features.model")
    assert path.is_relative_to(tmp_path / "cache") and len(asked) == n  # this process: no listing, no download
    checkpoints._downloaded.clear()  # another worker process on the host: lists, finds the copy
    assert checkpoints.offline_checkpoint(url, "features.model") == path and len(asked) == n
    assert not [p for p in (tmp_path / "cache").iterdir() if p.name.startswith(".tmp-")]

    config = remote.ObjectPath(url) / "config.json"  # the model changed on the bucket: a new copy
    config.write_text(json.dumps({**json.loads(config.read_text()), "note": "changed"}))
    checkpoints._downloaded.clear()
    changed = checkpoints.offline_checkpoint(url, "features.model")
    assert changed != path and len(asked) == 2 * n and b"changed" in (changed / "config.json").read_bytes()
    shutil.rmtree(tmp_path / "cache")


def test_a_model_url_that_holds_nothing_is_unavailable(bucket):
    from stages.base import Unavailable
    from stages.checkpoints import offline_checkpoint

    with pytest.raises(Unavailable, match=r"features\.model=.*holds no object"):
        offline_checkpoint(f"{bucket}/models/none", "features.model")


def test_an_object_replaced_while_the_worker_downloads_it_is_source_changed(bucket, tmp_path, monkeypatch):
    """The worker reads an object in 1 MiB ranges, each pinned to the ETag it opened (If-Match): the
    object rewritten after the first range fails the asset, never a copy mixing two versions."""
    fs, base = remote.filesystem("s3"), f"{bucket[5:]}/src"
    big = obj(tag="big").encode() + b"# padding\n" * (3 * remote.READ_BLOCK // 10)
    fs.pipe_file(f"{base}/big.obj", big)
    (item,) = sb.scan_bucket(f"{bucket}/src", Census())
    real = shutil.copyfileobj

    def rewritten_after_one_block(src, dst, length=0):
        dst.write(src.read(remote.READ_BLOCK))
        fs.pipe_file(f"{base}/big.obj", big.replace(b"# big", b"# new"))
        real(src, dst, length)

    monkeypatch.setattr(sb.shutil, "copyfileobj", rewritten_after_one_block)
    outcome, _ = _worker(item, tmp_path)
    assert (outcome.status, outcome.reason) == ("failed", "source_changed"), outcome
    assert "edited while being read" in outcome.error
