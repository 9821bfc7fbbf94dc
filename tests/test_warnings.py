"""Warnings are kept: what a stage warns and what its worker writes to stderr land in the row's ``warnings``,
for every status."""

from __future__ import annotations

import pytest
from helpers import runner

from pipeline.executors import STDERR_TAIL, add_warnings, stderr_warning


def _by_index(r) -> dict[int, dict]:
    ing = r.current_rows("ingest")
    return {int(ing[a]["source_path"].split(":")[1]): row for a, row in r.current_rows("probe").items()}


@pytest.mark.parametrize("workers", [0, 1])
def test_ok_and_rejected_rows_carry_their_warnings(probe_preset, tmp_path, workers):
    preset = probe_preset(count=3, probe="warn = [0, 2]\nreject = [2]")
    r = runner(preset, tmp_path / f"out{workers}", workers=workers)
    r.run(["ingest", "probe"])
    rows = _by_index(r)
    assert rows[0]["status"] == "ok" and rows[2]["status"] == "rejected"
    for i in (0, 2):
        assert rows[i]["warnings"][0] == f"UserWarning: probe warns about asset {i}", rows[i]
    assert rows[1]["warnings"] is None  # a quiet asset has none
    if workers:  # the worker's stderr during the task (in-process runs have no stderr of their own)
        assert rows[0]["warnings"][1:] == ["stderr: probe stderr line of asset 0"], rows[0]  # its own task's only
    # the ingest rows, which warned nothing, have the column and no warnings
    assert all(row["warnings"] is None for row in r.current_rows("ingest").values())
    # the card shows them
    from pipeline.card.summary import warning_lines

    text = "\n".join(warning_lines(r))
    assert "## Warnings" in text and "probe ok 1, probe rejected 1" in text and "probe warns about asset 2" in text


def test_warnings_are_bounded_and_drop_glog_info_lines():
    info = "I20261216 16:30:49.764822 139907551529856 bundle_adjustment.cc:46] === Global bundle adjustment ==="
    tail = stderr_warning(f"{info}\nW20261216 16:30:49.8 1 x.cc:1] a real warning\n")
    assert add_warnings(["UserWarning: one"], [*tail, "UserWarning: one"]) == [
        "UserWarning: one",
        "stderr: W20261216 16:30:49.8 1 x.cc:1] a real warning",
    ]
    assert stderr_warning(f"{info}\n") == [] and add_warnings(None, []) is None
    many = add_warnings(None, [f"warning {i} " + "x" * 100 for i in range(100)])
    assert sum(map(len, many)) <= STDERR_TAIL + 40 and many[-1] == "... (82 more warnings cut)"
    assert len(stderr_warning("y" * 10 * STDERR_TAIL)[0]) <= STDERR_TAIL
