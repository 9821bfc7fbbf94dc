"""The run record ``runs/<run_id>.json`` (and its log): opened when a run starts, closed with its status,
written even on a full disk (a padded record keeps its blocks). A record nothing could close (the output
became read-only, the run was killed) is closed ``failed`` by the next run on the folder. A mixin of
:class:`pipeline.runner.Runner`."""

from __future__ import annotations

import dataclasses
import datetime as dt
import errno
import json
import logging
import os
import platform
import socket
import subprocess
import sys
from pathlib import Path

from manifests import io as mio
from manifests import remote, store
from pipeline import __version__
from pipeline.faults import (
    RUN_RECORD_RESERVE,
    output_fault,
)
from pipeline.recorded import CONFIG_FILE, record

#: Why a run record was closed by a later run (its ``closed_because``).
ORPHAN_NOTE = (
    "the run ended without closing its record (its output became read-only, or it was killed); "
    "closed by the next run on this folder"
)
#: Packages whose versions are recorded in every run's metadata.
RECORDED_PACKAGES = (
    "numpy",
    "scipy",
    "trimesh",
    "manifold3d",
    "pyvista",
    "vtk",
    "pymeshlab",
    "pyarrow",
    "typer",
    "embreex",
    "ray",
)

log = logging.getLogger("volsurf")


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def git_revision() -> str | None:
    """Git commit of the volsurf checkout, with ``-dirty`` when modified."""
    here = Path(__file__).resolve().parent.parent
    try:
        rev = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
        if rev.returncode != 0:
            return None
        dirty = subprocess.run(
            ["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
        )
        return rev.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def package_versions() -> dict:
    from importlib import metadata

    out = {"python": platform.python_version()}
    for name in RECORDED_PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


class RunRecord:
    """Opening, writing and closing the run record (reads the runner's ``root``, ``run_id``, options,
    results and lock)."""

    def _open_run(self, stage_names=None) -> None:
        (self.root / "runs").mkdir(parents=True, exist_ok=True)
        path = self.root / CONFIG_FILE
        names = [s.name for s in self.stages] if stage_names is None else stage_names
        mio.atomic_write_json(path, record(path, self.domain.to_dict(), names))
        if self._log_handler is None:
            h = logging.FileHandler(self._log_path())
            h.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
            log.addHandler(h)
            log.setLevel(logging.INFO)
            self._log_handler = h
        self._write_run_info("running")
        self._close_orphans()

    def _log_path(self) -> Path:
        """The run log's file: ``runs/<run_id>.log``; for a bucket a local file, uploaded there when the run
        closes (an object is written whole, not appended to)."""
        path = self.root / "runs" / f"{self.run_id}.log"
        if not remote.is_remote(path):
            return path
        self.staging("runs").mkdir(parents=True, exist_ok=True)
        return self.staging("runs") / path.name

    def _close_orphans(self) -> None:
        """Close as ``failed`` the records left at ``running`` by runs that are gone (no live lock): a run
        whose output turned read-only could not close its own, nor could one killed with SIGKILL."""
        live = set(mio.live_runs(self.root))
        for path in sorted((self.root / "runs").glob("*.json")):
            if path.stem == self.run_id or path.stem in live:
                continue
            try:
                info = json.loads(path.read_text())
            except (OSError, ValueError):
                continue
            if info.get("status") != "running" or info.get("run_id") in live:
                continue
            info.update(status="failed", closed_by=self.run_id, closed_because=ORPHAN_NOTE)
            data = (json.dumps(info, indent=2, sort_keys=True, default=str) + "\n").encode()
            try:
                mio.atomic_write_bytes(path, data + b" " * RUN_RECORD_RESERVE)
            except OSError as exc:  # a full disk: this run goes on, a later one closes it
                log.warning("run record %s was left at running and cannot be closed now: %s", path.stem, exc)
                continue
            log.warning("run record %s was left at running; closed as failed", path.stem)
            if remote.is_remote(self.root):  # its log, if it ran here, never reached the bucket
                orphan = self.staging("runs") / f"{path.stem}.log"
                if orphan.is_file():
                    self._upload_log(orphan)

    def _write_run_info(self, status: str) -> None:
        info = {
            "run_id": self.run_id,
            "status": status,
            "volsurf_version": __version__,
            "git_revision": git_revision(),
            "packages": package_versions(),
            "command": sys.argv,
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "started_at": self.started_at.isoformat(),
            "ended_at": utcnow().isoformat() if status != "running" else None,
            "options": dataclasses.asdict(self.opts),
            "config": self.domain.to_dict(),
            "stages": {k: v.to_dict() for k, v in self.results.items()},
            "skipped_stages": dict(self.skipped),
        }
        info.update(self.extra_info)
        data = (json.dumps(info, indent=2, sort_keys=True, default=str) + "\n").encode()
        path = self.root / "runs" / f"{self.run_id}.json"
        try:
            mio.atomic_write_bytes(path, data + b" " * RUN_RECORD_RESERVE)
        except OSError as exc:
            if exc.errno not in (errno.ENOSPC, errno.EDQUOT) or status == "running" or not path.exists():
                raise
            with open(path, "r+b") as fh:  # no block for a new file: overwrite the old one's, padded
                old = fh.seek(0, os.SEEK_END)
                if len(data) > old:
                    raise
                fh.seek(0)
                fh.write(data + b" " * (old - len(data)))
                fh.flush()
                os.fsync(fh.fileno())

    def close(self, status: str = "finished") -> None:
        try:
            self._write_run_info(status)
        except OSError as exc:
            if output_fault(exc, self.root) is None:
                raise
            log.error("run record %s could not be closed: %s", self.run_id, exc)
        finally:
            try:
                mio.release_run(self._lock)
            except OSError as exc:  # a read-only output keeps the lock: the next run sees its pid is gone
                if output_fault(exc, self.root) is None:
                    raise
            self._lock = None
            if self._log_handler is not None:
                log.removeHandler(self._log_handler)
                self._log_handler.close()
                self._log_handler = None
                if remote.is_remote(self.root):
                    self._upload_log()

    def _upload_log(self, local: Path | None = None) -> None:
        """Put a run log written locally (this run's by default) in ``runs/`` on the bucket; the local file goes."""
        local = self._log_path() if local is None else local
        try:
            store.upload(local, self.root / "runs" / local.name)
        except OSError as exc:  # the run's rows and record are written; only its log is lost
            log.warning("run log %s could not be uploaded: %s", local, exc)
