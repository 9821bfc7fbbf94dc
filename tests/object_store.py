"""A real S3-compatible server on localhost for the object-storage tests (a pytest plugin: ``conftest.py``'s
``pytest_plugins``, so one server and one :func:`primitives_pair` serve the whole session): moto's standalone
server (``moto[s3]`` with flask, the S3 protocol over HTTP, as s3fs's own tests use it). Nothing leaves the
machine.

Where the server comes from:

- ``.ci/run`` starts ``python -m moto.server`` as a process of its own on a free port of 127.0.0.1 and
  exports its URL as ``$VOLSURF_TEST_S3_ENDPOINT`` (:data:`ENDPOINT_ENV`); the session uses that server,
  checked to answer first, and stops nothing (``.ci/run`` stops it at exit).
- Without the variable (pytest run by hand) the session starts its own in this process
  (:class:`manifests.s3_server.LocalS3`) and stops it at its end.

Every bucket a test makes has a new random name, so a second session against the same server never
meets the first one's objects. The server is reached the way a user reaches any S3-compatible store:
the standard AWS variables (``AWS_ENDPOINT_URL_S3``, credentials, region), set for this process and
inherited by the CLI subprocesses the tests start.
"""

from __future__ import annotations

import os
import re
import socket
import urllib.error
import urllib.request
import uuid

import pytest

from manifests.s3_server import INSTALL, S3_ENV, LocalS3, restore_env

#: The environment variable naming a running S3 server for the session (set by ``.ci/run``).
ENDPOINT_ENV = "VOLSURF_TEST_S3_ENDPOINT"
#: Seconds the session waits for that server's first answer.
ENDPOINT_WAIT_S = 5.0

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


def answers(endpoint: str, timeout: float = ENDPOINT_WAIT_S) -> bool:
    """Whether an HTTP server answers at ``endpoint`` (any status: moto answers ``/`` with a listing)."""
    direct = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # localhost: never a proxy
    try:
        direct.open(endpoint, timeout=timeout).close()
    except urllib.error.HTTPError:
        return True
    except OSError:
        return False
    return True


_SESSION: dict = {}  # "server": the session's in-process LocalS3, when it started one


@pytest.fixture(scope="session")
def s3_server() -> str:
    """The endpoint URL of the session's S3 server, with this process's AWS variables pointing at it:
    ``$VOLSURF_TEST_S3_ENDPOINT`` when set (a server ``.ci/run`` started), else one started here."""
    pytest.importorskip("s3fs", reason=f"--out s3:// needs s3fs: {INSTALL}")
    endpoint = os.environ.get(ENDPOINT_ENV, "").strip()
    if not endpoint:
        pytest.importorskip("moto.server", reason=f"the S3 server needs moto and flask: {INSTALL}")
        with LocalS3() as server:
            _SESSION["server"] = server
            try:
                yield server.endpoint
            finally:
                _SESSION.pop("server", None)
        return
    if not answers(endpoint):
        pytest.fail(f"${ENDPOINT_ENV}={endpoint}: no S3 server answers there (start one, or unset the variable)")
    env = {**S3_ENV, "AWS_ENDPOINT_URL_S3": endpoint}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        yield endpoint
    finally:
        restore_env(saved)


@pytest.fixture
def local_s3(s3_server, monkeypatch) -> LocalS3:
    """A moto S3 server in this process that counts the requests it serves
    (:class:`manifests.s3_server.LocalS3`, which ``bench/scale_storage.py --target s3`` starts too): the
    session's own when it started one; with ``$VOLSURF_TEST_S3_ENDPOINT`` (a server in another process,
    whose requests nobody here counts) one for this test, the AWS variables and this process's file
    systems pointed at it meanwhile."""
    server = _SESSION.get("server")
    if server is not None:
        yield server
        return
    pytest.importorskip("moto.server", reason=f"the S3 server needs moto and flask: {INSTALL}")
    from manifests import remote

    monkeypatch.setattr(remote, "_filesystems", {})  # made for the session's endpoint: new ones, then back
    with LocalS3() as server:
        yield server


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
