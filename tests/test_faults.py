"""Faults while a run writes: a full disk, a read-only output, SIGTERM mid-render, kill -9 during ``card``.

Each test checks the fault's own promise (a plain message naming the folder, the run record closed, no
attempt charged, finished work kept, the card old or new) and then that a rerun after the fault gives
the rows a clean run gives.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import trimesh
from card_data import OVERRIDES, card_copy, cli_args, make_runner, write_sources
from helpers import asset_folders

REPO = Path(__file__).resolve().parent.parent
#: Size of the tmpfs the full-disk test writes to (bytes): room for about two of its assets.
SMALL_DISK = 1 << 20
#: Row columns a rerun must reproduce exactly (run ids, times and durations differ by nature).
SAME = ("asset_id", "status", "reason", "key", "artifacts")
#: Seconds a stopped command may take to exit after SIGTERM.
STOP_S = 60


def volsurf(*args: str, timeout: float = 300, **kw) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run(
        [sys.executable, "-m", "pipeline.cli", *args], capture_output=True, text=True, env=env, timeout=timeout, **kw
    )


def rows(out: Path, stage: str = "ingest") -> dict[str, tuple]:
    parts = sorted((out / "generic" / "manifests" / stage).glob("part-*.parquet"))
    got = [r for p in parts for r in pq.read_table(p).to_pylist()]
    return {r["asset_id"]: tuple(r[c] if c != "artifacts" else tuple(r[c]) for c in SAME) for r in got}


def run_records(out: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((out / "generic" / "runs").glob("*.json"))]


@pytest.fixture
def tmpfs(tmp_path):
    """A mounted tmpfs of ``SMALL_DISK`` bytes (skipped where mounting is not allowed)."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    proc = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={SMALL_DISK}", "tmpfs", str(mnt)], capture_output=True, text=True
    )
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root, as in CI): {proc.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def remount(mnt: Path, opts: str) -> None:
    subprocess.run(["mount", "-o", f"remount,{opts}", str(mnt)], check=True)


def meshes(src: Path, n: int = 6, level: int = 4) -> Path:
    """``n`` distinct meshes of about 300 kB each (OBJ), so a 1 MB disk fills after two (``level`` 5: 700 kB,
    about 0.2 s of ingest each, time to change the output under a run)."""
    src.mkdir()
    for i in range(n):
        m = trimesh.creation.icosphere(level)
        m.apply_translation([i, 0, 0])
        m.export(src / f"ball{i}.obj")
    return src


def ingest(src: Path, out: Path) -> subprocess.CompletedProcess:
    return volsurf(
        "ingest", "--domain", "generic", "--source", str(src), "--out", str(out), "--workers", "1", "--quiet"
    )


def test_full_disk_stops_the_run_charges_nothing_and_a_rerun_is_clean(tmpfs, tmp_path):
    src = meshes(tmp_path / "src")
    clean = tmp_path / "clean"
    assert ingest(src, clean).returncode == 0
    for _ in range(2):  # a rerun on the still-full disk must not burn the assets' attempts either
        proc = ingest(src, tmpfs)
        terminal = proc.stdout + proc.stderr
        assert proc.returncode == 2, terminal
        assert "Traceback" not in terminal, terminal
        assert "disk is full" in terminal and str(tmpfs) in terminal and "MB free" in terminal, terminal
        got = rows(tmpfs)
        assert got and all(r[1] == "ok" for r in got.values()), got  # only finished assets, no failed row
        assert set(got.items()) <= set(rows(clean).items())
        assert all(r["status"] in ("failed", "finished") for r in run_records(tmpfs))
        assert run_records(tmpfs)[-1]["status"] == "failed" or len(run_records(tmpfs)) == 1
    remount(tmpfs, "size=64m")
    proc = ingest(src, tmpfs)
    assert proc.returncode == 0, proc.stderr
    assert rows(tmpfs) == rows(clean)
    assert "running" not in [r["status"] for r in run_records(tmpfs)]


def test_read_only_output_is_a_plain_message_and_a_rerun_is_clean(tmpfs, tmp_path):
    src = meshes(tmp_path / "src", 2)
    remount(tmpfs, "size=64m")
    assert ingest(src, tmpfs).returncode == 0
    before = rows(tmpfs)
    records = run_records(tmpfs)
    remount(tmpfs, "ro")
    try:
        proc = volsurf(
            "ingest",
            "--domain",
            "generic",
            "--source",
            str(src),
            "--out",
            str(tmpfs),
            "--workers",
            "1",
            "--quiet",
            "--force",
        )
    finally:
        remount(tmpfs, "rw")
    terminal = proc.stdout + proc.stderr
    assert proc.returncode == 2, terminal
    assert "Traceback" not in terminal and str(tmpfs) in terminal and "Read-only" in terminal, terminal
    assert run_records(tmpfs) == records  # nothing written, nothing left at "running"
    assert ingest(src, tmpfs).returncode == 0
    assert rows(tmpfs) == before


@pytest.mark.long  # 16 s; a read-only output at the start stays in the default suite
def test_output_turned_read_only_mid_run_charges_nothing_and_a_rerun_is_clean(tmpfs, tmp_path):
    """The output becomes read-only once the first asset is placed: the worker's next write (or the
    runner's rename or flush) gets EROFS; the run stops with the plain message, no asset gets a row for
    it, and the record it could not close is closed ``failed`` by the rerun, whose rows are a clean run's."""
    src = meshes(tmp_path / "src", 10, level=5)
    clean = tmp_path / "clean"
    assert ingest(src, clean).returncode == 0
    remount(tmpfs, "size=64m")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cmd = ["ingest", "--domain", "generic", "--source", str(src), "--out", str(tmpfs), "--workers", "1", "--quiet"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "pipeline.cli", *cmd], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    art = tmpfs / "generic" / "artifacts" / "ingest"
    stacked = False
    try:
        placed = lambda: art.is_dir() and any(not p.name.startswith(".") for p in art.iterdir())  # noqa: E731
        _wait_for(lambda: proc.poll() is not None or placed(), 240, "a first placed asset")
        assert proc.poll() is None, proc.communicate()
        # a read-only mount over the output: every write from now on gets EROFS (a plain remount,ro is
        # refused while the run holds its log open, so the same tree is mounted again, read-only, on top)
        subprocess.run(["mount", "--bind", str(tmpfs), str(tmpfs)], check=True)
        stacked = True
        subprocess.run(["mount", "-o", "remount,bind,ro", str(tmpfs)], check=True)
        stdout, stderr = proc.communicate(timeout=STOP_S)
    finally:
        if proc.poll() is None:
            proc.kill()
        if stacked:
            subprocess.run(["umount", str(tmpfs)], check=True)  # the top mount: writable again
    terminal = stdout + stderr
    assert proc.returncode == 2, terminal
    assert "Traceback" not in terminal, terminal
    assert "read-only" in terminal and str(tmpfs) in terminal and "no asset was charged" in terminal, terminal
    got = rows(tmpfs)  # none: the rows of the assets placed before the fault could not be flushed either
    assert set(got.items()) <= set(rows(clean).items()) and len(got) < len(rows(clean)), got  # no failed row
    assert any(not p.name.startswith(".") for p in art.iterdir())  # stopped mid-run, an asset placed
    log = next((tmpfs / "generic" / "runs").glob("*.log")).read_text()
    assert "stopped" in log and "Read-only file system" in log, log
    (stuck,) = run_records(tmpfs)
    assert stuck["status"] == "running"  # nothing could close it on a read-only output
    assert ingest(src, tmpfs).returncode == 0
    assert rows(tmpfs) == rows(clean)
    parts = sorted((tmpfs / "generic" / "manifests" / "ingest").glob("part-*.parquet"))
    assert {r["attempts"] for p in parts for r in pq.read_table(p).to_pylist()} == {1}  # no attempt charged
    first, second = run_records(tmpfs)
    assert (first["run_id"], first["status"], first["closed_by"]) == (stuck["run_id"], "failed", second["run_id"])
    assert second["status"] == "finished"


#: The user the permission test runs the CLI as (nobody), whom chmod stops as it does not stop root.
OTHER_UID = 65534


@pytest.mark.long  # 25 s: three CLI runs; the read-only test above covers the same stop in the default suite
def test_output_made_unwritable_mid_run_closes_the_record_failed(tmp_path):
    """chmod takes the write permission away once the first asset is placed (EACCES, as a user other
    than root sees it): the run stops with a plain message, its record is closed ``failed`` and no asset
    is charged; the rerun, writable again, gives a clean run's rows."""
    import shutil
    import tempfile

    if os.geteuid() != 0 or shutil.which("setpriv") is None:
        pytest.skip("needs root and setpriv (to run the CLI as a user whom chmod stops; root ignores it)")
    src = meshes(tmp_path / "src", 10, level=5)
    clean = tmp_path / "clean"
    assert ingest(src, clean).returncode == 0
    base = Path(tempfile.mkdtemp(prefix="volsurf-denied-", dir="/tmp"))  # pytest's tmp_path is root's alone
    try:
        base.chmod(0o755)
        shutil.copytree(src, base / "src")
        out = base / "out"
        out.mkdir()
        os.chown(out, OTHER_UID, OTHER_UID)
        env = {**os.environ, "PYTHONPATH": str(REPO), "HOME": str(out), "PYTHONDONTWRITEBYTECODE": "1"}
        cmd = [
            *("setpriv", f"--reuid={OTHER_UID}", f"--regid={OTHER_UID}", "--clear-groups"),
            # in-process (--workers 0: the same write path): a pool's resource tracker dies at start under
            # setpriv here, before any task
            *(sys.executable, "-m", "pipeline.cli", "ingest", "--domain", "generic", "--workers", "0", "--quiet"),
            *("--source", str(base / "src"), "--out", str(out)),
        ]
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        art = out / "generic" / "artifacts" / "ingest"
        try:
            placed = lambda: art.is_dir() and any(not p.name.startswith(".") for p in art.iterdir())  # noqa: E731
            _wait_for(lambda: proc.poll() is not None or placed(), 240, "a first placed asset")
            assert proc.poll() is None, proc.communicate()
            art.chmod(0o555)
            stdout, stderr = proc.communicate(timeout=STOP_S)
        finally:
            if proc.poll() is None:
                proc.kill()
            art.chmod(0o755)
        terminal = stdout + stderr
        assert proc.returncode == 2, terminal
        assert "Traceback" not in terminal, terminal
        assert "permission denied" in terminal and str(art) in terminal and "no asset was charged" in terminal
        got = rows(out)
        assert 0 < len(got) < len(rows(clean)), got  # stopped mid-run
        assert set(got.items()) <= set(rows(clean).items())  # only finished assets, no failed row
        (record,) = run_records(out)
        assert record["status"] == "failed" and record["ended_at"], record
        rerun = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
        assert rerun.returncode == 0, rerun.stderr
        assert rows(out) == rows(clean)
        parts = sorted((out / "generic" / "manifests" / "ingest").glob("part-*.parquet"))
        assert {r["attempts"] for p in parts for r in pq.read_table(p).to_pylist()} == {1}  # none charged
    finally:
        shutil.rmtree(base, ignore_errors=True)


def _wait_for(cond, timeout: float, what: str):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if cond():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.mark.long  # a long acceptance run (13-32 s here): VOLSURF_LONG=1 runs it
def test_sigterm_mid_render_keeps_finished_renders_and_closes_the_run(tmp_path):
    src = write_sources(tmp_path / "src")
    out = tmp_path / "data"
    make_runner(out, src).run(["ingest", "watertight", "normalize", "metrics", "segment", "sfm"])
    args = [*cli_args(out, src), "--set", "render.views=12", "--workers", "1", "--quiet"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "pipeline.cli", "render", *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    art = out / "generic" / "artifacts" / "render"
    try:
        _wait_for(
            lambda: (
                proc.poll() is not None or (art.is_dir() and any(not p.name.startswith(".") for p in art.iterdir()))
            ),
            240,
            "a first finished render",
        )
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGTERM)
        _stdout, stderr = proc.communicate(timeout=STOP_S)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, stderr
    assert "Traceback" not in stderr, stderr
    placed = {p.name for p in asset_folders(art)}  # folders or packs: either layout
    kept = rows(out, "render")
    # every render placed before the signal (it came the moment the first one was) has its row
    assert placed and placed == {a for a, r in kept.items() if r[1] == "ok"}, (placed, kept)
    assert run_records(out)[-1]["status"] == "interrupted"
    assert volsurf("render", *args).returncode == 0
    after = rows(out, "render")
    assert volsurf("render", *args, "--force").returncode == 0  # a clean run of the same stage
    clean = rows(out, "render")
    assert {a: r[1:4] for a, r in after.items()} == {a: r[1:4] for a, r in clean.items()}


def _card_state(card: Path) -> dict[str, int]:
    return {os.path.relpath(p, card): p.stat().st_ino for p in card.rglob("*") if p.is_file()}


@pytest.mark.long  # a long acceptance run (13-32 s here): VOLSURF_LONG=1 runs it
def test_kill_during_card_leaves_the_old_card_or_the_new(tiny_dataset, tmp_path):
    ds = card_copy(tiny_dataset, tmp_path)
    _, src, _ = tiny_dataset
    out = ds.root.parent
    args = ["card", "--domain", "generic", "--out", str(out), "--source", str(src)]
    for o in OVERRIDES:
        args += ["--set", o]
    assert volsurf(*args).returncode == 0
    card = ds.root / "card"
    old = _card_state(card)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    for delay in (0.0, 0.5, 2.0):  # killed at different moments of the write
        proc = subprocess.Popen(
            [sys.executable, "-m", "pipeline.cli", *args], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        try:
            _wait_for(
                lambda proc=proc: any(ds.root.glob(".card-new-*")) or proc.poll() is not None, 120, "the new card"
            )
            time.sleep(delay)
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
        now = _card_state(card)
        md_new = now.get("card.md") != old.get("card.md")
        data_new = now.get("data/summary.js") != old.get("data/summary.js")
        assert md_new == data_new, "a mixed card: one of card.md and the page data is new, the other old"
        if not md_new:
            assert now == old
        old = now
    assert volsurf(*args).returncode == 0
    assert not list(ds.root.glob(".card-*"))
    assert (card / "card.md").is_file() and (card / "index.html").is_file()
