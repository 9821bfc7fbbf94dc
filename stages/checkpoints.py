"""Model checkpoints, offline: where a configured model is on disk, and its revision.

Shared by the model stages (reconstruct's model backends, features, segment).
A model is a local folder (the released layout, e.g. ``config.json`` +
``model.safetensors``), a hub id already in the local hub cache, or a folder on a
bucket (``s3://bucket/models/dinov3``, ``gs://``): that one is downloaded once per
host into the model cache (:func:`bucket_checkpoint`), under a name made of its
listing's keys, sizes and ETags, so a changed model is a new folder and an unchanged
one is never fetched again. Nothing is downloaded from a hub at run time, and a miss
is :class:`Unavailable` naming the fix at once (never a network time-out).
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import tempfile
from pathlib import Path

from manifests import remote
from stages.base import Unavailable

#: Files whose bytes make a checkpoint's revision (when it is not a hub snapshot).
WEIGHT_SUFFIXES = (".safetensors", ".pt", ".pth", ".bin", ".json")
#: Bytes read at a time when hashing a checkpoint.
HASH_CHUNK = 1 << 24
#: Hex digits of the sha256 kept in ``model_revision``.
REVISION_DIGITS = 16


#: Folder model folders on a bucket are downloaded into (default: ``$TMPDIR/volsurf-models-<uid>``).
MODEL_CACHE_ENV = "VOLSURF_MODEL_CACHE"
_downloaded: dict = {}  # (pid, url) -> its folder in the cache: one listing per process and model


def model_cache(field: str = "model") -> Path:
    """The folder bucket checkpoints are downloaded into (:data:`MODEL_CACHE_ENV`), made private to this
    user: weights found in a folder another user can write to would be theirs, not the bucket's.

    Raises
    ------
    Unavailable
      The folder belongs to another user.
    """
    path = Path(os.environ.get(MODEL_CACHE_ENV) or Path(tempfile.gettempdir()) / f"volsurf-models-{os.getuid()}")
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    if path.stat().st_uid != os.getuid():
        raise Unavailable(f"{field}: the model cache {path} belongs to another user; set ${MODEL_CACHE_ENV}")
    return path


def bucket_checkpoint(url: str, field: str) -> Path:
    """The model folder at ``url`` (``s3://``, ``gs://``), downloaded once into :func:`model_cache`.

    The copy is named by the sha256 of the URL and every object's relative key, size and ETag, and put
    in place by one rename: workers of one host share it, a second call lists and finds it, a model
    changed on the bucket lists to a new name. Only objects under the prefix are fetched, each checked
    against the listing (a model replaced while it is downloaded is an error, never a mix).

    Raises
    ------
    Unavailable
      No object under ``url``, a key no folder can hold, the store's package missing, or an object that
      changed while it was downloaded.
    """
    from stages.sources.bucket import download, listing, object_identity, source_root, unsafe_key
    from stages.sources.items import SourceError

    key = (os.getpid(), url)
    if key in _downloaded and _downloaded[key].is_dir():
        return _downloaded[key]
    try:
        root = source_root(url)
        objects = listing(root)
    except SourceError as exc:
        raise Unavailable(f"{field}={url!r}: {exc}") from None
    if not objects:
        raise Unavailable(f"{field}={url!r} holds no object: give the prefix of the checkpoint folder")
    bad = sorted(rel for rel in objects if unsafe_key(rel))
    if bad:
        raise Unavailable(f"{field}={url!r}: keys no folder can hold ({bad[:3]}); rename them")
    want = {rel: object_identity(info)[:2] for rel, info in sorted(objects.items())}
    digest = hashlib.sha256(repr((root.url, sorted(want.items()))).encode()).hexdigest()[:32]
    dest = model_cache(field) / digest
    if not dest.is_dir():
        tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{digest}-", dir=dest.parent))
        try:
            for rel, ident in want.items():
                got = download(root.fs, f"{root.path}/{rel}", tmp / rel)
                if got[:2] != ident:
                    raise Unavailable(f"{field}={url!r}: {rel} changed while it was downloaded; run again")
            try:
                os.rename(tmp, dest)
            except OSError:  # another worker put the same copy in place first
                if not dest.is_dir():
                    raise
        except OSError as exc:
            raise Unavailable(f"{field}={url!r} could not be downloaded: {type(exc).__name__}: {exc}") from exc
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    _downloaded[key] = dest
    return dest


def offline_checkpoint(model: str, field: str) -> Path:
    """The checkpoint folder ``model`` names (config ``field``): a local folder (or ``file://`` one), a
    folder on a bucket (:func:`bucket_checkpoint`), or a hub id found in the local hub cache
    (``local_files_only``: never the network)."""
    proto = remote.url_protocol(model)
    if proto not in (None, "file"):
        return bucket_checkpoint(model, field)
    path = Path(model[len("file://") :] if proto == "file" else model).expanduser()
    if path.exists():
        if not path.is_dir():
            raise Unavailable(
                f"{field}={model!r} is a file: give the checkpoint folder (config.json + model.safetensors)"
            )
        return path
    try:
        from huggingface_hub import snapshot_download

        return Path(snapshot_download(model, local_files_only=True))
    except ImportError as exc:
        raise Unavailable(
            f"{field}={model!r} is not a local folder, and huggingface_hub (to find a "
            f"cached hub id) is not installed: pip install huggingface_hub ({exc})"
        ) from exc
    except Exception as exc:  # huggingface_hub's LocalEntryNotFoundError, HFValidationError: not cached
        raise Unavailable(
            f"{field}={model!r} is neither a local folder nor in the local hub cache, and "
            "volsurf never downloads at run time: on a machine with network run "
            f"`hf download {model}` (then copy HF_HOME), or set {field} to the checkpoint "
            f"folder ({type(exc).__name__})"
        ) from exc


def checkpoint_revision(path: Path) -> str:
    """The checkpoint's revision: a hub snapshot's commit hash, else
    ``sha256:`` of the weight and config files (names and bytes, in name order)."""
    path = Path(path)
    if path.parent.name == "snapshots" and re.fullmatch(r"[0-9a-f]{40}", path.name):
        return path.name
    h = hashlib.sha256()
    for f in sorted(p for p in path.iterdir() if p.is_file() and p.suffix in WEIGHT_SUFFIXES):
        h.update(f.name.encode())
        with open(f, "rb") as fh:
            while chunk := fh.read(HASH_CHUNK):
                h.update(chunk)
    return "sha256:" + h.hexdigest()[:REVISION_DIGITS]
