"""bench/scale_storage.py on a bucket (issue 26, item 5): at a tiny size, what it reports of the folder it
wrote on the local S3 server is what is there, and the requests it counts are the ones made."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from object_store import objects

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bench"))

import scale_storage

from manifests import remote

#: Assets synthesized, and a tiny seed run's overrides: one coral, two small views, a manifest part per row
#: (so the synthetic folder has N parts per table and compaction folds them).
N = 3
SEED_SET = (
    "runner.flush_rows=1",
    "render.views=2",
    "render.width=64",
    "render.height=48",
    "reconstruct.view_counts=[1,2]",
)
SEED_SET += ("reconstruct.backend=depth", "reconstruct.n_min=200", "reconstruct.n_max=500")
#: Stages of the corals preset that write a pack per asset (features needs a model, absent here).
PACKED_STAGES = ("ingest", "watertight", "render", "reconstruct")


@pytest.mark.long  # about 25 s: the bench's own check, run with the bench (VOLSURF_LONG=1)
def test_scale_storage_on_a_bucket_reports_what_it_wrote(local_s3, tmp_path):
    argv = ["--target", "s3", "--s3-sizes", str(N), "--sample", "1", "--read", "1", "--seed-count", "1"]
    argv += [x for s in SEED_SET for x in ("--seed-set", s)]
    argv += ["--steps", "compaction,export,read", "--keep", str(tmp_path / "keep"), "--json", str(tmp_path / "f.json")]
    res = scale_storage.main(argv, server=local_s3)["s3"][N]

    root = remote.ObjectPath(res["url"]) / "corals"
    names = objects(str(root))
    packs = [n for n in names if n.startswith("artifacts/")]
    assert sorted({n.split("/")[1] for n in packs}) == sorted(PACKED_STAGES) and len(packs) == N * len(PACKED_STAGES)
    # what the bench wrote: a PUT per pack, per manifest part and for config.json, nothing else
    assert res["synth"]["req"]["PUT"] == len(packs) + res["parts_before"] + 1
    tables = {n.split("/")[1] for n in names if n.startswith("manifests/")}
    assert len(tables) == 8 and res["parts_before"] == N * len(tables)
    tally = {top: files for top, (files, _) in res["tally"].items()}
    assert tally == {top: sum(n.split("/", 1)[0] == top for n in names) for top in {n.split("/", 1)[0] for n in names}}
    assert tally["manifests"] == len(tables)  # compacted: one part per table

    def rows(name: str) -> int:
        with root.fs.open((root / name).path, "rb") as fh:
            return pq.ParquetFile(fh).metadata.num_rows

    for n in names:
        if n.startswith("manifests/"):
            assert res["rows"][n.rsplit("/", 1)[0]] == rows(n)
    assert res["rows"]["manifests/ingest"] == N and res["rows"]["dataset.parquet"] == rows("dataset.parquet") > 0

    steps = res["steps"]
    assert [s["state"] for s in steps.values()] == ["ok"] * 3, {w: s["tail"] for w, s in steps.items()}
    assert steps["compaction"]["req"]["DELETE"] > 0 and steps["compaction"]["req"]["PUT"] > 0
    read = steps["read 1 full-size assets' artifacts"]
    assert read["read"]["assets"] == 1 and read["read"]["members"] > 0 and read["req"]["GET"] > 0
    figures = {f["name"]: f["value"] for f in json.loads((tmp_path / "f.json").read_text())["figures"]}
    assert figures[f"s3 {N}: artifacts: objects"] == len(packs)
    assert figures[f"s3 {N}: writing the folder: PUT requests"] == res["synth"]["req"]["PUT"]
    assert figures[f"s3 {N}: compaction: requests"] == steps["compaction"]["req"]["requests"]
