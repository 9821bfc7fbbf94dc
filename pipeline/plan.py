"""What a stage run is given and gives back: the operational options, the plan, the counts."""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

from manifests.schemas import STATUS_FAILED, STATUS_OK, STATUS_REJECTED
from pipeline.errors import ConfigError


class FailFast(Exception):
    """Raised by ``--fail-fast`` at the first failed asset."""


@dataclass
class RunOptions:
    """Operational flags: they never change a result or a key."""

    workers: int | None = None
    limit: int | None = None
    force: bool = False
    fail_fast: bool = False
    shard: tuple[int, int] | None = None
    quiet: bool = False
    retry_failed: bool = False
    only: tuple[str, ...] | None = None

    def __post_init__(self):
        if self.workers is not None and self.workers < 0:
            raise ConfigError(f"--workers {self.workers}: must be >= 0 (0 runs in this process)")
        if self.limit is not None and self.limit < 0:
            raise ConfigError(f"--limit {self.limit}: must be >= 0 (leave it out to process every asset)")
        if self.shard is not None and not (len(self.shard) == 2 and 0 <= self.shard[0] < self.shard[1]):
            raise ConfigError(f"--shard {self.shard}: need I/N with 0 <= I < N")


@dataclass
class StageCounts:
    """What one stage run did."""

    stage: str
    inputs: int = 0
    skipped: int = 0
    counts: collections.Counter = field(default_factory=collections.Counter)
    reasons: collections.Counter = field(default_factory=collections.Counter)
    seconds: float = 0.0
    bytes: int = 0  # artifacts written by this run's ok assets
    slots: int | None = None  # tasks the executor ran at a time (None: nothing ran)
    slots_limited_by: str | None = None  # what set that number, where the executor says (cpu, memory, workers...)
    waiting: collections.Counter = field(default_factory=collections.Counter)  # upstream stage -> assets held
    passing: int = 0  # assets the stage does not apply to
    empty: str | None = None  # the first stage, when it has no rows yet

    def bytes_per_asset(self) -> float | None:
        return self.bytes / self.counts[STATUS_OK] if self.counts.get(STATUS_OK) else None

    def to_dict(self) -> dict:
        return {
            "inputs": self.inputs,
            "skipped_done": self.skipped,
            "ran": sum(self.counts.values()),
            **{s: self.counts.get(s, 0) for s in (STATUS_OK, STATUS_REJECTED, STATUS_FAILED)},
            "reasons": dict(self.reasons),
            "seconds": round(self.seconds, 3),
            "bytes": self.bytes,
            "bytes_per_asset": self.bytes_per_asset(),
            "slots": self.slots,
            "slots_limited_by": self.slots_limited_by,
            "waiting_on": dict(self.waiting),
            "passing": self.passing,
        }


def expected_cost(item) -> float:
    """An asset's seconds in the upstream stages (0 for the first stage): the
    order to submit a stage's assets in, longest first, so that no slot idles
    at the stage's end behind one late large asset (a sort by size that keeps
    the given order among equals)."""
    return float(sum(r.get("duration_s") or 0.0 for r in item.inp.rows.values()))


@dataclass
class Plan:
    """What a stage run will do: the inputs it saw and, of those, the items to run
    with their tasks and temporary artifact folders (index-aligned)."""

    stage: str
    inputs: int
    todo: list
    tasks: list
    tmps: list
