"""A real S3-compatible server on localhost for the object-storage tests: moto's standalone server
(``moto[s3]`` with flask, the S3 protocol over HTTP, as s3fs's own tests use it), started on 127.0.0.1 at a
free port for the test session and stopped at its end. Nothing leaves the machine.

The server is reached the way a user reaches any S3-compatible store: the standard AWS variables
(``AWS_ENDPOINT_URL_S3``, credentials, region), set for this process and inherited by the CLI
subprocesses the tests start. The server itself is :mod:`manifests.s3_server`.
"""

from __future__ import annotations

import uuid

import pytest

from manifests.s3_server import INSTALL, LocalS3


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
