"""``artifacts.layout = packed`` (the default): one zip per asset and stage, read by every reader as the
files layout is.

The tiny generic dataset (card_data: textured sources kept under ingest's ``source/``, which render
unpacks) is packed, the default; its files-layout twin is built here with the same config and
``artifacts.layout = files`` pinned (these tests compare the two layouts); every reader gives the same
values on both. A folder written in one layout and run again in the other holds both, read alike, and
the run says so.
"""

from __future__ import annotations

import collections
import json
import os
import shutil
import signal
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from card_data import OVERRIDES, cli_args, reader
from helpers import RUN_COLUMNS, glob_rows
from typer.testing import CliRunner

from manifests import store
from pipeline.cli import app
from pipeline.config import load_domain
from pipeline.export import export, export_as
from pipeline.registry import STAGES
from pipeline.report import validate
from pipeline.runner import Runner, RunOptions

REPO = Path(__file__).resolve().parent.parent
HERE = Path(__file__).resolve().parent
cli = CliRunner()
PACKED = ("artifacts.layout=packed",)
#: The files layout, pinned where a test is about it (packed is the default).
FILES = ("artifacts.layout=files",)
#: Files per asset the packed layout may write across all stages (the issue's target).
MAX_FILES_PER_ASSET = 8
STAGE_NAMES = [s.name for s in STAGES if s.name != "features"]


def _runner(out: Path, src: Path, *extra) -> Runner:
    cfg = load_domain("generic", STAGES, OVERRIDES + tuple(extra), str(src))
    return Runner(cfg, out, options=RunOptions(workers=2, quiet=True))


@pytest.fixture(scope="module")
def pair(tiny_dataset, tmp_path_factory):
    """(files-layout twin, packed copy, source folder): the tiny dataset in both layouts."""
    _, src, out = tiny_dataset
    base = tmp_path_factory.mktemp("packed")
    packed = base / "packed"
    shutil.copytree(out, packed)  # the default layout: packed
    files = base / "files"
    _runner(files, src, *FILES).run(STAGE_NAMES)
    return files, packed, src


def test_packed_is_the_default_layout(pair):
    files, packed, _ = pair
    assert load_domain("generic", STAGES, ()).artifacts.layout == "packed"
    for out, layout in ((packed, "packed"), (files, "files")):
        ds = reader(out, pair[2])
        held = {lay for st in ds.stages for lay in ds.layouts(st.name).values()}
        assert held == {layout}, (out, held)


def _stable(rows: list[dict]) -> list[dict]:
    return sorted(({k: v for k, v in r.items() if k not in RUN_COLUMNS} for r in rows), key=lambda r: r["asset_id"])


def test_packed_run_writes_one_pack_per_asset_and_stage(pair):
    _, packed, _ = pair
    dom = packed / "generic" / "artifacts"
    per_asset: dict[str, int] = {}
    for p in dom.rglob("*"):
        assert not p.name.startswith(".tmp-"), f"leftover {p}"
        if p.is_file():
            assert p.suffix == store.PACK_SUFFIX and p.parent.parent == dom, p
            per_asset[p.stem] = per_asset.get(p.stem, 0) + 1
    assert per_asset and max(per_asset.values()) <= MAX_FILES_PER_ASSET
    render = sorted((dom / "render").glob("*.zip"))[0]
    with zipfile.ZipFile(render) as zf:  # any zip reader: members stored, the key last
        infos = zf.infolist()
        assert all(i.compress_type == zipfile.ZIP_STORED for i in infos)
        assert infos[-1].filename == store.KEY_NAME and any(i.filename.endswith(".png") for i in infos)


def test_rows_tables_and_exports_match_the_files_layout(pair, tmp_path, monkeypatch):
    files, packed, src = pair
    a, b = reader(files, src), reader(packed, src)
    for st in a.stages:
        if st.name == "features":
            continue
        assert _stable(glob_rows(a.manifest_dir(st.name))) == _stable(glob_rows(b.manifest_dir(st.name))), st.name
        for name in st.tables:
            ka = sorted(a.table_rows(st.name, name), key=lambda r: (r["asset_id"], str(r)))
            kb = sorted(b.table_rows(st.name, name), key=lambda r: (r["asset_id"], str(r)))
            assert _stable(ka) == _stable(kb)
    assert validate(a) == [] and validate(b) == []
    ta, _ = export(a, a.domain.export)
    tb, _ = export(b, b.domain.export)
    drop = [c for c in ("qa_file",) if c in ta.column_names]
    assert ta.drop_columns(drop).equals(tb.drop_columns(drop)) and ta.num_rows > 0

    wds = pytest.importorskip("webdataset", reason="pip install 'volsurf[export]' for the webdataset reader")
    got = []
    for ds, t in ((a, ta), (b, tb)):
        folder = Path(export_as(ds, t, "webdataset", ds.domain.export))
        tars = sorted(str(p) for p in folder.glob("*.tar"))
        got.append({s["__key__"]: s for s in wds.WebDataset(tars, shardshuffle=False)})
    assert set(got[0]) == set(got[1]) and got[0]
    for k, s in got[0].items():
        same = {n for n in s if not n.startswith("__")} | {"__key__"}
        assert {n: s[n] for n in same} == {n: got[1][k][n] for n in same}

    datasets = pytest.importorskip("datasets", reason="pip install 'volsurf[export]' for the hf export")
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    loaded = []
    for n, (ds, t) in enumerate(((a, ta), (b, tb))):
        folder = Path(export_as(ds, t, "hf", ds.domain.export))
        loaded.append(datasets.load_dataset(str(folder), cache_dir=str(tmp_path / f"cache{n}")))
    for split in loaded[0]:
        xa, xb = loaded[0][split], loaded[1][split]
        assert len(xa) == len(xb)
        for i in range(len(xa)):
            ea, eb = xa[i], xb[i]
            assert ea["asset_id"] == eb["asset_id"] and ea["volume"] == eb["volume"]
            assert np.array_equal(np.asarray(ea["points"]), np.asarray(eb["points"]))
            for im_a, im_b in zip(ea["images"] + ea["masks"], eb["images"] + eb["masks"], strict=True):
                assert np.array_equal(np.asarray(im_a), np.asarray(im_b))


def test_torch_dataset_view_and_card_read_packs(pair, tmp_path):
    from manifests.torch_dataset import VolsurfDataset

    files, packed, src = pair
    for out in (files, packed):
        res = cli.invoke(app, ["export", *cli_args(out, src)])
        assert res.exit_code == 0, res.output
    da = VolsurfDataset(files / "generic", images=True, masks=True)
    db = VolsurfDataset(packed / "generic", images=True, masks=True)
    assert len(da) == len(db) > 0
    for i in range(len(da)):
        sa, sb = da[i], db[i]
        assert sa.keys() == sb.keys()
        for k in sa:
            if isinstance(sa[k], np.ndarray):
                assert np.array_equal(sa[k], sb[k], equal_nan=sa[k].dtype.kind == "f"), k
            else:
                assert sa[k] == sb[k], k

    sheets = []
    for out in (files, packed):
        res = cli.invoke(app, ["card", *cli_args(out, src)])
        assert res.exit_code == 0, res.output
        card = out / "generic" / "card"
        from PIL import Image

        sheets.append(np.asarray(Image.open(card / "contact_sheet.png")))
        thumbs = sorted((card / "thumbs").glob("*")) if (card / "thumbs").is_dir() else []
        sheets.append([p.read_bytes() for p in thumbs])
    assert np.array_equal(sheets[0], sheets[2]) and sheets[1] == sheets[3]
    pages = [p.read_text() for p in (packed / "generic" / "card" / "data" / "asset").glob("*.js")]
    assert any("data:image/jpeg;base64," in p for p in pages)  # a page cannot open a pack: views inline

    pytest.importorskip("rerun", reason="needs the Rerun SDK: pip install 'volsurf[view]'")
    a = min(x for x, r in reader(packed, src).current_rows("reconstruct").items() if r["status"] == "ok")
    sizes = []
    for out in (files, packed):
        rrd = tmp_path / f"{out.name}.rrd"
        res = cli.invoke(app, ["view", a[:10], *cli_args(out, src), "--rrd", str(rrd)])
        assert res.exit_code == 0, res.output
        sizes.append(rrd.stat().st_size)
    assert sizes[0] > 0 and abs(sizes[0] - sizes[1]) < 0.01 * sizes[0]  # same mesh, views, points logged


def _damaged(pair, tmp_path) -> tuple[Path, object]:
    _, packed, src = pair
    out = tmp_path / "data"
    shutil.copytree(packed, out)
    return out, reader(out, src)


def test_cut_pack_is_an_error_naming_the_file(pair, tmp_path):
    _, ds = _damaged(pair, tmp_path)
    asset = sorted(ds.current_keys("render"))[0]
    pack = store.pack_path(ds.asset_dir("render", asset))
    pack.write_bytes(pack.read_bytes()[: pack.stat().st_size // 2])
    view = next(v for v in ds.table_rows("render", "views") if v["asset_id"] == asset)
    with pytest.raises(store.PackError, match=str(pack)):
        store.read_bytes(ds.root / view["image"])
    assert any(str(pack) in p for p in validate(ds))
    row = ds.current_rows("render")[asset]
    assert not ds.row_done("render", row, row["key"])  # not done: the next run renders it again


def test_changed_member_bytes_fail_their_crc(pair, tmp_path):
    out, ds = _damaged(pair, tmp_path)
    asset = sorted(ds.current_keys("render"))[0]
    pack = store.pack_path(ds.asset_dir("render", asset))
    view = next(v for v in ds.table_rows("render", "views") if v["asset_id"] == asset)
    member = view["image"].split(f"{asset}/", 1)[1]
    with zipfile.ZipFile(pack) as zf:
        info = zf.getinfo(member)
    data = bytearray(pack.read_bytes())
    at = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra) + info.file_size // 2
    data[at] ^= 0xFF
    pack.write_bytes(bytes(data))
    with pytest.raises(store.PackError, match=rf"{pack}.*{member}"):
        store.read_bytes(ds.root / view["image"])
    res = cli.invoke(app, ["export", "--format", "webdataset", *cli_args(out, pair[2])])
    assert res.exit_code == 2 and str(pack) in res.output and member in res.output


def test_killed_pack_write_is_never_read_and_swept(pair, tmp_path):
    """A writer killed (SIGKILL) halfway through a pack leaves only its temporary: the asset's old pack
    stays whole and current, and the next run's plan removes the leftover."""
    out, ds = _damaged(pair, tmp_path)
    asset = sorted(ds.current_keys("watertight"))[0]
    final = store.pack_path(ds.asset_dir("watertight", asset))
    before = final.read_bytes()
    script = (
        "import os, signal, sys\n"
        "from pathlib import Path\n"
        "from manifests.io import tmp_name\n"
        "from pipeline.executors.base import write_pack\n"
        "from stages import artifacts as art\n"
        "def die(path):\n"
        "    os.kill(os.getpid(), signal.SIGKILL)\n"
        "folder = Path(sys.argv[1])\n"
        "tmp = folder.parent / tmp_name(folder.name + '.zip')\n"
        "write_pack(tmp, {'a.npy': art.encoded(b'x' * 5_000_000), 'b.npy': die}, 'k')\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-c", script, str(ds.asset_dir("watertight", asset))], env=env)
    assert proc.returncode == -signal.SIGKILL
    left = [p for p in final.parent.iterdir() if p.name.startswith(".tmp-")]
    assert left and all(p.name.endswith((".zip", ".zip.d")) for p in left)
    assert final.read_bytes() == before
    row = ds.current_rows("watertight")[asset]
    assert ds.row_done("watertight", row, row["key"]) and validate(ds) == []
    r = _runner(out, pair[2], *PACKED)
    r.plan("watertight")
    assert not [p for p in final.parent.iterdir() if p.name.startswith(".tmp-")]


def test_layout_switch_replaces_folders_with_packs(pair, tmp_path):
    """A files-layout folder rerun (--force) in packed layout holds packs only, read the same."""
    files, _, src = pair
    out = tmp_path / "data"
    shutil.copytree(files, out)
    r = _runner(out, src)  # the default layout: packed
    r.opts.force = True
    r.run(["watertight"])
    ds = reader(out, src)
    root = ds.artifact_root("watertight")
    assert not [p for p in root.iterdir() if p.is_dir()] and list(root.glob("*.zip"))
    a = json.dumps(_stable(glob_rows(ds.manifest_dir("watertight"))))
    b = json.dumps(_stable(glob_rows(reader(files, src).manifest_dir("watertight"))))
    assert a.count('"ok"') == b.count('"ok"')
    assert validate(ds) == []  # downstream rows still chain: same keys, either layout


def test_a_files_folder_run_again_in_the_default_layout_holds_both_and_says_so(pair, tmp_path):
    """A folder written in the files layout, run again with the default (packed) after a new source file
    came: its done assets stay folders (not rerun), the new one is written as packs, the run's note says
    so and names how to keep one layout, and every reader reads the mixed folder: validate is clean, the
    old assets' exported rows are the files folder's, the new one's images and points read from its packs."""
    files, _, src0 = pair
    src, out = tmp_path / "src", tmp_path / "data"
    shutil.copytree(src0, src)
    shutil.copytree(files, out)
    import trimesh

    trimesh.creation.cylinder(0.5, 1.5).export(src / "can.stl")
    r = _runner(out, src)  # no artifacts.layout: the default
    r.run(STAGE_NAMES)
    ds = reader(out, src)
    new = next(a for a, row in ds.current_rows("ingest").items() if row["source_path"] == "can.stl")
    before = reader(files, src)
    for st in ("ingest", "render", "reconstruct"):
        held = ds.layouts(st)
        assert held[new] == "packed" and {held[a] for a in before.layouts(st)} == {"files"}, st
    notes = [n for n in r.extra_info.get("notes", []) if "layout" in n]
    assert any("render:" in n and "files layout" in n and "artifacts.layout=files" in n for n in notes), notes
    record = json.loads((out / "generic" / "runs" / f"{r.run_id}.json").read_text())
    assert record["notes"] == r.extra_info["notes"]
    assert validate(ds) == []
    for stage in STAGE_NAMES:  # the done rows stay as they were (a failed asset is tried again)
        old = {a: r for a, r in before.current_rows(stage).items() if r["status"] != "failed"}
        assert _stable([v for a, v in ds.current_rows(stage).items() if a in old]) == _stable(list(old.values()))
    ta, _ = export(before, before.domain.export)
    tb, _ = export(ds, ds.domain.export)
    drop = {"qa_file", "split"}  # a new asset may move the split of others

    def by_sample(t):
        return {(x["asset_id"], x["sample"]): {k: v for k, v in x.items() if k not in drop} for x in t.to_pylist()}

    got = by_sample(tb)
    assert {k: got[k] for k in by_sample(ta)} == by_sample(ta)
    from manifests.trainer import load_sample

    mine = next(x for x in tb.to_pylist() if x["asset_id"] == new)
    sample = load_sample(out / "generic", mine, images=True, masks=True)
    assert sample["images"].shape[0] == len(mine["views"]) and sample["points"].shape[0] > 0
    r2 = _runner(out, src)
    r2.run(STAGE_NAMES)  # nothing to do: nothing written, nothing said
    assert not [n for n in r2.extra_info.get("notes", []) if "layout" in n]


def test_status_checks_each_pack_once_and_reads_no_extra_table(pair, monkeypatch):
    """``volsurf status`` decides done-ness once a pack per command (not again for every stage that
    surveys it as upstream: 22 checks a pack on the corals chain, each a HEAD and a GET on a bucket), and
    never turns an extra table (render's views: tens of rows an asset) into Python rows."""
    from pipeline.dataset import Dataset
    from pipeline.report import status

    _, packed, src = pair
    ds = reader(packed, src)
    checks: collections.Counter = collections.Counter()
    real_read_key = store.read_key
    monkeypatch.setattr(store, "read_key", lambda folder: checks.update([str(folder)]) or real_read_key(folder))
    monkeypatch.setattr(Dataset, "input_table", lambda *a: pytest.fail("status read an extra table"))
    rows = {s.stage: s for s in status(ds)}
    assert rows["render"].ok > 0 and rows["metrics"].ok > 0
    packs = {
        str(p.with_suffix("")) for st in STAGE_NAMES for p in (packed / "generic" / "artifacts" / st).glob("*.zip")
    }
    assert set(checks) <= packs and packs & set(checks)
    assert max(checks.values()) == 1, checks.most_common(3)
