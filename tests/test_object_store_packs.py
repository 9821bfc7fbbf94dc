"""Packs on a bucket: unique names, what compaction deletes and when, abandoned multipart uploads, and the
requests a read-only command makes (docs/storage.md, "The guarantees on a bucket").

Against moto's S3 server on localhost (:mod:`object_store`), through s3fs.
"""

from __future__ import annotations

import time

from object_store import PRIMITIVES, objects
from object_store import sets as _sets
from typer.testing import CliRunner

from manifests import io as mio
from manifests import packs, remote, store
from pipeline.cli import app
from pipeline.config import load_domain
from pipeline.dataset import Dataset
from pipeline.registry import STAGES
from pipeline.runner import Runner, RunOptions

cli = CliRunner()
#: Ingest only: 3 primitives in packs (a few seconds a run).
INGEST = PRIMITIVES[:2]


def _ingest(out: str, *extra: str) -> None:
    res = cli.invoke(app, ["ingest", "--domain", "primitives", "--out", out, "--workers", "0", *_sets(INGEST), *extra])
    assert res.exit_code == 0, res.output


def _state(saved: tuple | None = None) -> tuple:
    """This process's listings and bindings of packs (:mod:`manifests.packs`), put back to ``saved`` when
    given: a reader's view kept across a writer's run in this process, as if they were two processes."""
    now = ({k: dict(v) for k, v in packs._listed.items()}, {k: dict(v) for k, v in packs._bound.items()})
    if saved is not None:
        _forget()
        packs._listed.update(saved[0])
        packs._bound.update(saved[1])
    return now


def _forget() -> None:
    """This process's open packs, listings and bindings dropped: the next read goes to the bucket."""
    with store._cache_lock:
        store._cache.clear()
    packs._listed.clear()
    packs._bound.clear()


def _packs(url: str) -> list[str]:
    return [n for n in objects(url) if n.startswith("primitives/artifacts/")]


def test_a_force_rerun_leaves_the_old_pack_to_a_reader_that_listed_before(bucket):
    """A reader that read the rows before a ``--force`` rerun reads the packs those rows name after it (no
    object is written twice); a reader that reads the rows after gets the new packs."""
    _ingest(bucket)
    before = _packs(bucket)
    assert len(before) == 3 and all(n.count(packs.SEP) == 2 for n in before)
    ds = Dataset(load_domain("primitives", STAGES, INGEST), bucket)
    rows = ds.current_rows("ingest")  # the reader lists here
    asset = sorted(rows)[0]
    mesh = ds.asset_dir("ingest", asset) / "mesh.npz"
    first = store.read_bytes(mesh)
    old_pack = store.locate(mesh)[0]

    reader = _state()
    _ingest(bucket, "--force")  # a writer; then this process is the reader again, with what it had listed
    _state(reader)
    after = _packs(bucket)
    assert set(before) < set(after) and len(after) == 6  # the old packs stay, new ones beside them
    with store._cache_lock:
        store._cache.clear()  # the reader opens the pack again, through what it listed
    assert store.locate(mesh)[0] == old_pack and store.read_bytes(mesh) == first

    fresh = Dataset(load_domain("primitives", STAGES, INGEST), bucket)
    rows2 = fresh.current_rows("ingest")
    new_pack = store.locate(mesh)[0]
    assert new_pack != old_pack and new_pack.name.startswith(f"{asset}{packs.SEP}{rows2[asset]['key'][:16]}")
    assert rows2[asset]["run_id"] in new_pack.name and rows2[asset]["run_id"] != rows[asset]["run_id"]
    assert fresh.row_done("ingest", rows2[asset], rows2[asset]["key"])
    _forget()  # a trainer reading dataset.parquet's paths, no rows read: the manifest names the pack
    assert store.locate(mesh)[0] == new_pack and store.read_bytes(mesh) == first  # the same mesh, rewritten


def _upload(root, name: str, data: bytes) -> remote.ObjectPath:
    path = root / "artifacts" / "ingest" / name
    remote.write_new(path, data)
    return path


def test_compaction_deletes_garbage_packs_and_stale_uploads_once_stale(bucket, monkeypatch):
    """A superseded pack, a killed writer's pack and an abandoned multipart upload are deleted by the
    commit once older than ``LOCK_STALE_S``; a live writer's pack (no row yet), a superseded pack whose
    successor row is younger than that, and a multipart upload still receiving parts are not."""
    url = f"{bucket}/gc"
    _ingest(url)
    root = remote.ObjectPath(url) / "primitives"
    first = set(_packs(url))
    data = (root.parent / sorted(first)[0]).read_bytes()
    killed = _upload(root, f"deadbeef{packs.SEP}{'0' * 16}{packs.SEP}19990101T000000Z-dead01.zip", data)
    fs, (bkt, _, key) = root.fs, root.path.partition("/")
    stale_up = fs.call_s3("create_multipart_upload", Bucket=bkt, Key=f"{key}/artifacts/ingest/killed.zip")
    fs.call_s3("upload_part", Bucket=bkt, Key=f"{key}/artifacts/ingest/killed.zip", UploadId=stale_up["UploadId"],
               PartNumber=1, Body=b"x" * 100)  # fmt: skip
    outside = fs.call_s3("create_multipart_upload", Bucket=bkt, Key="elsewhere/x.zip")

    _ingest(url, "--force")  # supersedes the first packs; its commit deletes nothing: all younger than an hour
    rerun = set(_packs(url))
    assert first < rerun and len(rerun) == 7 and killed.is_file()
    assert len(fs.call_s3("list_multipart_uploads", Bucket=bkt).get("Uploads") or []) == 2

    time.sleep(1.2)  # S3 times are whole seconds: the live writer's objects below are younger than the rerun's rows
    live = _upload(root, f"cafef00d{packs.SEP}{'1' * 16}{packs.SEP}20991231T000000Z-live01.zip", data)
    live_up = fs.call_s3("create_multipart_upload", Bucket=bkt, Key=f"{key}/artifacts/ingest/live.zip")
    fs.call_s3("upload_part", Bucket=bkt, Key=f"{key}/artifacts/ingest/live.zip", UploadId=live_up["UploadId"],
               PartNumber=1, Body=b"y" * 100)  # fmt: skip
    cfg = load_domain("primitives", STAGES, INGEST)
    runner = Runner(cfg, url, options=RunOptions(quiet=True))
    rows = runner.current_rows("ingest")
    newest_row = max(r["finished_at"].timestamp() for r in rows.values())
    listed = packs.listing(runner.artifact_root("ingest"), fresh=True)
    t_live = listed[live.name].time
    t_first = max(listed[n.rsplit("/", 1)[1]].time for n in first)
    assert t_live - newest_row > 0.1 and newest_row - t_first > 0.1

    # a window the superseded packs are older than, but not the rows that superseded them: kept, for a
    # reader of the older rows
    now = time.time()
    monkeypatch.setattr(mio, "LOCK_STALE_S", now - (t_first + newest_row) / 2)
    runner.collect_garbage("ingest", now)
    live_name, killed_name = (f"primitives/artifacts/ingest/{p.name}" for p in (live, killed))
    current = rerun - first - {killed_name}
    assert len(current) == 3 and first | current | {live_name} <= set(_packs(url))

    # a window past the rerun's rows but short of the live writer's objects
    monkeypatch.setattr(mio, "LOCK_STALE_S", now - (newest_row + t_live) / 2)
    runner.collect_garbage("ingest", now)
    left = set(_packs(url))  # superseded and killed: gone; the current ones and the live writer's: kept
    assert left == current | {live_name} and not killed.is_file()
    uploads = {u["Key"] for u in fs.call_s3("list_multipart_uploads", Bucket=bkt).get("Uploads") or []}
    assert uploads == {f"{key}/artifacts/ingest/live.zip", "elsewhere/x.zip"}  # outside the prefix: not ours
    fs.call_s3("abort_multipart_upload", Bucket=bkt, Key="elsewhere/x.zip", UploadId=outside["UploadId"])
    _forget()
    again = Runner(cfg, url, options=RunOptions(quiet=True))
    again.run(["ingest"])  # the current packs are the rerun's, and done
    assert again.results["ingest"].skipped == 3 and sum(again.results["ingest"].counts.values()) == 0


def test_abort_stale_uploads_leaves_a_fresh_one(bucket):
    """An upload last given a part within the window stays; past it, it is aborted."""
    root = remote.ObjectPath(bucket) / "p"
    fs, bkt = root.fs, root.path.split("/")[0]
    up = fs.call_s3("create_multipart_upload", Bucket=bkt, Key="p/a/pack.zip")
    fs.call_s3("upload_part", Bucket=bkt, Key="p/a/pack.zip", UploadId=up["UploadId"], PartNumber=1, Body=b"z")
    assert remote.abort_stale_uploads(root, 3600) == []
    assert remote.abort_stale_uploads(root, 3600, now=time.time() + 3601) == ["p/a/pack.zip"]
    assert not fs.call_s3("list_multipart_uploads", Bucket=bkt).get("Uploads")


#: What a read-only command may cost on a bucket, per pack: no HEAD (sizes and ETags come from one LIST of
#: each stage's folder) and one ranged GET (the last READ_BLOCK bytes: end record, index and ``.key``).
GETS_PER_PACK = 1


def test_read_only_commands_list_packs_and_read_each_index_once(local_s3, bucket, monkeypatch):
    """``status``, ``validate`` and ``export --format parquet`` on a bucket take every pack's size and ETag
    from one LIST of its stage's folder (no HEAD of a pack); ``validate`` reads each pack's tail once, the
    others none."""
    # local_s3 first: with .ci/run's server (VOLSURF_TEST_S3_ENDPOINT) it is a counting server of this test
    # only, and the bucket must be made on it
    url = f"{bucket}/count"
    res = cli.invoke(
        app, ["run", "--to", "watertight", "--domain", "primitives", "--out", url, "--workers", "0", *_sets(INGEST)]
    )
    assert res.exit_code == 0, res.output
    n_packs = len(_packs(url))
    assert n_packs == 6  # ingest and watertight, 3 assets
    for cmd in (["status"], ["validate"], ["export", "--format", "parquet"]):
        _forget()
        before = local_s3.requests.snapshot()
        res = cli.invoke(app, [*cmd, "--domain", "primitives", "--out", url])
        got = local_s3.requests.since(before)
        assert res.exit_code == 0, res.output
        assert got.get("HEAD .zip", 0) == 0, (cmd, got)
        # status and export judge a row done by its own pack's name in the listing: no pack is read; validate
        # opens each pack (its end record, central directory and .key) once
        reads = GETS_PER_PACK * n_packs if cmd == ["validate"] else 0
        assert got.get("GET .zip", 0) <= reads, (cmd, got)
    # a row whose pack is gone from the bucket is not done (the listing says so; no pack was read to know)
    fs, prefix = remote.filesystem("s3"), url.split("://", 1)[1]
    gone, cut = sorted(n for n in _packs(url) if "/watertight/" in n)[:2]
    fs.rm(f"{prefix}/{gone}")
    _forget()
    ds = Dataset(load_domain("primitives", STAGES, INGEST), url)
    rows, done = ds.outcomes("watertight")
    assert len(rows) == 3 and len(done) == 2 and gone.rsplit("/", 1)[1].split(packs.SEP)[0] not in done
    # validate opens the packs BUCKET_REQUESTS at a time, and says what opening them one by one says
    fs.pipe(f"{prefix}/{cut}", fs.cat(f"{prefix}/{cut}")[:100])
    got = _validate_at_once(local_s3, url, monkeypatch, 3)  # ingest's 3 packs at once
    assert len(got) >= 3 and any("not a whole pack" in p for p in got), got


def _validate_at_once(local_s3, url: str, monkeypatch, stage_packs: int) -> list[str]:
    """``validate``'s problems on ``url``, the same with one open at a time and with BUCKET_REQUESTS; the
    opens overlap up to the most packs of one stage, ``stage_packs`` (each real open held a moment so they
    can), with no more requests of any kind than one at a time makes."""
    import threading

    from pipeline import report

    real, lock, state = remote.open_pack, threading.Lock(), {"now": 0, "most": 0}

    def open_pack(path, entry=None):
        with lock:
            state["now"] += 1
            state["most"] = max(state["most"], state["now"])
        try:
            time.sleep(0.1)
            return real(path, entry)
        finally:
            with lock:
                state["now"] -= 1

    monkeypatch.setattr(remote, "open_pack", open_pack)
    got, made = {}, {}
    for n in (1, report.BUCKET_REQUESTS):
        monkeypatch.setattr(report, "BUCKET_REQUESTS", n)
        _forget()
        state["most"] = 0
        before = local_s3.requests.snapshot()
        got[n] = report.validate(Dataset(load_domain("primitives", STAGES, INGEST), url))
        made[n] = local_s3.requests.since(before)
        assert state["most"] == min(n, stage_packs), (n, state)  # a stage's packs at once, stage by stage
    many = report.BUCKET_REQUESTS
    assert got[1] == got[many]
    assert all(made[many].get(k, 0) <= v for k, v in made[1].items() if k != "requests"), made  # no race
    return got[1]
