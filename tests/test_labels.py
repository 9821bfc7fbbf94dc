"""Labels that state their uncertainty, the sheet policy, the retired area_mismatch, and the
shared kits against the definition's Monte-Carlo volume (issue 20)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

pytest.importorskip("igl", reason="libigl (pip install libigl) computes the generalized winding number")

from cases import cases
from geom_helpers import run_chain

from stages import metrics, watertight
from stages.base import Rejected
from stages.geometry import winding

CASES = cases()
#: An ok label may be at most this far from the definition's Monte-Carlo volume (the issue's 1%).
LABEL_TOL = 0.01
#: Monte-Carlo points of the independent check in these tests, and its standard errors allowed on top.
MC_POINTS = 400_000
MC_SIGMAS = 3.0
#: Share of a kit's checked ok labels whose error must lie within their stated uncertainty (calibration).
CALIBRATION_SHARE = 0.95
#: Assets per kit checked by default (the first ones by name whose chain is fast); all with VOLSURF_ALL_KITS=1.
KIT_SAMPLE = 2


def _plain_mc(mesh: trimesh.Trimesh, n: int, seed: int) -> tuple[float, float]:
    """The definition's volume by plain sampling of the box (oriented source, sheets set aside)."""
    osrc, _ = winding.oriented_source(mesh.vertices, mesh.faces, sheets=True)
    return winding.monte_carlo_volume(osrc.vertices, osrc.faces, n, np.random.default_rng(seed))


def test_closed_input_states_zero_uncertainty_and_is_untouched(tmp_path):
    s = CASES["sphere"]["mesh"]
    out = run_chain(s, tmp_path)
    m = out["metrics"]
    assert out["watertight"]["tier"] == "closed"
    assert m["volume_raw"] == pytest.approx(float(s.volume), rel=1e-12)  # dV = 0
    assert m["volume_uncertainty"] == 0.0 and m["area_uncertainty"] == 0.0


def test_open_input_uncertainty_covers_its_error(tmp_path):
    """A sphere cut by a non-planar cut (the remesh tier): the stated uncertainty is positive, small,
    and the label's distance to the definition's own Monte-Carlo volume lies within it."""
    s = CASES["sphere"]["mesh"]
    c = s.triangles_center
    cut = s.copy()
    cut.update_faces(~((c[:, 0] > 0.55) & (c[:, 2] > 0.55)))
    cut.remove_unreferenced_vertices()
    out = run_chain(cut, tmp_path)
    m = out["metrics"]
    assert out["watertight"]["solid_method"] == "winding"
    assert 0.0 < m["volume_uncertainty"] < LABEL_TOL
    assert m["area_uncertainty"] is not None and 0.0 <= m["area_uncertainty"] < 0.05
    ref, se = _plain_mc(cut, MC_POINTS, 11)
    assert abs(m["volume_raw"] - ref) <= m["volume_uncertainty"] * m["volume_raw"] + MC_SIGMAS * se


def test_repair_tier_is_checked_against_the_definition(tmp_path):
    out = run_chain(CASES["box_open_top"]["mesh"], tmp_path)
    m = out["metrics"]
    assert out["watertight"]["tier"] == "repair"
    assert m["volume_gwn"] is not None and m["ray_method"] != "gwn"  # rays still compared, the definition beside
    assert m["volume_uncertainty"] < LABEL_TOL


def _flag_on_box(flag_size: float) -> trimesh.Trimesh:
    box = trimesh.creation.box([0.2, 0.2, 0.2])
    flag = trimesh.Trimesh(
        [[0.1, 0, 0], [0.1 + flag_size, 0.0, 0.0], [0.1 + flag_size, 0.05, flag_size], [0.1, 0, flag_size]],
        [[0, 1, 2], [0, 2, 3]],
    )
    return trimesh.util.concatenate([box, flag])


def test_sheet_share_policy(tmp_path):
    """A box with a flag: labelled while the flag is a small share of the surface, rejected ``sheets``
    (the share recorded) once it carries most of it; the threshold moves the line."""
    small, big = _flag_on_box(0.1), _flag_on_box(1.2)
    cols = run_chain(small, tmp_path / "s", upto="watertight")["watertight"]
    assert 0.0 < cols["sheet_area_share"] < watertight.WatertightConfig().max_sheet_share
    with pytest.raises(Rejected) as exc:
        run_chain(big, tmp_path / "b", upto="watertight")
    assert exc.value.reason == "sheets"
    assert exc.value.columns["sheet_area_share"] > watertight.WatertightConfig().max_sheet_share
    cols = run_chain(
        big, tmp_path / "b2", upto="watertight", watertight=watertight.WatertightConfig(max_sheet_share=1.0)
    )["watertight"]
    assert cols["volume_out"] == pytest.approx(0.008, rel=1e-6)


def test_doubled_sheet_is_caught_by_volume_and_area_states_its_excess(tmp_path):
    """area_mismatch is retired: a one-sided square 'watertighted' into a slab fails the volume check,
    and its area excess is in the row as area_uncertainty (about 1/2: half the slab's area stands for no
    source face)."""
    from test_winding import _metrics_on

    sheet = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]])
    slab = trimesh.creation.box([1.0, 1.0, 0.004])
    slab.apply_translation([0.5, 0.5, 0.0])
    with pytest.raises(Rejected) as exc:
        _metrics_on(sheet, slab, tmp_path / "slab", {"tier": "remesh", "solid_method": "parity"})
    assert exc.value.reason == "crosscheck_mismatch"
    assert exc.value.columns["area_uncertainty"] == pytest.approx(0.5, abs=0.03)
    assert "max_area_gain" not in metrics.MetricsConfig.__dataclass_fields__


# ------------------------------------------------------------------ the shared kits


def _kit_assets(shared: Path) -> list[tuple[str, Path]]:
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from bench.kits import kits

    everything = os.environ.get("VOLSURF_ALL_KITS") == "1"
    out = []
    for kit, paths in kits(shared).items():
        small = sorted(paths, key=lambda p: p.stat().st_size)  # the smallest files: the fast ones
        out += [(kit, p) for p in (paths if everything else small[:KIT_SAMPLE])]
    return out


@pytest.fixture
def kit_root() -> Path:
    """../shared/meshes beside the repository (conftest's), or $VOLSURF_SHARED_MESHES (a worktree)."""
    from conftest import SHARED_MESHES

    root = Path(os.environ.get("VOLSURF_SHARED_MESHES", SHARED_MESHES))
    if not root.is_dir():
        pytest.skip("../shared/meshes not present (tests with real third-party meshes skip)")
    return root


def _check_kits(assets, tmp_path, reference) -> dict[str, list[bool]]:
    """Every ok label within LABEL_TOL of ``reference(mesh, path)`` (volume, standard error) plus MC_SIGMAS
    standard errors, and within its stated uncertainty on CALIBRATION_SHARE of each kit's labels."""
    from bench.kits import load

    per_kit: dict[str, list[bool]] = {}
    errors: dict[str, list[float]] = {}
    wrong = []
    for i, (kit, p) in enumerate(assets):
        mesh = load(p)
        try:
            m = run_chain(mesh, tmp_path / str(i))["metrics"]
        except Rejected:
            continue
        ref, se = reference(mesh, p)
        err = abs(m["volume_raw"] - ref)
        errors.setdefault(kit, []).append(err / ref)
        if err > LABEL_TOL * ref + MC_SIGMAS * se:
            wrong.append(f"{kit}/{p.name}: {m['volume_raw']:.6g} vs {ref:.6g} +- {se:.2g} ({err / ref:.2%} off)")
        bound = m["volume_uncertainty"] * m["volume_raw"] + MC_SIGMAS * se
        per_kit.setdefault(kit, []).append(err <= bound)
        if err > bound:  # a miss, named (pytest -s shows it)
            print(f"outside: {kit}/{p.name}: {err / ref:.3%} off, stated {bound / m['volume_raw']:.3%}")
    for kit, within in per_kit.items():  # the figures (pytest -s shows them; a failure shows them anyway)
        print(
            f"{kit}: {len(within)} ok labels checked, max |V/V_ref - 1| {max(errors[kit]):.3%}, "
            f"within their stated uncertainty {sum(within)}/{len(within)} ({np.mean(within):.0%})"
        )
    assert not wrong, wrong
    for kit, within in per_kit.items():
        if len(within) >= 1 / (1 - CALIBRATION_SHARE):  # the share means something only on enough labels
            assert np.mean(within) >= CALIBRATION_SHARE, (kit, within)
        else:
            assert sum(not w for w in within) <= 1, (kit, within)
    return per_kit


def test_kit_labels_within_one_percent_of_the_definition(kit_root, tmp_path):
    """Every ok label of the checked assets of every kit lies within 1% of a plain Monte-Carlo
    estimate of the definition (libigl's winding number, plus its standard errors), and within its
    stated uncertainty on CALIBRATION_SHARE of them per kit. By default KIT_SAMPLE assets per kit;
    VOLSURF_ALL_KITS=1 checks all; the long test below checks all against 2M points."""
    assets = _kit_assets(kit_root)
    if not assets:
        pytest.skip("no kits under ../shared/meshes")
    seeds = {p: i for i, (_, p) in enumerate(assets)}
    _check_kits(assets, tmp_path, lambda mesh, p: _plain_mc(mesh, MC_POINTS, seeds[p]))


#: The issue's reference: plain Monte Carlo with this many points (libigl), on every shared kit asset.
MC2M_POINTS = 2_000_000
#: Set to a comma-separated list of kits (``objaverse_like/kenney-furniture``) to run the 2M check on those
#: only; the seeds stay each asset's own in the full list, so a kit's figures are the full run's.
KITS_ENV = "VOLSURF_KITS"


@pytest.mark.long
def test_every_kit_asset_within_one_percent_of_the_2m_point_reference(kit_root, tmp_path):
    """The acceptance check on every asset of every kit: no ok label more than 1% (plus 3 standard
    errors) from a 2M-point plain Monte Carlo of the definition (libigl's winding number of the
    oriented source, sheets aside), and calibration per kit."""
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from bench.kits import kits

    assets = [(k, p) for k, ps in kits(kit_root).items() for p in ps]
    if not assets:
        pytest.skip("no kits under ../shared/meshes")
    seeds = {p: 1000 + i for i, (_, p) in enumerate(assets)}
    only = [k for k in os.environ.get(KITS_ENV, "").split(",") if k]
    unknown = sorted(set(only) - {k for k, _ in assets})
    assert not unknown, f"{KITS_ENV}: no kit {unknown}; the kits are {sorted({k for k, _ in assets})}"
    if only:
        assets = [(k, p) for k, p in assets if k in only]
    per_kit = _check_kits(assets, tmp_path, lambda mesh, p: _plain_mc(mesh, MC2M_POINTS, seeds[p]))
    assert len(per_kit) >= (len(only) if only else 6)


def test_export_keeps_and_filters_the_uncertainty():
    from pipeline.config import ExportConfig
    from pipeline.export import table as ex

    assert {"volume_uncertainty", "area_uncertainty"} <= set(ex.SCHEMA.names)
    cfg = ExportConfig()
    assert not ex._too_uncertain({"volume_uncertainty": 0.2, "area_uncertainty": 0.0}, cfg.max_label_uncertainty)
    assert ex._too_uncertain({"volume_uncertainty": 0.004, "area_uncertainty": 0.02}, 0.01)
    assert not ex._too_uncertain({"volume_uncertainty": 0.004, "area_uncertainty": 0.009}, 0.01)
    assert ex._too_uncertain({}, 0.01) and not ex._too_uncertain({}, cfg.max_label_uncertainty)


def test_a_label_less_sure_than_one_percent_is_rejected(tmp_path):
    """The cut sphere's stated uncertainty is real: a bound below it rejects crosscheck_mismatch."""
    s = CASES["sphere"]["mesh"]
    c = s.triangles_center
    cut = s.copy()
    cut.update_faces(~((c[:, 0] > 0.55) & (c[:, 2] > 0.55)))
    cut.remove_unreferenced_vertices()
    u = run_chain(cut, tmp_path / "a")["metrics"]["volume_uncertainty"]
    with pytest.raises(Rejected) as exc:
        run_chain(cut, tmp_path / "b", metrics=metrics.MetricsConfig(max_volume_uncertainty=u / 2))
    assert exc.value.reason == "crosscheck_mismatch" and exc.value.columns["volume_uncertainty"] == pytest.approx(u)
