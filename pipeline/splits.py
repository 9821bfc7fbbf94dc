"""Train / validation / test splits with exact counts, by seed, by group.

Assets are the unit (every sample of an asset lands in the asset's split);
``group_by`` makes a larger unit (a coral family, a scan's subject) so that
near-duplicates never straddle splits.

Algorithm (deterministic, independent of row order):

1. Target counts: ``share * N`` assets per split, rounded by largest
   remainder (ties in split order), so every target is within one asset of
   its share and the targets sum to N.
2. Groups are ordered by size (largest first), ties by a hash of
   ``(seed, group)``; each goes to the split with the largest remaining
   deficit (target minus assets so far) among the splits with a positive
   share, ties in split order.

Without groups every split gets exactly its target. With groups a split
can miss its target by less than the largest group's size.
"""

from __future__ import annotations

import hashlib
import math

from pipeline.errors import SplitError

#: The paper's default: 80/20 train/validation, no test split.
DEFAULT_SHARES = {"train": 0.8, "val": 0.2, "test": 0.0}
#: Shares must sum to 1 within this.
SHARE_SUM_TOL = 1e-6


def check_shares(shares: dict) -> dict[str, float]:
    """The shares as floats, in their given order; raises SplitError when invalid."""
    if not shares:
        raise SplitError("export.shares is empty: give e.g. {train = 0.8, val = 0.2, test = 0.0}")
    out = {}
    for name, v in shares.items():
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0:
            raise SplitError(f"export.shares = {dict(shares)!r}: share {name!r} = {v!r} must be a number >= 0")
        out[str(name)] = float(v)
    total = sum(out.values())
    if abs(total - 1.0) > SHARE_SUM_TOL:
        raise SplitError(f"export.shares = {out!r}: the shares sum to {total:g}, not 1")
    return out


def target_counts(n: int, shares: dict[str, float]) -> dict[str, int]:
    """Counts per split summing to ``n``, each within one of ``share * n``."""
    raw = {k: v * n for k, v in shares.items()}
    counts = {k: math.floor(r) for k, r in raw.items()}
    left = n - sum(counts.values())
    order = sorted(shares, key=lambda k: (-(raw[k] - counts[k]), list(shares).index(k)))
    for k in order[:left]:
        counts[k] += 1
    return counts


def _hash(seed: int, key: str) -> int:
    return int.from_bytes(hashlib.sha256(f"{seed}/{key}".encode()).digest()[:8], "big")


def assign(assets: dict[str, str | None], shares: dict, seed: int) -> dict[str, str]:
    """Split of every asset.

    Parameters
    ----------
    assets : dict of asset id to group key
      ``None`` puts the asset in a group of its own.
    shares : dict of split name to share
    seed : int
    """
    shares = check_shares(shares)
    groups: dict[str, list[str]] = {}
    for a, g in assets.items():
        groups.setdefault(f"asset:{a}" if g is None else f"group:{g}", []).append(a)
    target = target_counts(len(assets), shares)
    have = dict.fromkeys(shares, 0)
    live = [k for k, v in shares.items() if v > 0]
    out: dict[str, str] = {}
    for g in sorted(groups, key=lambda g: (-len(groups[g]), _hash(seed, g), g)):
        best = max(live, key=lambda k: (target[k] - have[k], -live.index(k)))
        have[best] += len(groups[g])
        for a in groups[g]:
            out[a] = best
    return out
