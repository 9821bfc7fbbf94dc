"""The procedural coral generator: every family closed, measurable and seeded."""

from __future__ import annotations

import collections

import numpy as np
import pytest

from stages import artifacts as art
from stages.generators import corals
from stages.geometry.raycast import ray_volume

#: The issue's bound: signed volume equals the ray-cast estimate within 1%.
RAY_REL_TOL = 0.01


def build(family: str, seed: int):
    return corals.build({"family": family, "seed": seed, "scale": 1.0, "stretch": [1.0, 1.0, 1.0]})


@pytest.mark.parametrize("family", corals.FAMILIES)
def test_family_is_closed_one_body_and_measurable(family):
    m = build(family, 3)
    assert m.is_watertight and m.is_winding_consistent
    assert m.body_count == 1  # marching-cubes specks are dropped: the largest body is the coral
    assert m.volume > 0
    axes, _ = ray_volume(m)
    assert np.median([a.winding for a in axes]) == pytest.approx(m.volume, rel=RAY_REL_TOL)
    assert np.median([a.parity for a in axes]) == pytest.approx(m.volume, rel=RAY_REL_TOL)
    colors = np.asarray(m.visual.vertex_colors)
    assert colors.shape == (len(m.vertices), 4) and len(np.unique(colors[:, :3], axis=0)) > 10  # coloured, varied


@pytest.mark.parametrize("family", corals.FAMILIES)
def test_family_is_deterministic_and_seed_dependent(family):
    a, b, c = build(family, 11), build(family, 11), build(family, 12)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
    assert len(a.faces) != len(c.faces) or not np.allclose(a.vertices, c.vertices)
    assert a.volume != pytest.approx(c.volume, rel=1e-6)


def test_family_weights_and_scale():
    fams = collections.Counter(corals.draw_params(42, i)["family"] for i in range(400))
    assert "fan" not in fams and len(fams) == len(corals.FAMILIES) - 1  # fan on request only
    only = collections.Counter(corals.draw_params(42, i, {"fan": 1.0, "star": 1.0})["family"] for i in range(100))
    assert set(only) == {"fan", "star"}
    p = corals.draw_params(7, 3)
    m = corals.build(p)
    base = corals.build({**p, "scale": 1.0, "stretch": [1.0, 1.0, 1.0]})
    assert m.volume == pytest.approx(base.volume * p["scale"] ** 3 * np.prod(p["stretch"]), rel=1e-9)


def test_corals_domain_ingests_families(tmp_path):
    from pipeline.config import load_domain
    from pipeline.registry import STAGES
    from pipeline.runner import Runner, RunOptions

    cfg = load_domain("corals", STAGES, ("ingest.count=6",))
    assert cfg.stages["render"].preset == "corals" and cfg.stages["render"].width == 1024
    r = Runner(cfg, tmp_path, options=RunOptions(workers=0, quiet=True))
    r.run(["ingest", "watertight", "normalize", "metrics"])
    rows = r.current_rows("ingest").values()
    assert all(x["status"] == "ok" and x["family"] in corals.FAMILIES and x["generator"] == "corals" for x in rows)
    assert art.read_mesh_colors(r.root / next(iter(rows))["artifacts"][0]).shape[1] == 4
    assert all(m["status"] == "ok" and m["watertight_tier"] == "closed" for m in r.current_rows("metrics").values())
