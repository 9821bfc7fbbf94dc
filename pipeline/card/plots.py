"""The card's figures, drawn with matplotlib (Agg, no display needed).

Every figure takes plain rows (dicts) and writes one PNG; the same files are
linked from ``card.md`` and shown on ``index.html``.

* ``histograms.png`` — normalized volume, normalized area (stacked per
  family), cross-check error on a log axis (it spans decades).
* ``volume_area.png`` — volume against area per family, with the
  isoperimetric bound (a ball: ``A = (36 pi V^2)^(1/3)``) no solid crosses.
* ``reasons.png`` — rejected and failed assets per reason, coloured by stage.
"""

from __future__ import annotations

import collections
import io
from pathlib import Path

import numpy as np

from manifests import io as mio

#: Figure width and height, inches, and resolution.
FIG_DPI = 100
#: Bins of the label histograms.
BINS = 24
#: Cross-check errors below this are drawn at it (a log axis has no 0).
XERR_FLOOR = 1e-6
#: More families than this: the smallest are drawn together as "other".
MAX_FAMILIES = 12
PLOT_FILES = ("histograms.png", "volume_area.png", "reasons.png")


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def family_colors(families) -> dict[str, tuple]:
    """A stable colour per family (sorted names on tab10 / tab20)."""
    plt = _plt()
    names = sorted(set(families))
    cmap = plt.get_cmap("tab10" if len(names) <= 10 else "tab20")
    return {n: cmap(i % cmap.N) for i, n in enumerate(names)}


def _group(rows: list[dict], key: str) -> dict[str, np.ndarray]:
    """Finite values of ``key`` per family; the smallest families merged into "other"."""
    groups = collections.defaultdict(list)
    for r in rows:
        v = r.get(key)
        if v is not None and np.isfinite(v):
            groups[r.get("family") or "?"].append(float(v))
    if len(groups) > MAX_FAMILIES:
        keep = sorted(groups, key=lambda g: -len(groups[g]))[: MAX_FAMILIES - 1]
        other = [v for g, vs in groups.items() if g not in keep for v in vs]
        groups = {g: groups[g] for g in keep} | {"other": other}
    return {g: np.asarray(v) for g, v in sorted(groups.items())}


def _save(fig, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=FIG_DPI)
    _plt().close(fig)
    mio.atomic_write_bytes(path, buf.getvalue())


def _empty(ax, text="no data") -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="0.4")


def histograms(rows: list[dict], path: Path) -> None:
    """Normalized volume, area and cross-check error of ok metrics rows.

    ``rows``: dicts with ``family``, ``volume``, ``area``, ``volume_rel_diff``.
    """
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6), layout="constrained")
    specs = (
        ("volume", "normalized volume V / D³", False),
        ("area", "normalized area A / D²", False),
        ("volume_rel_diff", "cross-check |V_ray − V| / V", True),
    )
    colors = family_colors(r.get("family") or "?" for r in rows)
    for ax, (key, label, log) in zip(axes, specs, strict=False):
        groups = _group(rows, key)
        vals = np.concatenate(list(groups.values())) if groups else np.zeros(0)
        ax.set_xlabel(label)
        ax.set_ylabel("assets")
        if len(vals) == 0:
            _empty(ax)
            continue
        if log:
            groups = {g: np.maximum(v, XERR_FLOOR) for g, v in groups.items()}
            lo, hi = np.log10(max(vals.min(), XERR_FLOOR)), np.log10(max(vals.max(), XERR_FLOOR))
            edges = np.logspace(lo - 0.05, max(hi, lo + 1e-3) + 0.05, BINS + 1)
            ax.set_xscale("log")
        else:
            lo, hi = float(vals.min()), float(vals.max())
            pad = max(hi - lo, abs(hi) * 1e-3, 1e-9) * 0.03
            edges = np.linspace(lo - pad, hi + pad, BINS + 1)
        names = list(groups)
        ax.hist(
            [groups[g] for g in names],
            bins=edges,
            stacked=True,
            label=names,
            color=[colors.get(g, "0.5") for g in names],
        )
        ax.set_title(f"{label.split(' ')[1] if not log else 'cross-check error'} (n={len(vals)})", fontsize=10)
        ax.yaxis.get_major_locator().set_params(integer=True)
    handles, names = axes[0].get_legend_handles_labels()
    if handles and len(names) > 1:
        fig.legend(handles, names, loc="outside right upper", fontsize=8, title="family")
    _save(fig, path)


def volume_area(rows: list[dict], path: Path) -> None:
    """Scatter of normalized volume against area per family, with the ball's bound."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 4.6), layout="constrained")
    colors = family_colors(r.get("family") or "?" for r in rows)
    by = collections.defaultdict(list)
    for r in rows:
        if r.get("volume") is not None and r.get("area") is not None:
            by[r.get("family") or "?"].append((r["volume"], r["area"]))
    ax.set_xlabel("normalized volume V / D³")
    ax.set_ylabel("normalized area A / D²")
    if not by:
        _empty(ax)
    else:
        for fam, pts in sorted(by.items()):
            p = np.asarray(pts)
            ax.scatter(p[:, 0], p[:, 1], s=14, alpha=0.8, label=f"{fam} ({len(p)})", color=colors.get(fam, "0.5"))
        vmax = max(v for pts in by.values() for v, _ in pts)
        v = np.linspace(0, max(vmax, 1e-6) * 1.05, 200)
        ax.plot(v, (36 * np.pi * v**2) ** (1 / 3), color="0.3", lw=1, ls="--", label="ball (least area)")
        ax.set_xlim(left=0)
        ax.set_ylim(bottom=0)
        ax.legend(fontsize=8, loc="lower right")
    ax.set_title(f"volume against area (n={sum(len(p) for p in by.values())})", fontsize=10)
    ax.grid(alpha=0.3)
    _save(fig, path)


def confidence(values: np.ndarray, backend: str, path: Path) -> None:
    """Histogram of point confidences (a strided subset of every ok sample's cloud)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 3.6), layout="constrained")
    ax.set_xlabel(f"point confidence ({backend})")
    ax.set_ylabel("points")
    if len(values) == 0:
        _empty(ax)
    else:
        ax.hist(values, bins=BINS, color="tab:blue")
    ax.set_title(f"point confidence (n={len(values)})", fontsize=10)
    _save(fig, path)


def reasons(counts: list[tuple[str, str, int]], path: Path) -> None:
    """Bar chart of (stage, reason, assets) for rejected and failed rows."""
    plt = _plt()
    counts = sorted(counts, key=lambda c: -c[2])
    fig, ax = plt.subplots(figsize=(7, max(2.0, 0.8 + 0.32 * len(counts))), layout="constrained")
    ax.set_xlabel("assets")
    if not counts:
        _empty(ax, "nothing rejected or failed")
        ax.set_yticks([])
    else:
        stages = list(dict.fromkeys(c[0] for c in counts))
        cmap = plt.get_cmap("tab10")
        col = {s: cmap(i % 10) for i, s in enumerate(stages)}
        y = np.arange(len(counts))[::-1]
        ax.barh(y, [c[2] for c in counts], color=[col[c[0]] for c in counts])
        ax.set_yticks(y, [f"{c[0]}: {c[1]}" for c in counts], fontsize=8)
        for yi, c in zip(y, counts, strict=False):
            ax.text(c[2], yi, f" {c[2]}", va="center", fontsize=8)
        ax.xaxis.get_major_locator().set_params(integer=True)
        ax.set_xlim(right=max(c[2] for c in counts) * 1.15 + 0.5)
        handles = [plt.Rectangle((0, 0), 1, 1, color=col[s]) for s in stages]
        ax.legend(handles, stages, fontsize=8, title="stage", loc="lower right")
    ax.set_title("rejected and failed assets by reason", fontsize=10)
    _save(fig, path)
