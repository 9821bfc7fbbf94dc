"""``--out s3://bucket/prefix``: a dataset on object storage, against a real S3 server on localhost.

The server is moto's standalone S3 server (:mod:`object_store`), reached over HTTP through s3fs as any
S3-compatible store is. Every test compares with what the same config writes to a local folder, or
checks a guarantee of docs/storage.md ("Object storage") on the bucket itself.
"""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pyarrow.dataset as pads
import pytest
from helpers import RUN_COLUMNS, STAGES, stable
from object_store import PRIMITIVES, bucket_packs, objects
from object_store import sets as _sets
from typer.testing import CliRunner

from manifests import io as mio
from manifests import remote
from pipeline.cli import app
from pipeline.config import load_domain
from pipeline.registry import STAGES as REGISTRY
from pipeline.runner import Runner, RunOptions

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
cli = CliRunner()
#: Seconds a subprocess run of the probe domain may take.
RUN_TIMEOUT_S = 300


def _rows_of(folder) -> list[dict]:
    """A manifest's rows as an outside reader sees them: pyarrow over every ``part-*.parquet``, local or
    on the bucket (through s3fs, not volsurf's own reader)."""
    folder = remote.as_path(folder)
    if remote.is_remote(folder):
        files = folder.fs.glob(f"{folder.path}/part-*.parquet")
        return pads.dataset(files, format="parquet", filesystem=folder.fs).to_table().to_pylist() if files else []
    files = sorted(str(p) for p in folder.glob("part-*.parquet"))
    return pads.dataset(files, format="parquet").to_table().to_pylist() if files else []


def _stable(rows: list[dict]) -> list[dict]:
    return sorted(({k: v for k, v in r.items() if k not in RUN_COLUMNS} for r in rows), key=lambda r: str(r))


def _differing(a: list[dict], b: list[dict]) -> dict:
    """The columns whose values differ between two row lists, with the first differing pair."""
    out = {}
    for x, y in zip(a, b, strict=False):
        for k in sorted(set(x) | set(y)):
            if x.get(k) != y.get(k):
                out.setdefault(k, (x.get(k), y.get(k)))
    return out if len(a) == len(b) else {**out, "rows": (len(a), len(b))}


def _said(res) -> str:
    """A command's output as one line (typer boxes its usage errors and wraps them)."""
    return " ".join(res.output.replace("│", " ").split())


def _members(data: bytes) -> dict[str, bytes]:
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        return {n: zf.read(n) for n in zf.namelist()}


def test_primitives_on_a_bucket_match_a_local_run(primitives_pair):
    """run, status, validate and export parquet on s3:// give the rows, packs and samples of a local run."""
    local_root, remote_root = primitives_pair
    local = local_root.parent
    for out in (str(local), str(remote_root.parent)):
        for cmd in (["status"], ["validate"], ["export", "--format", "parquet"]):
            res = cli.invoke(app, [*cmd, "--domain", "primitives", "--out", out])
            assert res.exit_code == 0, (cmd, res.output)
        assert "valid" in cli.invoke(app, ["validate", "--domain", "primitives", "--out", out]).output

    names = objects(str(remote_root))
    assert not [n for n in names if n.rsplit("/", 1)[-1].startswith(".tmp-")]  # nothing half-written, ever
    assert not [n for n in names if n.startswith("locks/")]  # the run's lock released
    packs = bucket_packs(names)  # on the bucket a pack's name is its own: <asset_id>~<key16>~<run_id>.zip
    assert sorted(packs) == sorted(
        str(p.relative_to(local / "primitives")) for p in (local / "primitives").rglob("*.zip")
    )
    assert len(packs) == 3 * 4  # ingest, watertight, render, reconstruct: one pack per asset and stage
    for n, there in packs.items():  # the same members with the same bytes
        assert _members((remote_root / there).read_bytes()) == _members((local / "primitives" / n).read_bytes()), n

    manifests = sorted({n.split("/")[1] for n in names if n.startswith("manifests/")})
    assert manifests == sorted(p.name for p in (local / "primitives" / "manifests").iterdir())
    for m in manifests:
        a, b = _rows_of(local / "primitives" / "manifests" / m), _rows_of(remote_root / "manifests" / m)
        assert a and _stable(a) == _stable(b), (m, _differing(_stable(a), _stable(b)))
    a = pads.dataset(str(local / "primitives" / "dataset.parquet")).to_table()
    b = pads.dataset(remote_root.path + "/dataset.parquet", filesystem=remote_root.fs).to_table()
    assert a.num_rows == 3 and _stable(a.to_pylist()) == _stable(b.to_pylist())
    runs = [n for n in names if n.startswith("runs/")]
    assert {n.rsplit(".", 1)[1] for n in runs} == {"json", "log"} and (remote_root / "config.json").is_file()


def test_a_second_run_on_the_bucket_does_no_work(bucket):
    """Done-ness is read from the packs on the bucket: each pack's .key and index."""
    res = cli.invoke(
        app, ["ingest", "--domain", "primitives", "--out", bucket, "--workers", "0", *_sets(PRIMITIVES[:2])]
    )
    assert res.exit_code == 0, res.output
    again = Runner(load_domain("primitives", REGISTRY, PRIMITIVES[:2]), bucket, options=RunOptions(quiet=True))
    again.run(["ingest"])
    assert again.results["ingest"].skipped == 3 and sum(again.results["ingest"].counts.values()) == 0


def _probe_preset(tmp_path: Path, count: int, probe: str = "", runner: str = "") -> Path:
    path = tmp_path / "probe_domain.toml"
    path.write_text(
        f'name = "probe_domain"\nsource = "generator:primitives"\nseed = 7\n[ingest]\ncount = {count}\n'
        f'[artifacts]\nlayout = "packed"\n[runner]\n{runner}\n[probe]\n{probe}\n'
    )
    return path


#: Runs ingest + probe on a preset into an output (a folder or a URL), optionally one shard I/N.
PROBE_RUN = (
    "import sys\n"
    "sys.path.insert(0, sys.argv[4])\n"
    "from helpers import STAGES\n"
    "from pipeline.config import load_domain\n"
    "from pipeline.runner import Runner, RunOptions\n"
    "shard = tuple(int(x) for x in sys.argv[3].split('/')) if sys.argv[3] != '-' else None\n"
    "cfg = load_domain(sys.argv[1], STAGES, ())\n"
    "Runner(cfg, sys.argv[2], STAGES, RunOptions(workers=1, quiet=True, shard=shard)).run(['ingest', 'probe'])\n"
)


def _probe(preset: Path, out: str, shard: str = "-", **kw):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-c", PROBE_RUN, str(preset), out, shard, str(HERE)]
    return subprocess.Popen(cmd, env=env, start_new_session=True, **kw)


def _wait(proc) -> None:
    assert proc.wait(timeout=RUN_TIMEOUT_S) == 0


def _same_rows(local: Path, url: str, count: int) -> None:
    for stage in ("ingest", "probe", "probe_views"):
        a = _rows_of(local / "probe_domain" / "manifests" / stage)
        b = _rows_of(remote.ObjectPath(url) / "probe_domain" / "manifests" / stage)
        if stage != "probe_views":
            assert len(b) == len({r["asset_id"] for r in b}) == count, stage  # compacted: one row per asset
        assert a and stable(a) == stable(b), stage


@pytest.mark.long  # 21 s; the local kill -9 test (test_runner) stays in the default suite
def test_kill_9_mid_stage_then_rerun_matches_a_local_run(bucket, tmp_path):
    """A run on the bucket killed with SIGKILL mid-stage leaves no object half-written; its staging leftovers
    are swept by the rerun, whose rows equal an uninterrupted local run's."""
    preset = _probe_preset(tmp_path, 10, probe="sleep_s = 0.3\n", runner="flush_rows = 1\n")
    local, url = tmp_path / "clean", f"{bucket}/crashed"
    clean = _probe(preset, str(local))
    proc = _probe(preset, url)
    parts = remote.ObjectPath(url) / "probe_domain" / "manifests" / "probe"
    deadline = time.monotonic() + RUN_TIMEOUT_S
    while len(list(parts.glob("part-*.parquet"))) < 3 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.1)
    assert proc.poll() is None, "run finished before it could be killed"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    _wait(clean)
    cfg = load_domain(str(preset), STAGES, ())
    staging = Runner(cfg, url, STAGES, RunOptions(quiet=True)).staging("probe")
    assert 3 <= len(_rows_of(parts)) < 10
    assert [n for n in objects(url) if n.startswith("probe_domain/locks/")]  # the killed run's lock is left

    _wait(_probe(preset, url))
    _same_rows(local, url, 10)
    assert not [n for n in objects(url) if "/.tmp-" in n or n.startswith(".tmp-")]
    assert not [p for p in staging.iterdir() if p.name.startswith(mio.TMP_PREFIX)] if staging.is_dir() else True
    runs = [n for n in objects(url) if n.startswith("probe_domain/runs/")]
    assert len(runs) == 4  # the killed run's record (closed by the rerun) and log (uploaded by it), the rerun's
    assert not list(staging.parent.glob("runs/*.log"))


@pytest.mark.long  # 14-20 s; local concurrent shards: test_tables
def test_two_shards_at_once_on_one_bucket(bucket, tmp_path):
    """Shards 0/2 and 1/2 run at the same time into one prefix: unique part names, disjoint packs, one row
    per asset after both compactions, the rows of one local run."""
    preset = _probe_preset(tmp_path, 12, probe="sleep_s = 0.05\n", runner="flush_rows = 2\n")
    local, url = tmp_path / "local", f"{bucket}/sharded"
    procs = [_probe(preset, str(local)), _probe(preset, url, "0/2"), _probe(preset, url, "1/2")]
    for p in procs:
        _wait(p)
    _same_rows(local, url, 12)
    assert not [n for n in objects(url) if "/locks/" in n or "/.tmp-" in n]


def test_exclusive_writes_guard_locks_and_part_names(bucket):
    """The compaction lock and a manifest part are conditional writes on the bucket (If-None-Match: *):
    a second writer of one name is refused, never silently replaces the first."""
    folder = remote.ObjectPath(bucket) / "m"
    lock = folder / mio.LOCK_NAME
    assert mio._take_lock(lock, wait_s=0)
    assert not mio._take_lock(lock, wait_s=0)  # held by a live process (this one)
    lock.unlink()
    assert mio._take_lock(lock, wait_s=0)
    import pyarrow as pa

    table = pa.table({"asset_id": ["a"], "finished_at": [1.0]})
    mio.write_part(folder, table, "t1")
    with pytest.raises(FileExistsError):
        mio.write_part(folder, table, "t1")
    assert [p.name for p in mio.part_paths(folder)] == ["part-t1.parquet"]
    assert mio.read_raw(folder).num_rows == 1


def test_out_errors_name_the_fix(bucket, tmp_path):
    res = cli.invoke(app, ["status", "--domain", "primitives", "--out", "ftp://host/x"])
    assert res.exit_code == 2 and "ftp:// is not a supported output" in _said(res) and "s3://" in _said(res)
    res = cli.invoke(app, ["ingest", "--domain", "primitives", "--out", bucket, "--set", "artifacts.layout=files"])
    assert res.exit_code == 2 and "artifacts.layout=packed" in _said(res)
    res = cli.invoke(app, ["ingest", "--domain", "primitives", "--out", "s3://no-such-bucket-here/x"])
    assert res.exit_code == 2 and "no-such-bucket-here" in _said(res)
    try:
        import gcsfs  # noqa: F401
    except ImportError:
        res = cli.invoke(app, ["status", "--domain", "primitives", "--out", "gs://b/x"])
        assert res.exit_code == 2 and "pip install gcsfs" in _said(res)


def test_file_urls_are_local_folders(tmp_path):
    out = tmp_path / "data"
    res = cli.invoke(app, ["ingest", "--domain", "primitives", "--out", f"file://{out}", "--set", "ingest.count=2"])
    assert res.exit_code == 0, res.output
    assert len(list((out / "primitives" / "manifests" / "ingest").glob("part-*.parquet"))) == 1


def test_object_paths_are_paths_that_never_reach_the_local_disk():
    p = remote.ObjectPath("s3://bkt/a/b/") / "artifacts/render" / "id.zip"
    assert str(p) == "s3://bkt/a/b/artifacts/render/id.zip" and p.name == "id.zip" and p.suffix == ".zip"
    assert p.parent.parent.name == "artifacts" and p.parent.parent.parent == remote.ObjectPath("s3://bkt/a/b")
    assert remote.as_root("file:///tmp/x") == Path("/tmp/x") and remote.as_root("data") == Path("data")
    with pytest.raises(TypeError):
        open(p, "rb")  # no __fspath__: never a local file named s3:
    for bad in ("s3://", "s3://bkt/../x", "s3://bkt//x"):
        with pytest.raises(remote.StorageError):
            remote.ObjectPath(bad)
