"""The Ray executor: the same ``run(tasks) -> Outcomes`` on a Ray cluster.

CPU stages run as Ray tasks (``runner.ray.num_cpus``, ``task_gpus`` and
``task_memory_mb`` of Ray's memory resource: what a task needs, measured per
stage, not the cap), at most as many in flight as the cluster has slots for
(and ``--workers`` allows), so a task's clock starts when it can start. When
memory is what limits the slots, the executor says so (:attr:`notes`). A
stage that runs a model (``Stage.accelerated(cfg)``: reconstruct's model
backends, features) runs in a pool of long-lived actors
(``runner.ray.actors``, ``gpus_per_actor``, ``max_in_flight``) that load
the model once and serve many assets.

Failures map to the process pool's reasons: an asset past
``runner.timeout_s`` is ``timeout`` (its task is cancelled, its actor
killed and replaced), an allocation past ``runner.memory_mb`` (a soft
``RLIMIT_DATA`` above the worker's own footprint) or Ray's memory monitor
is ``out_of_memory``, a worker that dies is ``worker_crashed`` with the
tail of its stderr. Ray retries nothing (``max_retries=0``): retries across
runs are the runner's (``runner.max_attempts``).

The driver stays the only writer of manifests and the only judge of what
is done: workers write artifacts into the temporary folder the runner
names, on the shared output folder, and return rows. On a bucket output
(``--out s3://...``) there is no shared folder: each worker writes its
pack in its own node's temp folder and uploads it itself (``Task.dest``),
the driver then writes the row, which commits it. Before a stage runs,
every node runs the stage's preflight and checks that it sees the output
folder at the same path, or on a bucket that it can write, read and
delete a probe object there (:class:`ClusterError`, exit code 2, otherwise).
"""

from __future__ import annotations

import collections
import time
import uuid
from pathlib import Path

from pipeline.errors import ClusterError
from pipeline.executors.base import STDERR_TAIL, Outcome, Task
from pipeline.executors.ray_slots import RaySlots
from pipeline.executors.ray_worker import (
    _WARMED,
    ACTOR_START_S,
    BUCKET_FIX,
    POLL_S,
    QUEUED_PER_SLOT,
    SHARED_FIX,
    WARM_HOLD_S,
    StageActor,
    _drop,
    _fatal,
    _tail,
    _warm,
    connect,
    node_check,
    ray_version,
    run_one,
)
from stages.base import Unavailable

__all__ = ["ClusterError", "RayExecutor"]


class _Actor:
    def __init__(self, handle, index: int):
        self.handle, self.index = handle, index
        self.ready_ref = handle.ready.remote()
        self.facts: dict | None = None
        self.queue: collections.deque = collections.deque()  # (task, ref); the head is running
        self.started = 0.0


class RayExecutor(RaySlots):
    """Run tasks on a Ray cluster (see the module docstring).

    Parameters
    ----------
    runner_cfg : RunnerConfig
      ``timeout_s``, ``memory_mb`` and the ``ray`` table.
    address : str, optional
      Cluster address; overrides ``runner.ray.address``.
    workers : int, optional
      At most this many tasks at a time (``--workers N``); a local instance
      this executor starts gets N CPUs. None: the cluster's slots.
    """

    def __init__(self, runner_cfg, address: str | None = None, workers: int | None = None):
        self.cfg = runner_cfg
        self.rcfg = runner_cfg.ray
        self.workers = int(workers) if workers else None
        self.ray = connect(address or self.rcfg.address, self.workers)
        self.timeout_s = float(runner_cfg.timeout_s)
        self.memory_mb = int(runner_cfg.memory_mb)
        if int(self.rcfg.task_memory_mb) < 0:
            raise ClusterError(f"runner.ray.task_memory_mb={self.rcfg.task_memory_mb}: must be >= 0 (0: measured)")
        self.measured_mb: float | None = None  # the largest peak resident memory of this stage's assets so far
        self.reserve_mb = self._reservation()
        #: The slots the last stage ran with, and what limited them (cpu, gpu, memory or workers).
        self.slots: int | None = None
        self.slots_limited_by: str | None = None
        #: Things the run should say once (key -> message), e.g. that memory limits the slots.
        self.notes: dict[str, str] = {}
        self._memory_limit: tuple | None = None  # (slots, slots without the limit, cluster MiB, MiB that would fit)
        self.actors: list[_Actor] = []
        self.stage_ref: str | None = None
        self.stage_name = "?"
        self.stage_cfg = None
        self.accelerated = False
        self.token: tuple[str, str] | None = None
        self._info: dict = {"ray_version": ray_version(), "address": self._address()}
        self._spawned = 0
        self._inflight: dict = {}

    def _job(self) -> tuple[str, str]:
        ctx = self.ray.get_runtime_context()
        return ctx.get_node_id(), ctx.get_job_id()

    def _address(self) -> str | None:
        try:
            return self.ray.get_runtime_context().gcs_address
        except Exception:  # noqa: BLE001 - informational only
            return None

    # --------------------------------------------------------------- preflight
    def preflight(self, stage, cfg, folder: Path) -> dict:
        """Check every node (or, for a model stage, start the actor pool, each
        actor checking itself); returns the facts for the run record."""
        from pipeline.registry import stage_ref

        self.stage_ref, self.stage_cfg, self.stage_name = stage_ref(stage), cfg, stage.name
        self.accelerated = bool(stage.accelerated and stage.accelerated(cfg))
        self._check_fits(self.accelerated)
        from manifests import remote

        if remote.is_remote(folder):  # no shared folder: every node proves it can write the bucket itself
            self.token = (str(folder), "")
        else:
            folder = Path(folder).resolve()
            folder.mkdir(parents=True, exist_ok=True)
            from manifests.io import tmp_name

            token_path = folder / tmp_name("shared-check")
            token = uuid.uuid4().hex
            token_path.write_text(token)
            self.token = (str(token_path), token)
        try:
            if self.accelerated:
                facts = self._start_actors()
            else:
                facts = self._check_nodes(stage)
        except BaseException:
            self._drop_token()
            raise
        bad = [f for f in facts if not f.get("shared")]
        if bad and remote.is_remote(folder):
            nodes = "; ".join(f"{_node_name(f)}: {f.get('bucket_error', '?')}" for f in bad)
            raise ClusterError(f"Ray node(s) cannot write the bucket prefix {folder} ({nodes}): {BUCKET_FIX}")
        if bad:
            hosts = ", ".join(sorted({_node_name(f) for f in bad}))
            raise ClusterError(f"Ray node(s) {hosts} cannot see the output folder {folder}: {SHARED_FIX}")
        missing = [f for f in facts if f.get("unavailable")]
        if missing:
            raise Unavailable(f"on Ray node {missing[0].get('host', '?')}: {missing[0]['unavailable']}")
        nodes = self._nodes()
        self._info.update(
            nodes=len(nodes),
            checks=facts,
            cluster={
                "CPU": sum(n["Resources"].get("CPU", 0.0) for n in nodes),
                "GPU": sum(n["Resources"].get("GPU", 0.0) for n in nodes),
                "memory_mb": round(sum(n["Resources"].get("memory", 0.0) for n in nodes) / 2**20),
            },
        )
        if self.accelerated:
            self._info.update(actors=len(self.actors), gpus_per_actor=self._actor_gpus())
            self.slots, self.slots_limited_by = len(self.actors), "actors"
        else:
            self._info.update(
                task_slots=self._capacity(),
                slots_limited_by=self.slots_limited_by,
                task_memory_mb=round(self.reserve_mb),
            )
        out = dict(facts[0].get("preflight") or {})
        out["ray_nodes"] = [{k: v for k, v in f.items() if k != "preflight"} for f in facts]
        return out

    def _check_nodes(self, stage) -> list[dict]:
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        # first start one worker per slot with the stage imported, so no asset's clock pays for it;
        # the workers live on to the next stage, which then only imports its module (no hold:
        # measured 0.5 s a stage of idle slots). The node checks then run in those warm workers
        # (run first, each check started a worker of its own: 0.8 s more at 2 CPUs, measured).
        capacity = self._capacity()
        job = self._job()
        hold = WARM_HOLD_S if _WARMED.get(job, 0) < capacity else 0.0
        warm = self.ray.remote(_warm).options(**self._options(self.rcfg.task_gpus), max_retries=0)
        pids = self.ray.get([warm.remote(self.stage_ref, hold) for _ in range(capacity)])
        _WARMED[job] = max(_WARMED.get(job, 0), len(set(pids)))
        check = self.ray.remote(node_check)
        refs = [
            check.options(
                num_cpus=0, scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False)
            ).remote(self.stage_ref, self.stage_cfg, *self.token, True)
            for n in self._nodes()
        ]
        return self.ray.get(refs)

    def _new_actor(self) -> _Actor:
        cls = self.ray.remote(StageActor).options(
            **self._options(self._actor_gpus(), self.memory_mb), max_restarts=0, max_task_retries=0
        )
        handle = cls.remote(self.stage_ref, self.stage_cfg, *self.token, self.memory_mb)
        self._spawned += 1
        return _Actor(handle, self._spawned - 1)

    def _n_actors(self) -> int:
        if self.rcfg.actors > 0:
            return int(self.rcfg.actors)
        gpus = self._actor_gpus()
        total = self.ray.cluster_resources().get("GPU", 0.0)
        return max(1, int(total / gpus + 1e-9)) if gpus > 0 else 1

    def _start_actors(self) -> list[dict]:
        self.actors = [self._new_actor() for _ in range(self._n_actors())]
        facts = []
        for a in self.actors:
            try:
                a.facts = self.ray.get(a.ready_ref, timeout=ACTOR_START_S)
            except self.ray.exceptions.GetTimeoutError:
                a.facts = {
                    "shared": True,
                    "unavailable": f"no model actor started within {ACTOR_START_S:g} s: the "
                    f"cluster has no free {self._options(self._actor_gpus(), self.memory_mb)} (lower "
                    "runner.ray.actors or "
                    "gpus_per_actor, or free a GPU)",
                }
            except self.ray.exceptions.RayError as exc:
                a.facts = {"shared": True, "unavailable": f"the actor died while starting: {exc}"}
            facts.append(a.facts)
        return facts

    # --------------------------------------------------------------- outcomes
    def _failure(self, task: Task, exc, started: float) -> Outcome:
        ex = self.ray.exceptions
        if isinstance(exc, ex.OutOfMemoryError):
            reason, error = "out_of_memory", "Ray's memory monitor killed the worker (node memory nearly full)"
        elif isinstance(exc, ex.TaskCancelledError):
            reason, error = "timeout", f"no result after runner.timeout_s={self.timeout_s:g} s"
        elif isinstance(exc, ex.RayTaskError):
            reason, error = "exception", str(exc)[-STDERR_TAIL:]
        else:  # WorkerCrashedError, ActorDiedError, NodeDiedError, ObjectLostError...
            fatal = _fatal(_tail(_stderr_of(task)))
            why = fatal or f"{type(exc).__name__}: {str(exc).splitlines()[0]}"
            reason, error = "worker_crashed", f"Ray worker process died ({why})"
        return self._failed(task, reason, error, started)

    def _failed(self, task: Task, reason: str, error: str, started: float) -> Outcome:
        tail = _tail(_stderr_of(task))
        if tail:
            error = f"{error}\nstderr tail:\n{tail}"
        return Outcome(
            task_id=task.task_id, status="failed", reason=reason, error=error, duration_s=time.monotonic() - started
        )

    def _get(self, task: Task, ref, started: float) -> Outcome:
        try:
            out = self.ray.get(ref)
        except self.ray.exceptions.RayError as exc:
            out = self._failure(task, exc, started)
        _drop(_stderr_of(task))
        return out

    # --------------------------------------------------------------- running
    def run(self, tasks):
        tasks = list(tasks)
        if not tasks:
            return
        if self.stage_ref is None:
            raise RuntimeError("RayExecutor.preflight(stage, cfg, folder) must run before run()")
        if self.accelerated:
            yield from self._run_actors(tasks)
        else:
            yield from self._run_tasks(tasks)

    def _run_tasks(self, tasks):
        ray = self.ray
        fn = ray.remote(run_one)
        remote = fn.options(**self._options(self.rcfg.task_gpus), max_retries=0)
        pending = collections.deque(tasks)
        # ref -> [task, started or None]; close() cancels what is left. Up to QUEUED_PER_SLOT assets a
        # slot wait queued in Ray, so a freed worker starts its next one without a round trip to this
        # loop; a queued asset's clock starts when a slot frees (submission order is Ray's order).
        inflight: dict = self._inflight
        capacity = self._capacity()
        while pending or inflight:
            # queued tasks wait in Ray only where Ray's resources hold them back; under --workers the driver does
            depth = capacity * (1 if self.slots_limited_by == "workers" else 1 + QUEUED_PER_SLOT)
            while pending and len(inflight) < depth:
                t = pending.popleft()
                inflight[remote.remote(t, self.memory_mb)] = [t, None]
            self._start_clocks(capacity)
            refs = list(inflight)
            ready, rest = ray.wait(refs, num_returns=1, timeout=POLL_S)
            if ready and rest:
                more, _ = ray.wait(rest, num_returns=len(rest), timeout=0)
                ready += more
            outs = []
            for ref in ready:
                t, started = inflight.pop(ref)
                outs.append(self._get(t, ref, started if started is not None else time.monotonic()))
                if self._measure(outs[-1]):  # later tasks reserve what this stage's assets measured
                    remote = fn.options(**self._options(self.rcfg.task_gpus), max_retries=0)
                    capacity = self._capacity()
            self._start_clocks(capacity)
            yield from outs
            now = time.monotonic()
            for ref, (t, started) in list(inflight.items()):
                if started is not None and now - started > self.timeout_s:
                    ray.cancel(ref, force=True)
                    del inflight[ref]
                    out = self._failed(t, "timeout", f"no result after runner.timeout_s={self.timeout_s:g} s", started)
                    _drop(_stderr_of(t))
                    yield out
        if self._memory_limit is not None:
            self._say_memory()

    def _start_clocks(self, capacity: int) -> None:
        """Start the clocks of the oldest queued assets while fewer than ``capacity`` run."""
        now = time.monotonic()
        running = sum(1 for v in self._inflight.values() if v[1] is not None)
        for v in self._inflight.values():
            if running >= capacity:
                break
            if v[1] is None:
                v[1] = now
                running += 1

    def _replace(self, a: _Actor, pending: collections.deque, head_done: bool) -> None:
        """Kill an actor, put its queued (not started) assets back, start another.
        ``head_done``: the running asset's outcome is already taken off the queue."""
        for t, _ in reversed(list(a.queue)[0 if head_done else 1 :]):
            pending.appendleft(t)
        a.queue.clear()
        try:
            self.ray.kill(a.handle, no_restart=True)
        except Exception:  # noqa: BLE001 - already dead
            pass
        self.actors[self.actors.index(a)] = self._new_actor()
        self._info["actors_replaced"] = self._info.get("actors_replaced", 0) + 1

    def _run_actors(self, tasks):
        ray = self.ray
        pending = collections.deque(tasks)
        depth = max(1, int(self.rcfg.max_in_flight))
        while pending or any(a.queue for a in self.actors):
            # a replacement actor takes work once it has started (its check done)
            for a in self.actors:
                if a.facts is None:
                    done, _ = ray.wait([a.ready_ref], timeout=0)
                    if done:
                        try:
                            a.facts = ray.get(a.ready_ref)
                        except ray.exceptions.RayError as exc:
                            raise Unavailable(f"a replacement Ray actor could not start: {exc}") from exc
                        if a.facts.get("unavailable"):
                            raise Unavailable(f"on Ray node {a.facts.get('host', '?')}: {a.facts['unavailable']}")
                if a.facts is None:
                    continue
                while pending and len(a.queue) < depth:
                    t = pending.popleft()
                    if not a.queue:
                        a.started = time.monotonic()
                    a.queue.append((t, a.handle.run.remote(t)))
            heads = {a.queue[0][1]: a for a in self.actors if a.queue}
            if not heads:
                time.sleep(POLL_S)
                continue
            ready, _ = ray.wait(list(heads), num_returns=1, timeout=POLL_S)
            for ref in ready:
                a = heads[ref]
                t, _ = a.queue.popleft()
                started = a.started
                a.started = time.monotonic()
                try:
                    out = ray.get(ref)
                except ray.exceptions.RayError as exc:
                    out = self._failure(t, exc, started)
                    if isinstance(exc, ray.exceptions.RayActorError):
                        self._replace(a, pending, head_done=True)
                _drop(_stderr_of(t))
                yield out
            now = time.monotonic()
            for a in list(self.actors):
                if a.queue and now - a.started > self.timeout_s:
                    t, _ = a.queue[0]
                    why = f"no result after runner.timeout_s={self.timeout_s:g} s"
                    out = self._failed(t, "timeout", why, a.started)
                    _drop(_stderr_of(t))
                    self._replace(a, pending, head_done=False)
                    yield out

    # --------------------------------------------------------------- closing
    def info(self) -> dict:
        """Facts for the run record: Ray version, cluster, slots, actors and their model loads."""
        if not self.accelerated and self.slots is not None:
            if self.slots != self._info.get("task_slots", self.slots):
                self._info.setdefault("task_slots_at_start", self._info["task_slots"])
            self._info.update(
                task_slots=self.slots,
                slots_limited_by=self.slots_limited_by,
                task_memory_mb=round(self.reserve_mb),
                measured_peak_mb=self.measured_mb,
            )
        return dict(self._info)

    def close(self) -> None:
        for ref in list(self._inflight):
            try:
                self.ray.cancel(ref, force=True)
            except Exception:  # noqa: BLE001 - finished meanwhile
                pass
        self._inflight.clear()
        if self.actors:
            loads = []
            for a in self.actors:
                try:
                    loads.append(self.ray.get(a.handle.model_loads.remote(), timeout=30))
                except Exception:  # noqa: BLE001 - a dead actor loads nothing more
                    loads.append(None)
            self._info["model_loads"] = loads
            for a in self.actors:
                try:
                    self.ray.kill(a.handle, no_restart=True)
                except Exception:  # noqa: BLE001
                    pass
            self.actors = []
        self._drop_token()

    def _drop_token(self) -> None:
        """Remove the shared-folder token file (a bucket check writes none: each node removes its probe)."""
        if self.token is not None and self.token[1]:
            _drop(self.token[0])
        self.token = None


def _stderr_of(task: Task) -> str:
    """Where a task's worker sends its stderr, for the driver to read the tail of a crash: beside its
    artifacts on the shared folder; '' for a task that uploads its pack (``Task.dest``), whose stderr
    file lies on its own node (its tail is in the row's warnings; a crash's stays in Ray's worker log)."""
    return "" if task.dest else task.out_dir + ".stderr"


def _node_name(facts: dict) -> str:
    """A node as the errors name it: its host and the head of Ray's node id (one host may run several)."""
    node = str(facts.get("node_id") or "")[:12]
    return f"{facts.get('host', '?')} (node {node})" if node else str(facts.get("host", "?"))
