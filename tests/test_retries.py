"""Capped retries across runs (attempts, gave_up, --retry-failed, --only) and ``volsurf failures``."""

from __future__ import annotations

import shlex

from helpers import glob_rows, runner
from typer.testing import CliRunner

from pipeline.report import failures, status


def _crasher(rows):
    return next(r for r in rows if r["status"] != "ok")


def test_an_always_crashing_asset_gives_up_after_max_attempts(probe_preset, tmp_path):
    preset = probe_preset(count=4, runner="max_attempts = 3\n", probe="crash = [2]\n")
    out = tmp_path / "out"
    for attempt in (1, 2, 3):
        r = runner(preset, out, workers=1)
        r.run(["ingest", "probe"])
        assert r.results["probe"].counts["failed"] == 1  # tried again on each run
        row = _crasher(glob_rows(r.manifest_dir("probe")))
        assert row["attempts"] == attempt
        assert row["reason"] == ("gave_up" if attempt == 3 else "worker_crashed")
    assert row["error"].startswith("after 3 attempts (runner.max_attempts), last: worker_crashed:")
    assert all(x["attempts"] == 1 for x in glob_rows(r.manifest_dir("probe")) if x["status"] == "ok")
    # it stays given up: not tried, not pending
    r4 = runner(preset, out, workers=1)
    r4.run(["ingest", "probe"])
    assert sum(r4.results["probe"].counts.values()) == 0 and r4.results["probe"].skipped == 4
    probe_status = next(s for s in status(r4) if s.stage == "probe")
    assert (probe_status.failed, probe_status.pending, probe_status.reasons) == (1, 0, [("gave_up", 1)])
    (group,) = failures(r4)
    assert (group.stage, group.reason, group.attempts) == ("probe", "gave_up", [3])
    assert dict(group.last_reasons) == {"worker_crashed": 1}
    # --retry-failed tries it once more (and it gives up again)
    r5 = runner(preset, out, workers=1, retry_failed=True)
    r5.run(["probe"])
    assert r5.results["probe"].counts["failed"] == 1
    row = _crasher(glob_rows(r5.manifest_dir("probe")))
    assert (row["attempts"], row["reason"]) == (4, "gave_up")
    # a config change is a new key: attempts start again
    r6 = runner(preset, out, ["probe.factor=3.0"], workers=1)
    r6.run(["probe"])
    row = _crasher(glob_rows(r6.manifest_dir("probe")))
    assert (row["attempts"], row["reason"]) == (1, "worker_crashed")


def test_failures_command_and_its_reproducing_command(tmp_path):
    from pipeline.cli import app

    cli = CliRunner()
    base = ["--domain", "primitives", "--out", str(tmp_path), "--set", "ingest.count=3"]
    # a 1 ms budget: every ingest times out in the worker pool
    res = cli.invoke(
        app, ["ingest", "-q", "-w", "1", *base, "--set", "runner.timeout_s=0.001", "--set", "runner.max_attempts=1"]
    )
    assert res.exit_code == 0, res.output
    res = cli.invoke(app, ["failures", *base])
    assert res.exit_code == 0, res.output
    assert "ingest: gave_up — 3 asset(s), attempts up to 1 (last tries: timeout 3)" in res.output
    assert "runner.timeout_s=0.001" in res.output  # the stderr/error tail
    line = next(ln for ln in res.output.splitlines() if ln.strip().startswith("reproduce: "))
    cmd = shlex.split(line.split("reproduce: ", 1)[1])
    assert cmd[:2] == ["volsurf", "ingest"] and cmd[-4:-2] == ["--only", cmd[-3]] and cmd[-2:] == ["--workers", "0"]
    # the reproducing command runs that one asset in this process (no timeout there), though it gave up
    res = cli.invoke(app, [*cmd[1:], "-q"])
    assert res.exit_code == 0, res.output
    res = cli.invoke(app, ["failures", *base])
    assert "2 asset(s)" in res.output and cmd[-3] not in res.output
