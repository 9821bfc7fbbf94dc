"""How many assets the Ray engine runs at once: per node the fewest of its CPUs, GPUs and Ray memory over a
task's reservation, the reservation measured from the stage's own assets, capped by ``--workers``; and the
one note that says when memory, not CPUs, is the limit. A mixin of :class:`pipeline.executors.ray.RayExecutor`
(it reads the executor's ``ray``, ``rcfg``, ``memory_mb``, ``workers`` and measurement state)."""

from __future__ import annotations

import math

from pipeline.errors import ClusterError
from pipeline.executors.base import Outcome

#: Memory a CPU-stage task reserves in Ray's scheduler before any asset of its stage was measured (MiB).
DEFAULT_TASK_MEMORY_MB = 1024
#: A measured reservation: this times the largest peak resident memory of the stage's assets so far.
MEASURED_MARGIN = 1.25
#: A measured reservation shrinks (and the slots are counted again) only by more than this share; it grows at once.
REMEASURE_SHARE = 0.1
#: The memory note suggests a task_memory_mb that lifts the limit only when it is at least this (MiB).
MIN_SUGGESTED_MB = 256


class RaySlots:
    """The resource side of the Ray executor (see the module docstring)."""

    def _nodes(self) -> list[dict]:
        return [n for n in self.ray.nodes() if n.get("Alive") and n.get("Resources", {}).get("CPU", 0) > 0]

    def _actor_gpus(self) -> float:
        total = self.ray.cluster_resources().get("GPU", 0.0)
        return float(self.rcfg.gpus_per_actor) if total > 0 else 0.0

    def _check_fits(self, accelerated: bool) -> None:
        nodes = self._nodes()
        if not nodes:
            raise ClusterError(
                "the Ray cluster has no alive node with CPUs: start workers with `ray start --address HEAD:6379`"
            )

        def most(resource_name: str) -> float:
            return max(n["Resources"].get(resource_name, 0.0) for n in nodes)

        if accelerated:  # a model actor reserves its cap
            need_mem, what = self.memory_mb * 2**20, f"runner.memory_mb={self.memory_mb}"
        else:
            need_mem, what = self.reserve_mb * 2**20, f"a task's reservation of {self.reserve_mb:.0f} MiB"
            what += " (--set runner.ray.task_memory_mb=N)"
        if need_mem > 0 and need_mem > most("memory"):
            raise ClusterError(
                f"{what} is more than any Ray node offers ({most('memory') / 2**20:.0f} MiB of Ray's "
                "memory resource): lower it, or start Ray with more memory free"
            )
        cpus = self.rcfg.num_cpus
        if cpus > most("CPU"):
            raise ClusterError(
                f"runner.ray.num_cpus={cpus:g} is more than any Ray node has ({most('CPU'):g}): lower it"
            )
        gpus = self._actor_gpus() if accelerated else self.rcfg.task_gpus
        if gpus > most("GPU") and (not accelerated or gpus > 0):
            which = "gpus_per_actor" if accelerated else "task_gpus"
            raise ClusterError(f"runner.ray.{which}={gpus:g} is more than any Ray node has ({most('GPU'):g}): lower it")

    def _reservation(self) -> float:
        """MiB a CPU-stage task reserves: ``runner.ray.task_memory_mb``, else the measured need (else
        the default), never more than the cap ``runner.memory_mb`` the worker enforces."""
        if self.rcfg.task_memory_mb > 0:
            return float(self.rcfg.task_memory_mb)
        mb = DEFAULT_TASK_MEMORY_MB if self.measured_mb is None else math.ceil(self.measured_mb * MEASURED_MARGIN)
        return float(min(mb, self.memory_mb)) if self.memory_mb > 0 else float(mb)

    def _reservation_source(self) -> str:
        if self.rcfg.task_memory_mb > 0:
            return "set by runner.ray.task_memory_mb"
        if self.measured_mb is None:
            return "the default before any asset of the stage is measured"
        return f"{MEASURED_MARGIN:g} x the largest peak measured, {self.measured_mb:.0f} MiB"

    def _measure(self, out: Outcome) -> bool:
        """Take a finished task's peak memory into the stage's reservation; True when it changed. A failed
        asset is not measured (one that blew the cap would make every later task reserve the cap)."""
        if self.rcfg.task_memory_mb > 0 or not out.peak_rss_mb or out.status == "failed":
            return False
        self.measured_mb = max(self.measured_mb or 0.0, float(out.peak_rss_mb))
        new = self._reservation()
        if new == self.reserve_mb or self.reserve_mb - REMEASURE_SHARE * self.reserve_mb <= new < self.reserve_mb:
            return False  # a reservation grows at once, shrinks by steps
        self.reserve_mb = new
        return True

    def _options(self, gpus: float, memory_mb: float | None = None) -> dict:
        """Ray resources of a CPU-stage task (``memory_mb`` None) or a model actor (its cap, as before)."""
        opts = {"num_cpus": self.rcfg.num_cpus, "num_gpus": gpus}
        mb = self.reserve_mb if memory_mb is None else memory_mb
        if mb > 0:
            opts["memory"] = int(mb * 2**20)
        return opts

    def _capacity(self) -> int:
        """Tasks the cluster runs at once: per node, the fewest of its CPUs, GPUs and memory over a
        task's reservation, summed, then at most ``--workers``. Says once when memory is the limit."""
        need = {"CPU": float(self.rcfg.num_cpus), "GPU": float(self.rcfg.task_gpus), "memory": self.reserve_mb * 2**20}
        by = {"CPU": 0, "GPU": 0, "memory": 0}
        slots = 0
        for n in self._nodes():
            res = n.get("Resources", {})
            fit = {k: int(res.get(k, 0.0) / v + 1e-9) for k, v in need.items() if v > 0}
            slots += min(fit.values())
            for k, v in fit.items():
                by[k] += v
        unlimited = min((v for k, v in by.items() if k != "memory" and need[k] > 0), default=by["memory"])
        limited_by = min((k for k in by if need[k] > 0), key=lambda k: (by[k], k == "memory"))
        slots = max(1, slots)
        if self.workers is not None and self.workers < slots:
            slots, limited_by = self.workers, "workers"
        self.slots, self.slots_limited_by = slots, limited_by.lower()
        self._memory_limit = None
        if limited_by == "memory" and slots < min(unlimited, self.workers or unlimited):
            want = min(unlimited, self.workers or unlimited)
            nodes = [n["Resources"] for n in self._nodes()]
            # the reservation at which every node fits a task per CPU
            fits_mb = (
                min(r.get("memory", 0.0) / max(1, int(r.get("CPU", 0.0) / need["CPU"])) for r in nodes) / 2**20
                if need["CPU"] > 0
                else 0.0
            )
            self._memory_limit = (slots, want, sum(r.get("memory", 0.0) for r in nodes) / 2**20, int(fits_mb))
            if self.rcfg.task_memory_mb > 0 or self.measured_mb is not None:
                self._say_memory()  # else said at the stage's end if measuring does not lift the limit
        return slots

    def _say_memory(self) -> None:
        """The note that memory, not CPUs, limits the slots: the numbers and the settings to change."""
        slots, want, total, fits = self._memory_limit
        lower = (
            f"--set runner.ray.task_memory_mb={fits} gives {want}"
            if fits >= MIN_SUGGESTED_MB
            else "--set runner.ray.task_memory_mb=N lowers it"
        )
        self.notes.setdefault(
            "memory_slots",
            (
                f"Ray's memory limits stage {self.stage_name} to {slots} task(s) at a time, not {want}: each task "
                f"reserves {self.reserve_mb:.0f} MiB ({self._reservation_source()}) of the {total:.0f} MiB of memory "
                f"the cluster offers (Ray counts about 70% of what was free when a node started). {lower} (the "
                f"per-asset cap runner.memory_mb={self.memory_mb} is enforced in the worker either way); or start "
                "Ray with more memory free (ray start --memory BYTES)."
            ),
        )
