"""A local S3-compatible server for the tests and benchmarks: moto's standalone S3 server (``moto[s3]`` with
flask, the S3 protocol over HTTP, as s3fs's own tests use it), on 127.0.0.1 at a free port, counting the
requests it serves by kind. Nothing leaves the machine.

It is reached the way a user reaches any S3-compatible store: the standard AWS variables
(``AWS_ENDPOINT_URL_S3``, credentials, region), set in this process's environment while the server runs
and inherited by the subprocesses it starts.

moto keeps every object in this process's memory and answers from Python: its seconds are not S3's. What
carries over to a real store is the number of requests of each kind (:class:`RequestCount`).

    with LocalS3() as server:          # os.environ points at it meanwhile
        remote.filesystem("s3").mkdir("bucket")
        before = server.requests.snapshot()
        ...                            # volsurf ... --out s3://bucket/prefix
        print(server.requests.since(before))   # {"LIST": 3, "HEAD": 12, "GET": 40, "PUT": 8, ...}
"""

from __future__ import annotations

import logging
import os
import threading
from urllib.parse import parse_qs

#: The fake credentials and region the server accepts (moto checks none of them).
S3_ENV = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1"}
INSTALL = "pip install -e '.[s3,test]' (s3fs, moto[s3] and flask)"
#: The kinds of request counted. S3 bills PUT, POST (a multipart upload's start and end, a multi-delete),
#: LIST and COPY at one price and GET and HEAD at another.
KINDS = ("LIST", "HEAD", "GET", "PUT", "POST", "DELETE")


def request_kind(method: str, path: str, query: str) -> str:
    """The kind of one path-style S3 request (``/<bucket>/<key>?<query>``): one of :data:`KINDS`.

    A GET of the bucket itself (``/<bucket>``, any ``list-type``, ``prefix`` or ``uploads`` query) is a
    LIST; a GET of a key is a GET (whole or ranged). A multipart upload's parts are PUTs.
    """
    method = method.upper()
    key = path.lstrip("/").partition("/")[2]
    if method == "GET" and (not key or "list-type" in parse_qs(query, keep_blank_values=True)):
        return "LIST"
    return method if method in KINDS else "POST"


def object_type(path: str) -> str:
    """The suffix of the key a path-style request names (``.zip``, ``.parquet``, ``.json``), ``""`` for
    none or for the bucket itself."""
    key = path.lstrip("/").partition("/")[2]
    name = key.rsplit("/", 1)[-1]
    return name[name.rfind(".") :] if "." in name[1:] else ""


class RequestCount:
    """Requests served, by kind (:data:`KINDS`) and by kind and object type (``"HEAD .zip"``), and the body
    bytes received and sent; safe across the server's threads."""

    def __init__(self):
        self._lock = threading.Lock()
        self._n = dict.fromkeys((*KINDS, "bytes_in", "bytes_out"), 0)

    def add(self, what: str, n: int = 1) -> None:
        with self._lock:
            self._n[what] = self._n.get(what, 0) + n

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._n)

    def since(self, before: dict[str, int]) -> dict[str, int]:
        """What was served since ``before`` (a :meth:`snapshot`), with ``requests``: every kind summed."""
        now = self.snapshot()
        out = {k: now[k] - before.get(k, 0) for k in now}
        out["requests"] = sum(out[k] for k in KINDS)
        return out


class _Counting:
    """WSGI middleware: counts each request by :func:`request_kind` and its bytes, then serves it."""

    def __init__(self, app, count: RequestCount):
        self.app, self.count = app, count

    def __call__(self, environ, start_response):
        path = environ.get("PATH_INFO", "")
        kind = request_kind(environ["REQUEST_METHOD"], path, environ.get("QUERY_STRING", ""))
        self.count.add(kind)
        if kind != "LIST":
            self.count.add(f"{kind} {object_type(path) or '(no suffix)'}")
        self.count.add("bytes_in", int(environ.get("CONTENT_LENGTH") or 0))
        body = self.app(environ, start_response)
        try:
            for chunk in body:
                self.count.add("bytes_out", len(chunk))
                yield chunk
        finally:
            if hasattr(body, "close"):
                body.close()


def restore_env(saved: dict[str, str | None]) -> None:
    """Put the environment variables ``saved`` (name -> value before, None: unset) back as they were."""
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


class LocalS3:
    """moto's S3 server on 127.0.0.1 (a free port), its requests counted in :attr:`requests`.

    :meth:`start` sets ``AWS_ENDPOINT_URL_S3`` and :data:`S3_ENV` in ``os.environ`` and returns the
    endpoint URL; :meth:`stop` stops the server and puts the variables back as they were.

    Raises
    ------
    ImportError
      moto's server or flask is missing (the message has :data:`INSTALL`).
    """

    def __init__(self):
        self.requests = RequestCount()
        self.endpoint: str | None = None
        self._server = self._thread = None
        self._saved: dict[str, str | None] = {}

    def start(self) -> str:
        try:
            from moto.moto_server.werkzeug_app import (
                DomainDispatcherApplication,
                MotoRequestHandler,
                create_backend_app,
            )
            from werkzeug.serving import make_server
        except ImportError as e:
            raise ImportError(f"the local S3 server needs moto and flask: {INSTALL} ({e})") from None
        logging.getLogger("werkzeug").setLevel(logging.ERROR)  # one line per request otherwise
        app = _Counting(DomainDispatcherApplication(create_backend_app), self.requests)
        # port 0: the kernel picks a free port as the socket binds, no race with another process
        self._server = make_server("127.0.0.1", 0, app, threaded=True, request_handler=MotoRequestHandler)
        self._thread = threading.Thread(target=self._server.serve_forever, name="local-s3", daemon=True)
        self._thread.start()
        self.endpoint = f"http://127.0.0.1:{self._server.server_address[1]}"
        env = {**S3_ENV, "AWS_ENDPOINT_URL_S3": self.endpoint}
        self._saved = {k: os.environ.get(k) for k in env}
        os.environ.update(env)
        return self.endpoint

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._thread.join()
            self._server.server_close()
            self._server = None
        restore_env(self._saved)
        self._saved = {}

    def __enter__(self) -> LocalS3:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
