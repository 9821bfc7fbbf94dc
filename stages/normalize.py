"""Stage ``normalize``: outlier-filtered exact minimum-sphere normalization.

Statistical outlier removal on the watertight mesh's vertices: the mean and
standard deviation come from a seeded random subset of
``normalize.outlier_subset`` vertices (50,000, as in the paper); a vertex is
dropped when it lies more than ``outlier_sigma`` standard deviations from the
mean (``axis``: along any coordinate, the paper's reading; ``radial``: in
distance from the mean; ``none``). The filter is applied to every vertex, so
the sphere encloses all kept vertices, not only the subset's.

Then the exact minimum bounding sphere of the kept vertices (or, for the
paper's supplement comparisons, the AABB, PCA-OBB or minimum-OBB half
extent), and the transform::

    x' = (x - center) * scale,    scale = 1 / (2 * radius)

so the sphere's diameter is exactly 1. Applied to the watertight mesh by
``metrics`` and to the textured source by ``render``. No artifacts: the
transform is in the row.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from manifests.schemas import vec3
from stages import artifacts as art
from stages.base import Rejected, Stage, StageResult, check_config, option
from stages.geometry.sphere import minimum_sphere
from stages.lazy import lazy

trimesh = lazy("trimesh")

METHODS = ("sphere", "aabb", "pca_obb", "min_obb")


@dataclass(frozen=True)
class NormalizeConfig:
    method: str = option(
        "sphere", "Scale reference: sphere (exact minimum bounding sphere), aabb, pca_obb or min_obb.", choices=METHODS
    )
    outlier_method: str = option(
        "axis",
        "Outlier rule: axis (any coordinate beyond sigma), radial (distance from the mean) or none.",
        choices=("axis", "radial", "none"),
    )
    outlier_sigma: float = option(3.0, "Drop vertices more than this many standard deviations from the mean.")
    outlier_subset: int = option(
        50_000, "Vertices sampled (seeded, without replacement) to estimate mean and deviation."
    )

    def __post_init__(self):
        check_config(self, "normalize", outlier_sigma=(1e-6, None), outlier_subset=(1, None))


FIELDS = [
    pa.field("normalization", pa.string()),
    pa.field("center", vec3()),
    pa.field("radius", pa.float64()),
    pa.field("scale", pa.float64()),
    pa.field("outlier_method", pa.string()),
    pa.field("outlier_sigma", pa.float64()),
    pa.field("outlier_subset", pa.int64()),
    pa.field("vertices_dropped", pa.int64()),
    pa.field("dropped_share", pa.float64()),
    pa.field("support_points", pa.int32()),
    pa.field("max_kept_norm", pa.float64()),
    pa.field("max_norm", pa.float64()),
]


def outlier_mask(vertices: np.ndarray, method: str, sigma: float, subset: int, rng) -> tuple[np.ndarray, int]:
    """Boolean mask of kept vertices, and the subset size used for the statistics."""
    n = len(vertices)
    if method == "none" or n < 4:
        return np.ones(n, bool), 0
    idx = rng.choice(n, size=min(subset, n), replace=False)
    sample = vertices[idx]
    mean = sample.mean(axis=0)
    if method == "axis":
        std = sample.std(axis=0)
        keep = np.all(np.abs(vertices - mean) <= sigma * np.where(std > 0, std, np.inf), axis=1)
    else:
        r = np.linalg.norm(sample - mean, axis=1)
        rr = np.linalg.norm(vertices - mean, axis=1)
        keep = rr <= r.mean() + sigma * r.std() if r.std() > 0 else np.ones(n, bool)
    return keep, len(idx)


def reference(points: np.ndarray, method: str, seed: int) -> tuple[np.ndarray, float, int]:
    """(center, radius, support count) of the chosen scale reference."""
    if method == "sphere":
        c, r, support = minimum_sphere(points, seed=seed)
        return c, r, len(support)
    if method == "aabb":
        lo, hi = points.min(axis=0), points.max(axis=0)
        return (lo + hi) / 2, float((hi - lo).max() / 2), 0
    if method == "pca_obb":
        mean = points.mean(axis=0)
        _, _, vt = np.linalg.svd(points - mean, full_matrices=False)
        local = (points - mean) @ vt.T
        lo, hi = local.min(axis=0), local.max(axis=0)
        return mean + ((lo + hi) / 2) @ vt, float((hi - lo).max() / 2), 0
    if method == "min_obb":
        to_origin, extents = trimesh.bounds.oriented_bounds(points)
        center = trimesh.transform_points(np.zeros((1, 3)), np.linalg.inv(to_origin))[0]
        return center, float(np.max(extents) / 2), 0
    raise ValueError(f"unknown normalization {method!r}")


def run(inp, cfg: NormalizeConfig, rng) -> StageResult:
    v, _ = art.read_mesh(inp.artifact("watertight", art.WATERTIGHT_ARTIFACT))
    keep, nsub = outlier_mask(v, cfg.outlier_method, cfg.outlier_sigma, cfg.outlier_subset, rng)
    cols = {
        "normalization": cfg.method,
        "outlier_method": cfg.outlier_method,
        "outlier_sigma": cfg.outlier_sigma,
        "outlier_subset": nsub,
        "vertices_dropped": int((~keep).sum()),
        "dropped_share": float((~keep).mean()),
    }
    kept = v[keep]
    if len(kept) < 4:
        raise Rejected("degenerate", f"only {len(kept)} vertices left after outlier removal", cols)
    center, radius, support = reference(kept, cfg.method, int(rng.integers(1 << 31)))
    if not radius > 0:
        raise Rejected("degenerate", "zero radius", cols)
    scale = 1.0 / (2.0 * radius)
    cols.update(
        center=[float(x) for x in center],
        radius=float(radius),
        scale=float(scale),
        support_points=support,
        max_kept_norm=float(np.linalg.norm((kept - center) * scale, axis=1).max()),
        max_norm=float(np.linalg.norm((v - center) * scale, axis=1).max()),
    )
    return StageResult(columns=cols)


STAGE = Stage(
    name="normalize",
    version=1,
    needs="watertight",
    config=NormalizeConfig,
    fields=FIELDS,
    run=run,
    doc="Outlier-filtered exact minimum bounding sphere; scale so its diameter is 1.",
)
