"""The Ray engine's cluster side: connecting, the node checks, the task and actor bodies that run one asset
on a worker (with the same memory cap and reasons as the process pool), and the warm-up.

:mod:`pipeline.executors.ray` is the driver side that schedules them.
"""

from __future__ import annotations

import faulthandler
import math
import os
import resource
import socket
import time
from pathlib import Path

from pipeline.errors import ClusterError
from pipeline.executors.base import (
    STDERR_TAIL,
    Outcome,
    Task,
    add_warnings,
    execute,
    on_node,
    preload,
    share_threads,
    stderr_warning,
)
from stages.base import Unavailable

POLL_S = 0.2
#: Assets a task slot has queued behind the running one (no idle round trip between two assets).
QUEUED_PER_SLOT = 1
#: How long a model actor may take to start: be scheduled, check its node, load nothing yet (seconds).
ACTOR_START_S = 900.0
#: How long each warm-up task holds its slot (seconds).
WARM_HOLD_S = 0.5
INSTALL_HINT = "pip install 'volsurf[ray]' (or pip install ray)"
#: Names of the facts a node check returns that are about the node, not the stage.
SHARED_FIX = (
    "every Ray node must see the output folder at the same path: put OUT on a shared filesystem (NFS, Lustre, "
    "CephFS...) mounted at the same mount point on every node, or run on one machine"
)
#: How a node gets the bucket's credentials and endpoint: its own environment (or ~/.aws), not the driver's.
BUCKET_FIX = (
    "each Ray node writes its packs to the bucket with its own credentials and endpoint: set them in every "
    "node's environment before `ray start` (AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, AWS_DEFAULT_REGION, "
    "AWS_ENDPOINT_URL_S3 for an S3-compatible server; GOOGLE_APPLICATION_CREDENTIALS for gs://), or in the "
    "job's runtime_env env_vars, or ~/.aws on that node; and the node must reach the endpoint"
)


def require_ray():
    """The ``ray`` module, or :class:`Unavailable` with the install command."""
    try:
        import ray
    except ImportError as exc:
        raise Unavailable(f'runner.executor = "ray" needs Ray ({exc}): {INSTALL_HINT}') from exc
    return ray


def ray_version() -> str | None:
    try:
        from importlib import metadata

        return metadata.version("ray")
    except Exception:  # noqa: BLE001 - not installed
        return None


def connect(address: str = "", num_cpus: int | None = None):
    """Join the cluster at ``address`` (else ``$RAY_ADDRESS``, else start a local one
    with ``num_cpus`` CPUs, None: every core)."""
    ray = require_ray()
    if not ray.is_initialized():
        addr = address or os.environ.get("RAY_ADDRESS") or None
        if addr:
            _reachable(addr)
        else:
            # Ray starts its workers at nice 15: on a machine doing anything else they get a
            # fraction of a core each (measured: 2 CPUs ran like 1.1). The process pool runs at 0.
            os.environ.setdefault("RAY_worker_niceness", "0")
        local = {} if addr or num_cpus is None else {"num_cpus": int(num_cpus)}  # --workers N: N CPUs
        try:
            ray.init(address=addr, include_dashboard=False, log_to_driver=False, configure_logging=False, **local)
        except ConnectionError as exc:
            raise ClusterError(
                f"cannot reach the Ray cluster at {addr!r} ({exc}): start one with `ray start --head` "
                "and pass --ray-address host:6379 (or set RAY_ADDRESS)"
            ) from exc
    return ray


#: Seconds to wait for a TCP connection to a cluster address before calling it unreachable.
CONNECT_S = 10.0


def _reachable(addr: str) -> None:
    """Fail fast on an address nobody listens at (``ray.init`` would retry for minutes)."""
    hostport = addr.split("://", 1)[-1]
    if addr == "auto" or ":" not in hostport:
        return
    host, port = hostport.rsplit(":", 1)
    try:
        socket.create_connection((host, int(port)), timeout=CONNECT_S).close()
    except (OSError, ValueError) as exc:
        raise ClusterError(
            f"no Ray cluster at {addr!r} ({exc}): start one with `ray start --head --port 6379` and "
            "pass --ray-address HOST:6379 (or set RAY_ADDRESS), or leave both unset for a local "
            "cluster"
        ) from exc


# ------------------------------------------------------------------ worker side
def _map_gpu() -> dict:
    """Point VTK's EGL device and torch at the GPU Ray gave this worker."""
    import ray

    ids = [str(i) for i in ray.get_gpu_ids()]
    facts = {"host": socket.gethostname(), "node_id": ray.get_runtime_context().get_node_id(), "gpu_ids": ids}
    if ids:
        # Ray narrows CUDA_VISIBLE_DEVICES to these ids (so torch's cuda:0 is
        # the first of them); EGL enumerates every device, so it needs the id.
        os.environ["VTK_DEFAULT_EGL_DEVICE_INDEX"] = ids[0]
        facts["egl_device"] = ids[0]
        facts["cuda_visible_devices"] = os.environ.get("CUDA_VISIBLE_DEVICES")
        try:
            import torch

            if torch.cuda.is_available():
                torch.cuda.set_device(0)
                facts["torch_device"] = f"cuda:0 ({torch.cuda.get_device_name(0)})"
        except ImportError:
            pass
    return facts


def ray_cpus() -> float:
    """The CPUs Ray gave this worker's task or actor (1 if it cannot say)."""
    import ray

    try:
        return float(ray.get_runtime_context().get_assigned_resources().get("CPU", 1.0)) or 1.0
    except Exception:  # noqa: BLE001 - an older Ray
        return 1.0


def _vm_data_bytes() -> int:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmData:"):
                    return int(line.split()[1]) << 10
    except OSError:
        pass
    return 0


def run_one(task: Task, memory_mb: int) -> Outcome:
    """Run one task in this (reused) worker: stderr to ``<out_dir>.stderr`` (on
    the shared folder; on this node's staging folder for a task that uploads
    its pack, :func:`on_node`), a soft data limit ``memory_mb`` above what the
    worker already holds, both undone afterwards."""
    task = on_node(task)
    stderr_path = task.out_dir + ".stderr"
    saved = os.dup(2)
    fd = os.open(stderr_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    os.dup2(fd, 2)
    os.close(fd)
    faulthandler.enable(file=2, all_threads=False)  # a fatal signal leaves its name in the tail
    old = resource.getrlimit(resource.RLIMIT_DATA)
    try:
        if memory_mb > 0:
            cap = _vm_data_bytes() + (int(memory_mb) << 20)
            hard = old[1]
            if hard == resource.RLIM_INFINITY or cap <= hard:
                resource.setrlimit(resource.RLIMIT_DATA, (cap, hard))
        _map_gpu()
        share_threads(math.ceil(float(ray_cpus())))
        out = execute(task)
    finally:
        try:
            resource.setrlimit(resource.RLIMIT_DATA, old)
        except (ValueError, OSError):
            pass
        os.dup2(saved, 2)
        os.close(saved)
    # what the task wrote to stderr lands in the row's warnings for every status, as on the process pool
    out.warnings = add_warnings(out.warnings, stderr_warning(_tail(stderr_path)))
    if task.dest:  # the driver cannot read this node's disk: the tail is in the row already
        _drop(stderr_path)
    return out


def node_check(stage_ref: str, cfg, token_path: str, token: str, run_preflight: bool) -> dict:
    """On one node: the GPU mapping, the output check and the stage's preflight. The output check reads
    the token file the driver wrote at ``token_path`` on the shared folder; when ``token_path`` is a bucket
    prefix (``s3://...``) this node writes, reads and deletes a probe object there with its own
    credentials instead (``bucket_error`` says why it could not)."""
    from manifests import remote
    from pipeline.registry import resolve_ref

    facts = _map_gpu()
    if remote.is_url(token_path):
        try:
            remote.probe(remote.ObjectPath(token_path))
            facts["shared"] = True
        except Exception as exc:  # noqa: BLE001 - the store's own errors, reported to the driver
            facts["shared"], facts["bucket_error"] = False, f"{type(exc).__name__}: {exc}"[:STDERR_TAIL]
    else:
        try:
            facts["shared"] = Path(token_path).read_text() == token
        except OSError:
            facts["shared"] = False
    stage = resolve_ref(stage_ref)
    if run_preflight and facts["shared"]:
        from stages.base import require

        try:  # the runner's preflight, here on this node: declared modules, then the stage's own check
            for what, modules, install in stage.dependencies(cfg):
                require(what, modules, install)
            if stage.preflight is not None:
                facts["preflight"] = stage.preflight(cfg)
        except Unavailable as exc:
            facts["unavailable"] = str(exc)
    return facts


class StageActor:
    """A long-lived worker for a model stage: checks itself once, loads the
    model on its first asset (``stages.base.cached_model``), serves many."""

    def __init__(self, stage_ref: str, cfg, token_path: str, token: str, memory_mb: int):
        self.memory_mb = memory_mb
        try:
            self.facts = node_check(stage_ref, cfg, token_path, token, True)
        except Exception as exc:  # noqa: BLE001 - reported to the driver as the actor's facts
            self.facts = {"host": socket.gethostname(), "shared": True, "unavailable": f"{type(exc).__name__}: {exc}"}

    def ready(self) -> dict:
        return self.facts

    def run(self, task: Task) -> Outcome:
        return run_one(task, self.memory_mb)

    def model_loads(self) -> dict:
        from stages.base import MODEL_LOADS

        return dict(MODEL_LOADS)


def _warm(stage_ref: str, hold_s: float) -> int:
    from pipeline.registry import resolve_ref

    t0 = time.monotonic()
    try:
        preload()
        resolve_ref(stage_ref)
    except Exception:  # noqa: BLE001 - the node check that follows reports what is missing
        pass
    time.sleep(max(0.0, hold_s - (time.monotonic() - t0)))  # held, so each slot gets its own worker
    return os.getpid()


# ------------------------------------------------------------------ driver side
#: Task workers each (driver node, job) has had started and held by a warm-up: Ray keeps them for
#: the job's later stages (one executor a stage), which then skip the hold.
_WARMED: dict[tuple[str, str], int] = {}


def _tail(path: str) -> str:
    """The end of a task's stderr, without faulthandler's list of extension modules ('' for no path)."""
    if not path:
        return ""
    try:
        with open(path, "rb") as fh:
            text = fh.read().decode("utf-8", "replace")
    except OSError:
        return ""
    lines = [ln for ln in text.splitlines() if not ln.startswith("Extension modules:")]
    return "\n".join(lines).strip()[-STDERR_TAIL:]


def _fatal(tail: str) -> str | None:
    """faulthandler's ``Fatal Python error: Aborted`` line, with the signal's name."""
    names = {
        "Aborted": "SIGABRT",
        "Segmentation fault": "SIGSEGV",
        "Bus error": "SIGBUS",
        "Floating-point exception": "SIGFPE",
        "Illegal instruction": "SIGILL",
    }
    for ln in tail.splitlines():
        if ln.startswith("Fatal Python error:"):
            what = ln.split(":", 1)[1].strip()
            return f"{what} ({names[what]})" if what in names else what
    return None


def _drop(path: str) -> None:
    if not path:
        return
    try:
        os.unlink(path)
    except OSError:
        pass
