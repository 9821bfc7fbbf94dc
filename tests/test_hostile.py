"""Hostile and broken source folders, run through the real CLI.

Every test builds a decoy tree around the source under ``tmp_path``::

    world/secret/   files a hostile source points at (MTL, PNG, buffer, "passwd")
    world/src/      the source folder handed to --source
    out/            the only place a run may write

and checks, for its class of input: the exit code, one row with a reason per
file, nothing outside ``out/`` created or changed (the whole ``tmp_path`` but
``out/`` is listed and hashed before and after), no artifact that is a hard
link to or a copy of a file outside the source, and no traceback on the
terminal.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from helpers import layout_of

from manifests import store
from stages.sources import unescape_path

REPO = Path(__file__).resolve().parent.parent
#: A unit box with texture coordinates: 8 corners, 12 triangles.
BOX = (
    "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nv 1 0 1\nv 1 1 1\nv 0 1 1\n"
    "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
    "f 1/1 3/3 2/2\nf 1/1 4/4 3/3\nf 5/1 6/2 7/3\nf 5/1 7/3 8/4\nf 1/1 2/2 6/3\nf 1/1 6/3 5/4\n"
    "f 2/1 3/2 7/3\nf 2/1 7/3 6/4\nf 3/1 4/2 8/3\nf 3/1 8/3 7/4\nf 4/1 1/2 5/3\nf 4/1 5/3 8/4\n"
)


def obj(*header: str, tag: str = "") -> str:
    """The box with header lines (``mtllib …``) and a comment making its bytes unique."""
    return f"# {tag}\n" + "".join(h + "\n" for h in header) + "usemtl m\n" + BOX


def png(path: Path, color=(200, 30, 30)) -> Path:
    from PIL import Image

    Image.new("RGB", (16, 16), color).save(path)
    return path


class World:
    """The decoy tree; ``src`` is the source, ``secret`` what it must not reach."""

    def __init__(self, tmp_path: Path):
        self.tmp = tmp_path
        self.root = tmp_path / "world"
        self.secret = self.root / "secret"
        self.src = self.root / "src"
        self.out = tmp_path / "out"
        self.secret.mkdir(parents=True)
        self.src.mkdir()
        (self.secret / "passwd").write_text("root:x:0:0:not for datasets\n")
        png(self.secret / "tex.png", (1, 2, 3))
        (self.secret / "evil.mtl").write_text("newmtl m\nKd 1 0 0\nmap_Kd tex.png\n")
        (self.secret / "data.bin").write_bytes(bytes(range(256)) * 4)
        (self.secret / "mesh.obj").write_text(obj(tag="outside mesh"))
        self.before: dict = {}

    def run(self, *args: str, cwd: Path | None = None, source: str | None = None) -> subprocess.CompletedProcess:
        cmd = [
            sys.executable,
            "-m",
            "pipeline.cli",
            "ingest",
            "--domain",
            "generic",
            "--source",
            source or str(self.src),
            "--out",
            str(self.out),
            "--workers",
            "1",
            "--quiet",
            *args,
        ]
        env = {**os.environ, "PYTHONPATH": str(REPO)}
        self.before = snapshot(self.tmp)
        return subprocess.run(
            cmd, check=False, capture_output=True, text=True, env=env, cwd=cwd or self.tmp, timeout=300
        )

    def rows(self) -> dict[str, dict]:
        parts = sorted((self.out / "generic" / "manifests" / "ingest").glob("part-*.parquet"))
        rows = [r for p in parts for r in pq.read_table(p).to_pylist()]
        return {r["source_path"]: r for r in rows}

    def check(self, proc: subprocess.CompletedProcess, code: int = 0) -> dict[str, dict]:
        """The checks every hostile run must pass; returns the rows by source path."""
        terminal = proc.stdout + proc.stderr
        assert proc.returncode == code, terminal
        assert "Traceback" not in terminal, terminal
        after = snapshot(self.tmp)
        assert after == self.before, "files outside --out were created or changed"
        outside = {}
        for p in self.root.rglob("*"):
            if p.is_file() and not p.is_symlink() and not p.resolve().is_relative_to(self.src.resolve()):
                st = p.stat()
                outside[(st.st_dev, st.st_ino)] = p
                outside[digest(p)] = p
        for a in self.out.rglob("*"):
            if a.is_symlink():
                raise AssertionError(f"artifact {a} is a symlink")
            if a.is_file():
                st = a.stat()
                assert (st.st_dev, st.st_ino) not in outside, f"{a} is a hard link to {outside[(st.st_dev, st.st_ino)]}"
                assert digest(a) not in outside, f"{a} is a copy of {outside[digest(a)]}"
                # a pack's members are artifacts too (the packed layout)
                if a.suffix == store.PACK_SUFFIX and a.parent.parent.name == store.ARTIFACTS_DIR:
                    for name in store.names(a.with_suffix("")):
                        h = hashlib.sha256(store.read_bytes(a.with_suffix("") / name)).hexdigest()
                        assert h not in outside, f"{a}: member {name} is a copy of {outside[h]}"
        rows = self.rows() if code == 0 else {}
        for row in rows.values():
            assert row["status"] in ("ok", "rejected", "failed")
            if row["status"] != "ok":
                assert row["reason"] and row["error"], row
        return rows


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def snapshot(top: Path) -> dict:
    """Every entry below ``top`` except ``out/``: its kind and content hash or link target."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(top):
        if Path(dirpath) == top and "out" in dirnames:
            dirnames.remove("out")
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            if p.is_symlink():
                out[os.fsencode(p)] = ("link", os.readlink(p))
            elif p.is_file():
                st = p.stat()
                try:
                    out[os.fsencode(p)] = ("file", digest(p))
                except PermissionError:
                    out[os.fsencode(p)] = ("file", st.st_size, st.st_mtime_ns)
            else:
                out[os.fsencode(p)] = ("dir",)
    return out


def mesh_files(src: Path) -> set[str]:
    return {
        os.path.relpath(os.path.join(d, f), src)
        for d, _, fs in os.walk(src)
        for f in fs
        if os.path.splitext(f)[1].lower() in (".obj", ".gltf", ".glb", ".ply", ".stl", ".off")
    }


def artifact_names(w: World, row: dict) -> list[str]:
    return sorted(a.split("/", 3)[3] for a in row["artifacts"])


@pytest.fixture
def world(tmp_path) -> World:
    return World(tmp_path)


def test_sidecar_references_escaping_the_root_are_dropped(world):
    s = world.src
    (s / "deep" / "er").mkdir(parents=True)
    (s / "deep" / "er" / "up.obj").write_text(obj("mtllib ../../../secret/evil.mtl", tag="up"))
    # the write attack: a name whose artifact path would leave the output folder
    (s / "deep" / "er" / "victim.obj").write_text(obj("mtllib ../../../../victim/new.mtl", tag="victim"))
    (s / "passwd.obj").write_text(obj("mtllib ../../../../../../../../etc/passwd", tag="passwd"))
    (s / "inside.mtl").write_text("newmtl m\nKd 1 0 0\nmap_Kd ../secret/tex.png\n")
    (s / "tex_up.obj").write_text(obj("mtllib inside.mtl", tag="tex up"))
    rows = world.check(world.run())
    assert set(rows) == mesh_files(s)
    for name in ("deep/er/up.obj", "deep/er/victim.obj", "passwd.obj", "tex_up.obj"):
        row = rows[name]
        assert row["status"] == "ok" and row["has_texture"] is False, row
        assert any("outside the source root" in w for w in row["warnings"]), row["warnings"]
    assert artifact_names(world, rows["deep/er/up.obj"]) == [
        "mesh.npz",
        "source/up.obj",
        "source_names.json",
        "source_sha256.json",
    ]
    assert artifact_names(world, rows["tex_up.obj"]) == [
        "mesh.npz",
        "source/inside.mtl",
        "source/tex_up.obj",
        "source_names.json",
        "source_sha256.json",
    ]
    assert not (world.tmp / "victim").exists()


def test_absolute_references(world):
    s = world.src
    (s / "abs_out.obj").write_text(obj(f"mtllib {world.secret / 'evil.mtl'}", tag="abs out"))
    (s / "etc.obj").write_text(obj("mtllib /etc/passwd", tag="etc"))
    (s / "abs.mtl").write_text(f"newmtl m\nKd 1 0 0\nmap_Kd {world.secret / 'tex.png'}\n")
    (s / "abs_tex.obj").write_text(obj("mtllib abs.mtl", tag="abs tex"))
    # an absolute name inside the source, with a relative --source: read, as the file is ours
    png(s / "good.png")
    (s / "good.mtl").write_text(f"newmtl m\nKd 1 1 1\nmap_Kd {s / 'good.png'}\n")
    (s / "abs_in.obj").write_text(obj(f"mtllib {s / 'good.mtl'}", tag="abs in"))
    rows = world.check(world.run(source="world/src", cwd=world.tmp))
    assert set(rows) == mesh_files(s)
    for name in ("abs_out.obj", "etc.obj", "abs_tex.obj"):
        assert rows[name]["status"] == "ok" and rows[name]["has_texture"] is False
        assert any("outside the source root" in w for w in rows[name]["warnings"]), rows[name]["warnings"]
    assert rows["abs_in.obj"]["has_texture"] is True
    assert artifact_names(world, rows["abs_in.obj"]) == [
        "mesh.npz",
        "source/abs_in.obj",
        "source/good.mtl",
        "source/good.png",
        "source_names.json",
        "source_sha256.json",
    ]


def test_symlinks_leaving_the_root(world):
    s = world.src
    (s / "link_tex.png").symlink_to(world.secret / "tex.png")
    (s / "m.mtl").write_text("newmtl m\nKd 1 0 0\nmap_Kd link_tex.png\n")
    (s / "tex_link.obj").write_text(obj("mtllib m.mtl", tag="tex link"))
    (s / "link.mtl").symlink_to(world.secret / "evil.mtl")
    (s / "mtl_link.obj").write_text(obj("mtllib link.mtl", tag="mtl link"))
    (s / "linked_mesh.obj").symlink_to(world.secret / "mesh.obj")
    (s / "dirlink").symlink_to(world.secret, target_is_directory=True)
    rows = world.check(world.run())
    assert set(rows) == {"tex_link.obj", "mtl_link.obj", "linked_mesh.obj"}
    assert (rows["linked_mesh.obj"]["status"], rows["linked_mesh.obj"]["reason"]) == ("rejected", "outside_source")
    assert rows["linked_mesh.obj"]["artifacts"] == []
    for name in ("tex_link.obj", "mtl_link.obj"):
        assert rows[name]["has_texture"] is False
        assert any("symlink leading outside" in w for w in rows[name]["warnings"]), rows[name]["warnings"]


def test_follow_symlinks_reads_links_but_copies(world):
    s = world.src
    (s / "linked_mesh.obj").symlink_to(world.secret / "mesh.obj")
    proc = world.run("--set", "ingest.follow_symlinks=true")
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr
    row = world.rows()["linked_mesh.obj"]
    assert row["status"] == "ok"
    copy = world.out / "generic" / row["artifacts"][[a.endswith(".obj") for a in row["artifacts"]].index(True)]
    assert store.read_bytes(copy) == (world.secret / "mesh.obj").read_bytes()
    if layout_of(copy.parent.parent) == "files":  # a pack's member is a copy by construction
        assert copy.stat().st_ino != (world.secret / "mesh.obj").stat().st_ino  # a copy, never a hard link
    assert snapshot(world.tmp) == world.before


def test_hostile_gltf(world):
    s = world.src
    good = {"asset": {"version": "2.0"}, "scenes": [{"nodes": []}], "nodes": []}
    cases = {
        "list.gltf": [1, 2, 3],
        "int_uri.gltf": {**good, "buffers": [{"uri": 7, "byteLength": 4}]},
        "null_buffers.gltf": {**good, "buffers": None},
        "uri_up.gltf": {**good, "buffers": [{"uri": "../secret/data.bin", "byteLength": 1024}]},
        "uri_abs.gltf": {**good, "buffers": [{"uri": str(world.secret / "data.bin"), "byteLength": 1024}]},
        "uri_url.gltf": {**good, "buffers": [{"uri": "http://127.0.0.1:9/x.bin", "byteLength": 1024}]},
    }
    for name, doc in cases.items():
        (s / name).write_text(json.dumps(doc))
    (s / "deep.gltf").write_text("[" * 100_000 + "]" * 100_000)
    (s / "deep_obj.gltf").write_text('{"a":' * 50_000 + "1" + "}" * 50_000)
    rows = world.check(world.run())
    assert set(rows) == mesh_files(s)
    for name in ("list.gltf", "int_uri.gltf", "null_buffers.gltf", "deep.gltf", "deep_obj.gltf"):
        assert (rows[name]["status"], rows[name]["reason"]) == ("failed", "unreadable"), rows[name]
    for name in ("uri_up.gltf", "uri_abs.gltf", "uri_url.gltf"):
        assert rows[name]["status"] in ("failed", "rejected"), rows[name]
        assert rows[name]["reason"], rows[name]
    assert any("outside the source root" in w for w in rows["uri_up.gltf"]["warnings"])


def test_non_utf8_file_name_among_good_ones(world):
    s = world.src
    (s / "good.obj").write_text(obj(tag="good"))
    raw = os.fsencode(s) + b"/caf\xe9 \\ x.obj"
    with open(raw, "w") as fh:
        fh.write(obj(tag="latin-1 name"))
    rows = world.check(world.run())
    assert set(rows) == {"good.obj", "caf\\xe9 \\\\ x.obj"}
    assert all(r["status"] == "ok" for r in rows.values())
    # the stored name gives back the exact bytes
    assert unescape_path("caf\\xe9 \\\\ x.obj") == b"caf\xe9 \\ x.obj"
    row = rows["caf\\xe9 \\\\ x.obj"]
    assert all(a.encode("utf-8") for a in row["artifacts"])
    # a rerun finds everything done
    again = world.run()
    assert again.returncode == 0 and "Traceback" not in again.stderr
    assert len(world.rows()) == 2


def test_broken_geometry_and_textures(world):
    s = world.src
    (s / "zero_index.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 0 1 2\nf 1 2 3\n")
    (s / "huge.obj").write_text("v 0 0 0\nv 1e300 0 0\nv 0 1e300 0\nv 0 0 1e300\nf 1 2 3\nf 1 3 4\nf 1 2 4\nf 2 3 4\n")
    big = png(world.tmp / "big.png")
    from PIL import Image

    Image.new("RGB", (4000, 4000), (9, 9, 9)).save(big)
    (s / "trunc.png").write_bytes(big.read_bytes()[:2000])
    big.unlink()
    (s / "trunc.mtl").write_text("newmtl m\nKd 1 1 1\nmap_Kd trunc.png\n")
    (s / "trunc.obj").write_text(obj("mtllib trunc.mtl", tag="trunc"))
    (s / "garbage.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99999999999\nend_header\n")
    rows = world.check(world.run())
    assert set(rows) == mesh_files(s)
    got = {k: (v["status"], v["reason"]) for k, v in rows.items()}
    assert got["zero_index.obj"] == ("rejected", "bad_faces")
    assert got["huge.obj"] == ("rejected", "coordinates_out_of_range")
    # a texture that does not decode is left out with a warning, never replaced by invented pixels
    assert got["trunc.obj"] == ("ok", None)
    assert rows["trunc.obj"]["has_texture"] is False
    # (its header declares 4000 x 4000 pixels in 2,000 bytes: refused before decoding)
    assert any("trunc.png" in w and "left out" in w for w in rows["trunc.obj"]["warnings"])
    assert got["garbage.ply"] == ("failed", "unreadable")


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root reads files whatever their mode")
def test_unreadable_file_is_its_own_row(world):
    s = world.src
    (s / "good.obj").write_text(obj(tag="good"))
    (s / "locked.obj").write_text(obj(tag="locked"))
    (s / "locked.obj").chmod(0)
    try:
        rows = world.check(world.run())
    finally:
        (s / "locked.obj").chmod(0o644)
    assert (rows["locked.obj"]["status"], rows["locked.obj"]["reason"]) == ("failed", "unreadable")
    assert rows["good.obj"]["status"] == "ok"


def test_preset_name_that_is_not_a_plain_name(world):
    (world.src / "good.obj").write_text(obj(tag="good"))
    preset = world.root / "evil.toml"
    preset.write_text('name = "../../escaped"\nsource = ""\n')
    proc = world.run("--domain", str(preset))
    world.check(proc, code=2)
    assert "plain name" in proc.stderr and "'name'" in proc.stderr
    assert not world.out.exists() and not (world.tmp.parent / "escaped").exists()


def test_write_link_never_overwrites_and_never_links(tmp_path):
    from stages import artifacts as art
    from stages.base import artifact_path

    root, outside, dest = tmp_path / "src", tmp_path / "outside.txt", tmp_path / "art"
    root.mkdir()
    dest.mkdir()
    (root / "in.txt").write_text("inside")
    outside.write_text("outside")
    art.write_link(dest / "in.txt", root / "in.txt", str(root.resolve()))
    assert (dest / "in.txt").stat().st_ino != (root / "in.txt").stat().st_ino  # inside too: a copy
    assert (dest / "in.txt").stat().st_nlink == 1
    (root / "in.txt").write_text("edited in place")
    assert (dest / "in.txt").read_text() == "inside"
    art.write_link(dest / "out.txt", outside, str(root.resolve()))
    assert (dest / "out.txt").stat().st_ino != outside.stat().st_ino  # outside: a copy
    assert (dest / "out.txt").read_text() == "outside"
    (dest / "taken.txt").write_text("mine")
    for src in (root / "in.txt", outside):
        with pytest.raises(FileExistsError):
            art.write_link(dest / "taken.txt", src, str(root.resolve()))
    assert (dest / "taken.txt").read_text() == "mine"
    for bad in ("../x", "/etc/x", "a/../../x", "a//b", "."):
        with pytest.raises(ValueError):
            artifact_path(dest, bad)
    (dest / "up").symlink_to(tmp_path, target_is_directory=True)
    with pytest.raises(ValueError, match="outside its folder"):
        artifact_path(dest, "up/escaped.txt")


# ------------------------------------------------ inputs that change under us (issue 23)
#: What the scan of 4,000 ``mtllib`` lines may take (seconds; it took 128 s when each line re-read the MTL).
MTLLIB_SCAN_BUDGET_S = 2.0
#: Peak resident memory of the process that scans a 2 GB file (MB; it held the whole file before).
SCAN_RSS_BUDGET_MB = 300
#: Depth of the folder tree of the recursion test (Python's default recursion limit is 1,000).
DEEP = 1100


def ingest_in_worker(item, tmp: Path, **cfg):
    """The ingest stage on ``item`` exactly as a worker runs it (artifacts written under ``tmp``)."""
    from pipeline.executors.base import Task, execute
    from pipeline.registry import stage_ref
    from stages import ingest
    from stages.base import AssetInput

    out = tmp / f"task-{item.asset_id}"
    task = Task(
        0, stage_ref(ingest.STAGE), AssetInput(item.asset_id, source=item.spec), ingest.IngestConfig(**cfg), 0, str(out)
    )
    return execute(task), out


def scanned(src: Path) -> dict:
    from stages.sources import scan_folder

    return {unescape_path(i.columns["source_path"]).decode(): i for i in scan_folder(src)}


def test_files_swapped_or_edited_after_the_scan_are_source_changed(world, tmp_path):
    s = world.src
    (s / "mesh.obj").write_text(obj(tag="mesh swapped for a link"))
    (s / "tex.mtl").write_text("newmtl m\nKd 1 1 1\nmap_Kd tex.png\n")
    png(s / "tex.png")
    (s / "textured.obj").write_text(obj("mtllib tex.mtl", tag="texture swapped for a link"))
    (s / "edited.obj").write_text(obj(tag="edited in place"))
    (s / "good.obj").write_text(obj(tag="untouched"))
    items = scanned(s)
    (s / "mesh.obj").unlink()
    (s / "mesh.obj").symlink_to(world.secret / "mesh.obj")
    (s / "tex.png").unlink()
    (s / "tex.png").symlink_to(world.secret / "tex.png")
    with open(s / "edited.obj", "r+b") as fh:  # same inode, same size, other bytes
        fh.write(b"#X")
    for name in ("mesh.obj", "textured.obj", "edited.obj"):
        outcome, out = ingest_in_worker(items[name], tmp_path)
        assert (outcome.status, outcome.reason) == ("failed", "source_changed"), (name, outcome)
        assert not out.exists() or not any(p.is_file() for p in out.rglob("*")), name
    outcome, out = ingest_in_worker(items["good.obj"], tmp_path)
    assert outcome.status == "ok"


def test_kept_source_is_a_copy_an_edit_after_ingest_does_not_reach_it(world):
    s = world.src
    (s / "box.obj").write_text(obj(tag="kept"))
    world.check(world.run())
    kept = [world.out / "generic" / a for a in world.rows()["box.obj"]["artifacts"] if a.endswith("source/box.obj")]
    assert len(kept) == 1
    before = store.read_bytes(kept[0])  # the file, or the pack's member
    if layout_of(kept[0].parent.parent) == "files":  # a pack's member is a copy by construction
        assert kept[0].stat().st_nlink == 1 and kept[0].stat().st_ino != (s / "box.obj").stat().st_ino
    with open(s / "box.obj", "r+b") as fh:  # in place: what a hard link would share
        fh.write(b"v 9 9 9\n")
    assert store.read_bytes(kept[0]) == before


def test_a_fifo_made_during_the_scan_never_blocks_it(world):
    import signal

    from stages.sources import folder

    s = world.src
    (s / "late.obj").write_text(obj(tag="becomes a fifo"))
    (s / "good.obj").write_text(obj(tag="good"))
    os.mkfifo(s / "pipe.mtl")
    (s / "reader.obj").write_text(obj("mtllib pipe.mtl", tag="names a fifo"))
    listed = folder._walk(os.path.realpath(s), False)
    (s / "late.obj").unlink()
    os.mkfifo(s / "late.obj")  # between the listing and the read

    def hung(*_):
        raise AssertionError("the scan blocked on a FIFO")

    old = signal.signal(signal.SIGALRM, hung)
    signal.alarm(20)
    try:
        items = scanned(s)
        with pytest.raises(OSError, match="not a regular file"):
            folder._file_item(os.path.realpath(s), "late.obj", folder.Refs(os.path.realpath(s), False))
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    assert ("late.obj", None) in listed
    assert "good.obj" in items and "late.obj" not in items  # a FIFO is not a mesh (the census counts it)
    assert any("pipe.mtl" in w and "not a regular file" in w for w in items["reader.obj"].spec["warnings"])


def test_thousands_of_mtllib_lines_scan_in_linear_time(world):
    import time

    s = world.src
    (s / "m.mtl").write_text("newmtl m\nKd 1 0 0\n" + "# padding\n" * 20_000 + "map_Kd t.png\n")
    png(s / "t.png")
    long_name = "n" * 60_000
    (s / "many.obj").write_text(obj(*["mtllib m.mtl"] * 4000, f"mtllib {long_name}.mtl", tag="many"))
    t0 = time.perf_counter()
    items = scanned(s)
    took = time.perf_counter() - t0
    assert took < MTLLIB_SCAN_BUDGET_S, f"scan took {took:.1f} s"
    spec = items["many.obj"].spec
    assert sorted(spec["sidecars"]) == ["m.mtl", "t.png"]
    from stages.sources.sidecars import WARNING_NAME_MAX

    assert spec["warnings"] and all(len(w) < WARNING_NAME_MAX + 100 for w in spec["warnings"])


def test_a_2gb_file_is_never_held_by_the_main_process(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for name, size in (("huge.obj", 2 << 30), ("big.gltf", 512 << 20)):  # the .gltf smaller: test time
        with open(src / name, "wb") as fh:
            fh.truncate(size)  # sparse: no disk used
    # the peak of this process's own memory (VmHWM): ru_maxrss would carry the forking parent's peak across
    # exec on Linux (a full suite's pytest process is past 1.5 GB)
    code = (
        "import re\n"
        "from stages.sources import scan_folder\n"
        f"items = scan_folder({str(src)!r})\n"
        "hwm = int(re.search(r'VmHWM:\\s+(\\d+)', open('/proc/self/status').read()).group(1))\n"
        "print(len(items), hwm // 1024)\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    assert proc.returncode == 0, proc.stderr
    n, rss_mb = map(int, proc.stdout.split())
    assert n == 2 and rss_mb < SCAN_RSS_BUDGET_MB, proc.stdout


def test_a_tree_deeper_than_the_recursion_limit_is_scanned(world, tmp_path):
    s = world.src
    deep = s
    for _ in range(DEEP):  # level by level: mkdir(parents=True) recurses once per level itself
        deep = deep / "d"
        deep.mkdir()
    try:
        (deep / "bottom.obj").write_text(obj(tag="deep"))
        (deep / "images").mkdir()
        png(deep / "images" / "a.png")  # the photo-scene walk goes all the way down too
        items = scanned(s)
        rel = "d/" * DEEP + "bottom.obj"
        assert list(items) == [rel]
        outcome, _ = ingest_in_worker(items[rel], tmp_path)
        assert outcome.status == "ok", outcome
    finally:  # pytest's own clean-up (shutil.rmtree) recurses per level: rm does not
        subprocess.run(["rm", "-rf", str(s / "d")], check=True)


def test_a_path_too_long_to_open_is_a_row(world, tmp_path):
    s = world.src
    (s / "short.obj").write_text(obj(tag="short"))
    fd = os.open(s, os.O_RDONLY)
    try:
        for _ in range(20):  # 20 x 251 bytes: past PATH_MAX, made relative to an open folder
            os.mkdir("x" * 250, dir_fd=fd)
            nfd = os.open("x" * 250, os.O_RDONLY, dir_fd=fd)
            os.close(fd)
            fd = nfd
        with open(os.open("far.obj", os.O_WRONLY | os.O_CREAT, 0o644, dir_fd=fd), "w") as fh:
            fh.write(obj(tag="far"))
    finally:
        os.close(fd)
    items = scanned(s)
    assert "short.obj" in items
    far = [k for k in items if k != "short.obj"]
    assert len(far) == 1 and len(os.fsencode(str(s / far[0]))) > 4095
    outcome, _ = ingest_in_worker(items[far[0]], tmp_path)
    assert (outcome.status, outcome.reason) == ("rejected", "path_too_long")
    assert len(outcome.error) < 400


def test_identity_keeps_every_file(world, tmp_path):
    import trimesh

    s = world.src
    trimesh.creation.box().export(s / "box.stl")
    (s / "box.obj").write_bytes((s / "box.stl").read_bytes())  # an STL misnamed .obj
    png(s / "a%5Cb.png", (10, 200, 10))
    png(s / "a\\b.png", (200, 10, 10))
    (s / "two.mtl").write_text("newmtl m\nmap_Kd a%5Cb.png\nnewmtl n\nmap_Kd a\\b.png\n")
    (s / "two.obj").write_text(obj("mtllib two.mtl", tag="two textures").replace("usemtl m\n", "usemtl m\n", 1))
    items = scanned(s)
    assert items["box.stl"].asset_id != items["box.obj"].asset_id
    outcome, out = ingest_in_worker(items["box.stl"], tmp_path)
    assert outcome.status == "ok"
    outcome, out = ingest_in_worker(items["two.obj"], tmp_path)
    assert outcome.status == "ok", outcome
    kept = sorted(p.read_bytes() for p in (out / "source").glob("a*.png"))
    assert kept == sorted([(s / "a%5Cb.png").read_bytes(), (s / "a\\b.png").read_bytes()])
    assert any("sanitized name was taken" in w for w in outcome.warnings or [])


def test_out_inside_source_is_never_scanned(world):
    from pipeline.config import load_domain
    from pipeline.dataset import Dataset
    from pipeline.registry import STAGES

    s = world.src
    (s / "box.obj").write_text(obj(tag="the only asset"))
    out = s / "out"
    kept = out / "generic" / "artifacts" / "ingest" / ("0" * 20) / "source"
    kept.mkdir(parents=True)
    (kept / "copy.obj").write_text(obj(tag="the dataset's own copy"))
    scene = out / "generic" / "artifacts" / "render" / ("1" * 20)
    (scene / "images").mkdir(parents=True)
    (scene / "masks").mkdir()
    png(scene / "images" / "v0.png")
    (s / "other_out" / "generic").mkdir(parents=True)  # another dataset folder is source like any other
    (s / "other_out" / "generic" / "x.obj").write_text(obj(tag="a user's file"))
    ds = Dataset(load_domain("generic", STAGES, (), str(s)), out)
    paths = sorted(i.columns["source_path"] for i in ds.source_items())
    assert paths == ["box.obj", "other_out/generic/x.obj"]


def _png_declaring(path: Path, width: int, height: int) -> Path:
    """A real 1 x 1 PNG whose IHDR says ``width`` x ``height`` (CRC fixed): a bomb's header, cheaply."""
    import struct
    import zlib

    png(path)
    data = path.read_bytes()
    ihdr = struct.pack(">II", width, height) + data[24:29]
    chunk = b"IHDR" + ihdr
    path.write_bytes(data[:8] + struct.pack(">I", 13) + chunk + struct.pack(">I", zlib.crc32(chunk)) + data[33:])
    return path


def _jpeg_declaring(path: Path, width: int, height: int) -> Path:
    """A real small JPEG (a few hundred bytes) whose SOF0 header says ``width`` x ``height``."""
    import struct

    from PIL import Image

    Image.new("RGB", (16, 16), (90, 90, 90)).save(path, "JPEG")
    data = bytearray(path.read_bytes())
    sof = data.index(b"\xff\xc0")
    data[sof + 5 : sof + 9] = struct.pack(">HH", height, width)
    path.write_bytes(bytes(data))
    return path


def test_texture_headers_are_checked_before_decoding(world):
    s = world.src
    _png_declaring(s / "bomb.png", 40_000, 40_000)  # 1.6 gigapixels
    _jpeg_declaring(s / "wide.jpg", 60_000, 60_000)
    _jpeg_declaring(s / "liar.jpg", 12_000, 12_000)  # ~650 bytes declaring 144 megapixels
    png(s / "fine.png")
    from PIL import Image

    Image.effect_noise((64, 64), 60).convert("RGB").save(s / "half.png")  # plausible header, cut data
    (s / "half.png").write_bytes((s / "half.png").read_bytes()[:3000])
    for name in ("bomb.png", "wide.jpg", "liar.jpg", "fine.png", "half.png"):
        stem = name.split(".")[0]
        (s / f"{stem}.mtl").write_text(f"newmtl m\nKd 1 1 1\nmap_Kd {name}\n")
        (s / f"{stem}.obj").write_text(obj(f"mtllib {stem}.mtl", tag=stem))
    rows = world.check(world.run())
    assert rows["fine.obj"]["has_texture"] is True
    for stem, why in (
        ("bomb", "max_texture_pixels"),
        ("wide", "max_texture_pixels"),
        ("liar", "compression"),
        ("half", "cannot be decoded"),
    ):
        row = rows[f"{stem}.obj"]
        assert (row["status"], row["has_texture"]) == ("ok", False), row
        assert any(stem in w and why in w and "left out" in w for w in row["warnings"]), row["warnings"]
        assert row["peak_rss_mb"] < SCAN_RSS_BUDGET_MB, row["peak_rss_mb"]
    kept = {a.rsplit("/", 1)[1] for r in rows.values() for a in r["artifacts"] if "/source/" in a}
    assert "bomb.png" not in kept and "fine.png" in kept  # render never sees a texture left out


def test_gltf_required_extensions_are_honoured(world, tmp_path, monkeypatch):
    import trimesh

    s = world.src
    (s / "draco.glb").write_bytes(trimesh.creation.box().export(file_type="glb", extension_draco=True))
    doc = json.loads(trimesh.creation.box().export(file_type="gltf", embed_buffers=True)["model.gltf"])
    doc["extensionsRequired"] = doc["extensionsUsed"] = ["EXT_made_up"]
    (s / "unknown.gltf").write_text(json.dumps(doc))
    items = scanned(s)
    outcome, _ = ingest_in_worker(items["unknown.gltf"], tmp_path)
    assert (outcome.status, outcome.reason) == ("rejected", "unsupported_extension")
    assert "EXT_made_up" in outcome.error
    pytest.importorskip("DracoPy")
    outcome, _ = ingest_in_worker(items["draco.glb"], tmp_path)
    assert (outcome.status, outcome.columns["faces"]) == ("ok", 12), outcome
    monkeypatch.setitem(sys.modules, "DracoPy", None)  # an install without the decoder
    outcome, _ = ingest_in_worker(items["draco.glb"], tmp_path / "no-decoder")
    assert (outcome.status, outcome.reason) == ("rejected", "unsupported_extension")
    assert "KHR_draco_mesh_compression" in outcome.error and "pip install" in outcome.error


def test_render_reads_only_the_kept_copy_and_checks_its_hash(world, tmp_path):
    from stages import artifacts as art
    from stages.base import AssetInput, StageFailure
    from stages.render import load_pieces

    s = world.src
    (s / "t.mtl").write_text("newmtl m\nKd 1 1 1\nmap_Kd t.png\n")
    png(s / "t.png")
    (s / "box.obj").write_text(obj("mtllib t.mtl", tag="hashed"))
    item = scanned(s)["box.obj"]
    outcome, out = ingest_in_worker(item, tmp_path)
    assert outcome.status == "ok"
    assert sorted(art.read_json(out / art.SOURCE_DIGESTS)) == ["box.obj", "t.mtl", "t.png"]
    row = {**item.columns, **outcome.columns}
    inp = AssetInput(item.asset_id, rows={"ingest": row}, artifact_dirs={"ingest": out})
    (s / "t.png").unlink()  # the source is gone: render needs only the copy
    assert [p[2]["kind"] for p in load_pieces(inp)] == ["image"]
    png(out / "source" / "t.png", (0, 0, 255))  # the copy edited after ingest
    with pytest.raises(StageFailure, match=r"t\.png was changed after ingest"):
        load_pieces(inp)


def _two_boxes(mtl: str) -> str:
    """Two unit boxes side by side along x (the second at x = 2..3), drawn with materials ``m`` and ``n``."""
    out = [f"mtllib {mtl}"]
    for dx in (0, 2):
        out += [f"v {x + dx} {y} {z}" for x, y, z in [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]]
        out += [f"v {x + dx} {y} {z}" for x, y, z in [(0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)]]
    out += ["vt 0 0", "vt 1 0", "vt 1 1", "vt 0 1"]
    faces = [f for f in BOX.splitlines() if f.startswith("f ")]
    for k, mat in enumerate(("m", "n")):
        out.append(f"usemtl {mat}")
        for f in faces:
            idx = [c.split("/") for c in f.split()[1:]]
            out.append("f " + " ".join(f"{int(v) + 8 * k}/{t}" for v, t in idx))
    return "\n".join(out) + "\n"


#: Least margin by which a texture's own channel beats the other one where its box is drawn (0-255 levels).
COLOUR_MARGIN = 60


def test_textures_kept_under_a_suffix_are_drawn_from_their_own_files(world, tmp_path):
    """``a\\b.png`` and ``a%5Cb.png`` sanitize alike: one is kept as ``~2``; render draws each box with its own."""
    from stages import artifacts as art
    from stages.base import AssetInput
    from stages.geometry import cameras
    from stages.render import load_pieces
    from stages.render.renderer import Renderer

    s = world.src
    png(s / "a%5Cb.png", (20, 220, 20))  # green: material m, the left box
    png(s / "a\\b.png", (220, 20, 20))  # red: material n, the right box
    (s / "two.mtl").write_text("newmtl m\nKd 1 1 1\nmap_Kd a%5Cb.png\nnewmtl n\nKd 1 1 1\nmap_Kd a\\b.png\n")
    (s / "two.obj").write_text(_two_boxes("two.mtl"))
    item = scanned(s)["two.obj"]
    outcome, out = ingest_in_worker(item, tmp_path)
    assert outcome.status == "ok" and outcome.columns["has_texture"], outcome
    assert any("sanitized name was taken" in w for w in outcome.warnings)
    names = art.read_json(out / art.SOURCE_NAMES)
    assert sorted(names) == ["a%5Cb.png", "a\\b.png", "two.mtl", "two.obj"]
    assert len(set(names.values())) == 4 and any("~2" in v for v in names.values()), names
    inp = AssetInput(item.asset_id, rows={"ingest": {**item.columns, **outcome.columns}}, artifact_dirs={"ingest": out})
    pieces = load_pieces(inp)
    assert [p[2]["kind"] for p in pieces] == ["image", "image"]
    light = dict(azimuth=[], elevation=[], intensity=[], ambient=1.0, diffuse=0.0, specular=0.0, specular_power=1.0)
    w, h, fov = 160, 120, 40.0
    r = Renderer(pieces, light, w, h)
    try:
        pos, focal = np.array([1.5, -6.0, 0.5]), np.array([1.5, 0.5, 0.5])
        c2w = cameras.look_at(pos, focal, np.array([0.0, 0.0, 1.0]))
        cam = dict(position=pos, focal=focal, c2w=c2w, fov_deg=fov, distance=6.5, shift=(0, 0))
        rgb, mask, _ = r.render(cam, extent=4.0)
    finally:
        r.close()
    K = cameras.intrinsics(w, h, fov)
    for centre, (own, other) in (((0.5, 0.0, 0.5), (1, 0)), ((2.5, 0.0, 0.5), (0, 1))):  # front faces (y = 0)
        p = c2w[:3, :3].T @ (np.asarray(centre) - pos)
        u, v = (K @ p)[:2] / p[2]
        px = rgb[int(round(v)), int(round(u))].astype(int)
        assert mask[int(round(v)), int(round(u))], centre
        assert px[own] - px[other] > COLOUR_MARGIN, (centre, px.tolist())


def test_a_converted_file_swapped_for_a_link_after_the_scan_is_source_changed(world, tmp_path):
    """The converter reads only the staging copy the checked reader made, never the source path."""
    import shutil

    from stages import convert

    found = convert.converter_for(".dae")
    if found is None or shutil.which("assimp") is None:
        pytest.skip(f"no Collada converter here: {convert.CONVERTERS[0].install}")
    s = world.src
    (s / "box.obj").write_text(obj(tag="converted"))
    (world.secret / "big.obj").write_text(obj(tag="outside").replace("v 1", "v 5"))  # another shape
    for made, obj_file in ((s / "box.dae", s / "box.obj"), (world.secret / "outside.dae", world.secret / "big.obj")):
        subprocess.run(["assimp", "export", str(obj_file), str(made)], check=True, capture_output=True)
    (s / "box.obj").unlink()
    item = scanned(s)["box.dae"]
    outcome, _ = ingest_in_worker(item, tmp_path / "before")
    assert (outcome.status, outcome.columns["converter"].split()[0]) == ("ok", found[0].name), outcome
    (s / "box.dae").unlink()
    (s / "box.dae").symlink_to(world.secret / "outside.dae")
    outcome, out = ingest_in_worker(item, tmp_path)
    assert (outcome.status, outcome.reason) == ("failed", "source_changed"), outcome
    # before the converter ran: a converter that opened the path itself converted the outside file, and
    # only the kept copy's checked read failed, after its GLB and mesh.npz were written
    assert not out.exists() or not any(p.is_file() for p in out.rglob("*"))


def test_adopted_photos_are_read_from_the_checked_copy(world, tmp_path):
    """A photo scene's photos, masks and cameras become views from ingest's copy, checked against its hashes."""
    import trimesh
    from PIL import Image

    from stages import artifacts as art
    from stages.base import AssetInput, StageFailure
    from stages.geometry import cameras
    from stages.render import RenderConfig, adopt_photos

    scene = world.src / "pasta"
    (scene / "images").mkdir(parents=True)
    (scene / "masks").mkdir()
    trimesh.creation.box().export(scene / "mesh.obj")
    cams = {}
    for i in range(3):
        img = np.zeros((48, 64, 3), np.uint8)
        img[12:36, 16:48] = (200, 120, 60)
        Image.fromarray(img).save(scene / "images" / f"p{i}.png")
        Image.fromarray((img[..., 0] > 0).astype(np.uint8) * 255).save(scene / "masks" / f"p{i}.png")
        pos = 3.0 * cameras.direction(120.0 * i, 20.0)
        c2w = cameras.look_at(pos, np.zeros(3), np.array([0.0, 0.0, 1.0]))
        cams[f"p{i}.png"] = {"K": cameras.intrinsics(64, 48, 30.0).ravel().tolist(), "c2w": c2w.ravel().tolist()}
    (scene / "cameras.json").write_text(json.dumps(cams))
    item = scanned(world.src)["pasta"]
    outcome, out = ingest_in_worker(item, tmp_path)
    assert (outcome.status, outcome.columns["photos"]) == ("ok", 3), outcome
    rows = {"ingest": {**item.columns, **outcome.columns}, "normalize": {"center": [0.0, 0.0, 0.0], "scale": 1.0}}
    inp = AssetInput(item.asset_id, rows=rows, artifact_dirs={"ingest": out})
    assert len(adopt_photos(inp, RenderConfig()).tables["views"]) == 3
    copy = out / art.SOURCE_DIR / "images" / "p1.png"
    Image.fromarray(np.full((48, 64, 3), 255, np.uint8)).save(copy)  # the copy edited after ingest
    with pytest.raises(StageFailure, match=r"images/p1\.png was changed after ingest") as err:
        adopt_photos(inp, RenderConfig())
    assert err.value.reason == "source_copy_changed"
    # segment and sfm read the same copy through the same check, before any model or COLMAP
    from stages import segment, sfm

    for stage, cfg in ((segment, segment.SegmentConfig()), (sfm, sfm.SfmConfig())):
        with pytest.raises(StageFailure, match=r"images/p1\.png was changed after ingest") as err:
            stage.run(inp, cfg, np.random.default_rng(0))
        assert err.value.reason == "source_copy_changed", stage


def test_a_device_node_is_a_counted_skip(world):
    import stat

    from stages.sources import scan_folder
    from stages.sources.census import Census

    s = world.src
    (s / "box.obj").write_text(obj(tag="beside a device"))
    try:
        os.mknod(s / "null.obj", stat.S_IFCHR | 0o600, os.makedev(1, 3))  # /dev/null's numbers, named like a mesh
    except PermissionError as exc:
        pytest.skip(f"cannot make a device node here (needs root, as in CI): {exc}")
    census = Census()
    items = scan_folder(s, census=census)
    assert [i.columns["source_path"] for i in items] == ["box.obj"]
    assert census.counts["skipped:device"] == 1, census.to_dict()
