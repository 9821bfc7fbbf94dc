"""The procedural coral generator: every family closed, measurable and seeded."""

from __future__ import annotations

import collections
import functools

import numpy as np
import pytest

from stages import artifacts as art
from stages.generators import corals
from stages.geometry.raycast import ray_volume

#: The issue's bound: signed volume equals the ray-cast estimate within 1%.
RAY_REL_TOL = 0.01


def build(family: str, seed: int):
    return corals.build({"family": family, "seed": seed, "scale": 1.0, "stretch": [1.0, 1.0, 1.0]})


@functools.cache
def built(family: str, seed: int):
    """:func:`build`, once per (family, seed) for the tests that only read the mesh."""
    return build(family, seed)


@pytest.mark.parametrize("family", corals.FAMILIES)
def test_family_is_closed_one_body_and_measurable(family):
    m = built(family, 3)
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


# ------------------------------------------------------------------ appearance (Infinigen's coral shader)
#: Appearances drawn to check the shader's distributions, and the tolerance on a share of them.
COLOR_DRAWS = 4000
SHARE_TOL = 0.03
#: Rendered corals: at most this share of object pixels saturated (white) or black in a view,
#: the object's chroma-weighted mean hue within HUE_TOL of the mesh's own colours, and a luminance
#: coefficient of variation (surface detail: shading and the noise mix) of at least DETAIL_CV_MIN.
RENDER_SAT_MAX = 0.05
RENDER_BLACK_MAX = 0.05
HUE_TOL = 0.06
DETAIL_CV_MIN = 0.25
#: Rec. 709 luma weights.
LUMA = np.array([0.2126, 0.7152, 0.0722])


def _hue_mean(rgb: np.ndarray) -> float:
    """Chroma-weighted circular mean hue in [0, 1) of RGB rows (n, 3)."""
    import colorsys

    rgb = np.asarray(rgb, float)
    h = np.array([colorsys.rgb_to_hsv(*c)[0] for c in rgb])
    w = rgb.max(1) - rgb.min(1)
    z = np.sum(w * np.exp(2j * np.pi * h))
    return float(np.angle(z) / (2 * np.pi) % 1.0)


def _hue_dist(a: float, b: float) -> float:
    return abs((a - b + 0.5) % 1.0 - 0.5)


def test_colours_are_drawn_as_infinigens_shader():
    from stages.generators import coral_colors as cc

    apps = [cc.draw(np.random.default_rng([s, corals.APPEARANCE_STREAM])) for s in range(COLOR_DRAWS)]
    base = np.array([a["base_hue"] for a in apps])
    # a quarter uniform on the circle, the rest uniform in [-0.2, 0.3): half the circle holds 7/8
    assert ((base >= 0.8) | (base < 0.3)).mean() == pytest.approx(0.75 + 0.25 * 0.5, abs=SHARE_TOL)
    assert ((base >= 0.3) & (base < 0.55)).mean() == pytest.approx(0.25 * 0.25, abs=SHARE_TOL)
    for a in apps[:500]:
        hsv = a["hsv"]
        assert [hsv["dark"][2], hsv["bright"][2], hsv["light"][2]] == [0.1, 0.2, 0.4]
        assert 0.5 <= hsv["dark"][1] <= 0.7 and 0.7 <= hsv["bright"][1] <= 0.9 and 0.2 <= hsv["light"][1] <= 0.4
        assert hsv["dark"][0] == a["base_hue"]
        assert 0.05 <= _hue_dist(hsv["bright"][0], a["base_hue"]) <= 0.1
        assert _hue_dist(hsv["light"][0], a["base_hue"]) <= 0.2
        assert 10 <= a["ramp_scale"] <= 20 and 10 <= a["mix_scale"] <= 20 and 0.3 <= a["light_threshold"] <= 0.4


@pytest.mark.parametrize("family", ["brain", "table"])
def test_vertex_colours_are_the_linear_mix(family):
    m = build(family, 5)
    app = m.metadata["appearance"]
    lin = np.asarray(m.visual.vertex_colors)[:, :3] / 255.0
    v = lin.max(1)
    # V of the ramp runs from the dark 0.1 to the bright 0.2; the light colour (0.4) mixes in patches
    assert v.max() <= 0.4 + 1 / 255 and np.percentile(v, 5) >= 0.1 - 2 / 255
    assert 0.1 <= np.median(v) <= 0.25
    assert 0.01 < (v > 0.22).mean() < 0.6  # the light patches: present, not everywhere
    assert _hue_dist(_hue_mean(lin), app["base_hue"]) < 0.15
    # the ingest row's record
    cols = corals.row_columns(m)
    assert cols["colors_hsv"][:3] == app["hsv"]["dark"] and len(cols["colors_rgb"]) == 9
    assert max(cols["colors_rgb"]) <= 0.4 + 1e-12


@pytest.mark.parametrize("family", corals.FAMILIES)
def test_rendered_corals_keep_their_colour_and_detail(family):
    """Colour statistics of the corals preset's render (the paper's lights): not white, not black, the
    coral's own hue, and surface detail; rendered at a small size, two views."""
    from pipeline.config import load_domain
    from pipeline.registry import STAGES
    from stages import render
    from stages.geometry.sphere import minimum_sphere

    cfg = load_domain("corals", STAGES, ("render.views=2", "render.width=256", "render.height=192")).stages["render"]
    m = built(family, 3)
    c, rad, _ = minimum_sphere(np.asarray(m.vertices), 0)
    cols = np.asarray(m.visual.vertex_colors)[:, :3]
    pieces = [((m.vertices - c) / (2 * rad), m.faces, {"kind": "vertex_color", "colors": cols}, m.vertex_normals)]
    rng = np.random.default_rng(0)
    cams, light = render.sample_cameras(cfg, rng), render.sample_lighting(cfg, rng)
    r = render.Renderer(pieces, light, cfg.width, cfg.height, cfg.opacity)
    try:
        for cam in cams:
            rgb, mask, _ = r.render(cam)
            f = render.view_flags(rgb, mask, cfg.min_coverage)
            assert f["saturated_share"] <= RENDER_SAT_MAX and f["black_share"] <= RENDER_BLACK_MAX
            obj = rgb[mask].astype(float) / 255.0
            assert _hue_dist(_hue_mean(obj), _hue_mean(cols / 255.0)) < HUE_TOL
            lum = obj @ LUMA
            assert lum.std() / lum.mean() >= DETAIL_CV_MIN
    finally:
        r.close()
