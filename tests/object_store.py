"""A real S3-compatible server on localhost for the object-storage tests (a pytest plugin: ``conftest.py``'s
``pytest_plugins``, so one server and one :func:`primitives_pair` serve the whole session): moto's standalone server
(``moto[s3]`` with flask, the S3 protocol over HTTP, as s3fs's own tests use it), started on 127.0.0.1 at a
free port for the test session and stopped at its end. Nothing leaves the machine.

The server is reached the way a user reaches any S3-compatible store: the standard AWS variables
(``AWS_ENDPOINT_URL_S3``, credentials, region), set for this process and inherited by the CLI
subprocesses the tests start. The server itself is :mod:`manifests.s3_server`.
"""

from __future__ import annotations

import re
import socket
import uuid

import pytest

from manifests.s3_server import INSTALL, LocalS3

#: A small primitives pipeline: every stage but features (no model here), renders of 3 small views.
PRIMITIVES = (
    "ingest.count=3",
    "artifacts.layout=packed",
    "render.views=3",
    "render.width=96",
    "render.height=72",
    "reconstruct.backend=depth",
    "reconstruct.n_min=500",
    "reconstruct.n_max=2000",
)


def sets(overrides) -> list[str]:
    """``--set`` arguments for the CLI, one per override."""
    return [x for o in overrides for x in ("--set", o)]


def free_port() -> int:
    """A TCP port nobody listens at on 127.0.0.1 (for an endpoint that must not answer)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def local_s3() -> LocalS3:
    """A moto S3 server on 127.0.0.1, with this process's AWS variables pointing at it, and its request
    count (:class:`manifests.s3_server.LocalS3`, which ``bench/scale_storage.py --target s3`` starts too)."""
    pytest.importorskip("moto.server", reason=f"the S3 server needs moto and flask: {INSTALL}")
    pytest.importorskip("s3fs", reason=f"--out s3:// needs s3fs: {INSTALL}")
    with LocalS3() as server:
        yield server


@pytest.fixture(scope="session")
def s3_server(local_s3) -> str:
    """The endpoint URL of the session's S3 server (:func:`local_s3`)."""
    return local_s3.endpoint


@pytest.fixture
def bucket(s3_server) -> str:
    """``s3://<a new bucket>`` on the local server."""
    from manifests import remote

    name = f"volsurf-{uuid.uuid4().hex[:12]}"
    remote.filesystem("s3").mkdir(name)
    return f"s3://{name}"


def objects(url: str) -> list[str]:
    """Every object under ``url``, relative to it."""
    from manifests import remote

    root = remote.ObjectPath(url)
    return sorted(p[len(root.path) + 1 :] for p in root.fs.find(root.path))


#: A pack's name on a bucket: ``artifacts/<stage>/<asset_id>~<key16>~<run_id>.zip`` (manifests.packs).
BUCKET_PACK = re.compile(r"(artifacts/[^/]+/[^/~]+)~[^/~]{16}~[^/~]+(\.zip)")


def bucket_packs(names: list[str]) -> dict[str, str]:
    """The packs among a bucket's object names, by the name the same pack has on a local disk
    (``artifacts/<stage>/<asset_id>.zip``); each must have the unique form (:data:`BUCKET_PACK`)."""
    packs = [n for n in names if n.startswith("artifacts/")]
    bad = [n for n in packs if not BUCKET_PACK.fullmatch(n)]
    assert not bad, f"packs on the bucket without a unique name: {bad}"
    return {BUCKET_PACK.sub(r"\1\2", n): n for n in packs}


@pytest.fixture(scope="session")
def primitives_pair(s3_server, tmp_path_factory):
    """(local domain folder, bucket domain prefix): :data:`PRIMITIVES` run once per session through the CLI
    (``volsurf run --workers 2``) into a local folder and into a new bucket, for the tests that compare what
    commands make of the two (rows, packs, exports, the card; Ray's bucket run against the local one). Each
    test that writes into them (an export, the card) does the same to both."""
    from typer.testing import CliRunner

    from manifests import remote
    from pipeline.cli import app

    name = f"volsurf-{uuid.uuid4().hex[:12]}"
    remote.filesystem("s3").mkdir(name)
    local, url = tmp_path_factory.mktemp("pair-local"), f"s3://{name}/datasets"
    for out in (str(local), url):
        res = CliRunner().invoke(
            app, ["run", "--domain", "primitives", "--out", out, "--workers", "2", *sets(PRIMITIVES)]
        )
        assert res.exit_code == 0, res.output
    return local / "primitives", remote.ObjectPath(url) / "primitives"
