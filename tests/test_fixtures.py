"""The CI fixture comparison passes on a fresh build and fails on a perturbed golden."""

from __future__ import annotations

import json
import shutil

import make_fixtures as fixtures
import numpy as np
import pytest
from PIL import Image


@pytest.fixture(scope="module")
def measured(tmp_path_factory):
    runners = fixtures.generate(tmp_path_factory.mktemp("fx"), workers=0)
    return fixtures.measure(runners)


def test_fresh_build_matches_goldens(measured):
    values, thumbs = measured
    assert fixtures.compare(values, thumbs) == []
    assert {v["domain"] for v in values.values()} == {"primitives", "corals"}


def test_perturbed_golden_value_fails(measured, tmp_path):
    values, thumbs = measured
    golden = tmp_path / "golden"
    shutil.copytree(fixtures.GOLDEN, golden)
    data = json.loads((golden / "fixtures.json").read_text())
    a = sorted(data)[0]
    data[a]["volume"] *= 1 + 1e-4
    (golden / "fixtures.json").write_text(json.dumps(data))
    problems = fixtures.compare(values, thumbs, golden)
    assert len(problems) == 1 and a in problems[0] and "volume" in problems[0]


def test_perturbed_golden_image_fails(measured, tmp_path):
    values, thumbs = measured
    golden = tmp_path / "golden"
    shutil.copytree(fixtures.GOLDEN, golden)
    a = sorted(thumbs)[0]
    img = np.asarray(Image.open(golden / "thumbs" / f"{a}.png")).copy()
    img[:, : img.shape[1] // 2] = 0  # half the object gone
    Image.fromarray(img).save(golden / "thumbs" / f"{a}.png")
    problems = fixtures.compare(values, thumbs, golden)
    assert len(problems) == 1 and "view 0 differs" in problems[0]
