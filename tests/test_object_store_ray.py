"""``--executor ray --out s3://...``: Ray workers that share no folder with the driver write the bucket
themselves (issue 26 item 3), against moto's S3 server on localhost (:mod:`object_store`).

The cluster is a real local Ray cluster (``ray.cluster_utils.Cluster``, as a KubeRay or cloud cluster is
joined: by address) whose node runs its workers with a temp folder of their own (``TMPDIR``), not the
driver's. The driver's staging folders are blocked by files, so a pack written or read through the
driver's temp folder fails the run; the rows and packs are those of a local process-pool run.
"""

from __future__ import annotations

import os
import socket
import subprocess
import tempfile
from pathlib import Path

import pytest
from object_store import PRIMITIVES, bucket_packs, free_port, objects
from test_object_store import _differing, _members, _rows_of, _stable

ray = pytest.importorskip("ray", reason="Ray is not installed: pip install 'volsurf[ray]' (CI installs it)")

from manifests import io as mio  # noqa: E402
from manifests import remote  # noqa: E402
from pipeline.config import load_domain  # noqa: E402
from pipeline.errors import ClusterError  # noqa: E402
from pipeline.executors import base  # noqa: E402
from pipeline.registry import STAGES  # noqa: E402
from pipeline.runner import Runner, RunOptions  # noqa: E402

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
#: Every stage of PRIMITIVES' pipeline (features needs a model this machine has not).
PIPELINE = [s.name for s in STAGES if s.name != "features"]
#: What the driver's staging folders hold instead of a folder: any pack written there fails the run.
BLOCKER = "the driver's staging folder: a Ray worker on a bucket output must never write here\n"


@pytest.fixture(scope="module")
def cluster(s3_server, tmp_path_factory):
    """A local Ray cluster of one 2-CPU node, joined by address, whose workers' temp folder is their own
    (``TMPDIR``), not the driver's; they import this checkout. Yields (cluster, the workers' TMPDIR)."""
    from ray.cluster_utils import Cluster

    node_tmp = tmp_path_factory.mktemp("ray-node-tmp")
    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join([str(REPO), str(HERE)] + ([old] if old else []))
    head = {"num_cpus": 2, "include_dashboard": False, "env_vars": {"TMPDIR": str(node_tmp)}}
    c = Cluster(initialize_head=True, head_node_args=head)
    try:
        ray.init(address=c.address, log_to_driver=False, configure_logging=False)
        yield c, node_tmp
    finally:
        ray.shutdown()
        c.shutdown()
        if old is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = old


def _runner(out, executor: str, *extra) -> Runner:
    cfg = load_domain("primitives", STAGES, PRIMITIVES + extra + (f"runner.executor={executor}",))
    return Runner(cfg, out, options=RunOptions(workers=2, quiet=True))


def _block(r: Runner, stages) -> list[Path]:
    """Put a file where each stage's driver-side staging folder would be."""
    blocked = []
    for stage in stages:
        path = r.staging(stage)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(BLOCKER)
        blocked.append(path)
    return blocked


def test_ray_workers_upload_their_packs_and_match_a_local_pool_run(cluster, bucket, primitives_pair):
    """The primitives pipeline on Ray into s3:// with the driver's staging folders blocked: every pack is
    written in the Ray node's own temp folder and uploaded from there; rows and packs equal a local run's
    (the session's process-pool run of the same config, ``object_store.primitives_pair``)."""
    _, node_tmp = cluster
    local_root = primitives_pair[0]
    url = f"{bucket}/ray"
    r = _runner(url, "ray")
    blocked = _block(r, PIPELINE)
    r.run(PIPELINE)
    assert len(r.results) >= 6 and set(r.results) <= set(PIPELINE), (r.results, r.skipped)
    for stage, res in r.results.items():
        assert res.counts["ok"] == 3, (stage, res.to_dict())
    assert all(p.is_file() and p.read_text() == BLOCKER for p in blocked)  # never replaced, never a folder
    node_folders = [node_tmp / remote.staging(r.root, s).relative_to(tempfile.gettempdir()) for s in PIPELINE]
    wrote = [f for f in node_folders if f.is_dir()]
    assert wrote, f"the Ray workers wrote no pack under their own TMPDIR {node_tmp}"
    assert not [p for f in wrote for p in f.iterdir()]  # every pack (and its stderr file) removed after upload
    facts = r.extra_info["preflight"]["ingest"]["ray_nodes"]
    assert facts and all(f["shared"] and "bucket_error" not in f for f in facts)  # each node probed the bucket

    root = remote.ObjectPath(url) / "primitives"
    names = objects(str(root))
    assert not [n for n in names if n.rsplit("/", 1)[-1].startswith((mio.TMP_PREFIX, ".probe-"))]
    packs = bucket_packs(names)  # by their local names
    assert sorted(packs) == sorted(str(p.relative_to(local_root)) for p in local_root.rglob("*.zip"))
    assert len(packs) == 3 * 4  # ingest, watertight, render, reconstruct: one pack per asset and stage
    for n, there in packs.items():
        assert _members((root / there).read_bytes()) == _members((local_root / n).read_bytes()), n
    manifests = sorted({n.split("/")[1] for n in names if n.startswith("manifests/")})
    assert manifests == sorted(p.name for p in (local_root / "manifests").iterdir())
    for m in manifests:
        a, b = _stable(_rows_of(local_root / "manifests" / m)), _stable(_rows_of(root / "manifests" / m))
        assert a and a == b, (m, _differing(a, b))


def test_a_node_that_cannot_reach_the_bucket_fails_the_preflight(cluster, bucket):
    """A second node whose endpoint points nowhere: the preflight names it (and not the good node), says
    how to give a node its credentials and endpoint, and nothing is written."""
    c, _ = cluster
    dead = f"http://127.0.0.1:{free_port()}"
    bad = c.add_node(num_cpus=1, env_vars={"AWS_ENDPOINT_URL_S3": dead, "AWS_MAX_ATTEMPTS": "1"})
    try:
        r = _runner(f"{bucket}/unreachable", "ray")
        with pytest.raises(ClusterError) as err:
            r.run(["ingest"])
    finally:
        c.remove_node(bad)
    said = str(err.value)
    assert bad.node_id[:12] in said and c.head_node.node_id[:12] not in said, said
    assert f"{bucket}/unreachable/primitives/artifacts/ingest" in said and "127.0.0.1" in said
    assert "AWS_ENDPOINT_URL_S3" in said and "ray start" in said and "runtime_env" in said
    assert not [n for n in objects(f"{bucket}/unreachable") if "/manifests/" in n or "/artifacts/" in n]


def test_a_killed_workers_leftover_on_its_node_is_swept_by_the_next_worker(tmp_path, monkeypatch):
    """A task that uploads its pack writes under this node's staging folder, and the first such task of a
    worker process sweeps the temporaries of writers that died there (not a live one's)."""
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # this "node's" TMPDIR
    root = remote.ObjectPath("s3://bkt/out/primitives")
    folder = remote.staging(root, "ingest")
    folder.mkdir(parents=True)
    gone = subprocess.Popen(["true"])
    gone.wait()
    left = folder / f"{mio.TMP_PREFIX}{socket.gethostname()}~{gone.pid}~0badc0de~a1.zip"
    left.write_bytes(b"half a pack")
    live = folder / mio.tmp_name("a2.zip")  # this process's own: alive
    live.write_bytes(b"in progress")
    task = base.Task(0, "stages.ingest:STAGE", None, None, 0, "", "packed", "k", str(root / "artifacts/ingest/a1.zip"))
    placed = base.on_node(task)
    assert Path(placed.out_dir).parent == folder and Path(placed.out_dir).name.startswith(mio.TMP_PREFIX)
    assert placed.out_dir.endswith("~a1.zip") and not left.exists() and live.exists()
    assert base.on_node(base.Task(0, "x", None, None, 0, "/here", "packed")).out_dir == "/here"  # no dest: as is
