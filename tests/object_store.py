"""A real S3-compatible server on localhost for the object-storage tests: moto's standalone server
(``moto[s3]`` with flask, the S3 protocol over HTTP, as s3fs's own tests use it), started on 127.0.0.1 at a
free port for the test session and stopped at its end. Nothing leaves the machine.

The server is reached the way a user reaches any S3-compatible store: the standard AWS variables
(``AWS_ENDPOINT_URL_S3``, credentials, region), set for this process and inherited by the CLI
subprocesses the tests start.
"""

from __future__ import annotations

import logging
import os
import socket
import uuid

import pytest

#: The fake credentials and region the server accepts (moto checks none of them).
S3_ENV = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1"}
INSTALL = "pip install -e '.[s3,test]' (s3fs, moto[s3] and flask)"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def s3_server():
    """The endpoint URL of a moto S3 server on 127.0.0.1, with this process's AWS variables pointing at it."""
    server_mod = pytest.importorskip("moto.server", reason=f"the S3 server needs moto and flask: {INSTALL}")
    pytest.importorskip("s3fs", reason=f"--out s3:// needs s3fs: {INSTALL}")
    logging.getLogger("werkzeug").setLevel(logging.ERROR)  # one line per request otherwise
    port = free_port()
    server = server_mod.ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    endpoint = f"http://127.0.0.1:{port}"
    env = {**S3_ENV, "AWS_ENDPOINT_URL_S3": endpoint}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        yield endpoint
    finally:
        server.stop()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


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
