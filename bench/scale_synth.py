"""The synthetic domain folder of ``bench/scale_storage.py``: N corals' manifests and packs, on a local
disk or a bucket, replicated from a real packed run (the seed).

A seed folder is built by the real pipeline (the corals preset, ``artifacts.layout = packed``, a few
corals), or given. Its rows are replicated to ``N`` assets whose ids are the corals generator's own
first ``N`` (so ``status`` enumerates the same source), each row with the keys the real key chain gives
that id (checked against the seed's own rows first), its artifacts' paths, its extra-table rows
(``views``, ``samples``), written as the runner writes them: parts of ``runner.flush_rows`` rows through
``manifests.io.write_part`` (on a bucket, its exclusive PUT), then folded by ``manifests.compaction.compact`` /
``compact_table`` as ``Runner.commit`` does (:func:`compact_all`). Every asset gets a pack per stage that
writes artifacts, with every member the seed's pack has and its own ``.key``: ``sample`` assets get the
seed's full-size members (realistic bytes), the others thin ones (each PNG shrunk 32x per side, each
array cut to its first rows), so readers that decode members still decode them. Packs are the bytes
``manifests.store.PackWriter`` writes for the seed's members, with the ``.key`` member and its CRC-32
patched per asset; on a bucket each is one PUT, :data:`PUT_BATCH` at a time (s3fs's concurrent ``pipe``).
"""

from __future__ import annotations

import json
import shutil
import tempfile
import time
import zlib
from pathlib import Path

DOMAIN = "corals"
#: Thin members: PNGs shrunk this many times per side, arrays cut to this many rows.
THIN_SHRINK = 32
THIN_ROWS = 64
KEY_NAME = ".key"
#: Packs written to a bucket per concurrent batch (s3fs ``pipe``).
PUT_BATCH = 256
#: The run id of the synthetic rows and of the bench's compaction.
RUN_ID = "20261216T000000Z-scale0"


def build_seed(out: Path, count: int, overrides: tuple[str, ...] = ()) -> Path:
    """A real corals run in packed layout, ``count`` corals (``overrides``: more ``--set`` values);
    returns its domain folder."""
    from pipeline.config import load_domain
    from pipeline.registry import STAGES
    from pipeline.runner import Runner, RunOptions

    cfg = load_domain(DOMAIN, STAGES, (f"ingest.count={count}", "artifacts.layout=packed", *overrides))
    r = Runner(cfg, out, options=RunOptions(workers=1, quiet=True))
    r.run([s.name for s in r.stages])
    return out / DOMAIN


def _thin(name: str, data: bytes) -> bytes:
    import io

    import numpy as np
    from PIL import Image

    if name.endswith(".png"):
        img = Image.open(io.BytesIO(data))
        img = img.resize((max(1, img.width // THIN_SHRINK), max(1, img.height // THIN_SHRINK)), Image.NEAREST)
        buf = io.BytesIO()
        img.save(buf, format="PNG")
        return buf.getvalue()
    if name.endswith(".npy"):
        a = np.load(io.BytesIO(data), allow_pickle=False)
        buf = io.BytesIO()
        np.save(buf, a[:THIN_ROWS] if a.ndim else a)
        return buf.getvalue()
    if name.endswith(".npz"):
        z = np.load(io.BytesIO(data), allow_pickle=False)
        buf = io.BytesIO()
        np.savez(buf, **{k: (z[k][:THIN_ROWS] if z[k].ndim else z[k]) for k in z.files})
        return buf.getvalue()
    return data


class PackTemplate:
    """The bytes ``PackWriter`` writes for a seed pack's members with a placeholder ``.key``; ``render(key)``
    patches the key member and its CRC-32 (in the local header and the central directory)."""

    def __init__(self, pack: Path, tmp: Path, thin: bool):
        import io
        import zipfile

        from manifests import store

        with zipfile.ZipFile(pack) as z:
            members = [(i.filename, z.read(i.filename)) for i in z.infolist() if i.filename != KEY_NAME]
            self.key_len = len(z.read(KEY_NAME))
        w = store.PackWriter(tmp)
        for name, data in members:
            w.add(name, _thin(name, data) if thin else data)
        w.add(KEY_NAME, b"0" * self.key_len)
        w.close()
        self.data = tmp.read_bytes()
        tmp.unlink()
        with zipfile.ZipFile(io.BytesIO(self.data)) as z:
            info = z.getinfo(KEY_NAME)
        self.local_crc = info.header_offset + 14
        name_len = int.from_bytes(self.data[info.header_offset + 26 : info.header_offset + 28], "little")
        extra_len = int.from_bytes(self.data[info.header_offset + 28 : info.header_offset + 30], "little")
        self.key_at = info.header_offset + 30 + name_len + extra_len
        self.central_crc = self.data.rfind(b"PK\x01\x02") + 16  # .key is the last member, its entry the last
        assert self.data[self.key_at : self.key_at + self.key_len] == b"0" * self.key_len

    def render(self, key: str) -> bytes:
        k = (key + "\n").encode()
        if len(k) != self.key_len:
            raise ValueError(f"key of {len(k)} bytes, the template holds {self.key_len}")
        crc = zlib.crc32(k).to_bytes(4, "little")
        b = bytearray(self.data)
        b[self.key_at : self.key_at + len(k)] = k
        b[self.local_crc : self.local_crc + 4] = crc
        b[self.central_crc : self.central_crc + 4] = crc
        return bytes(b)


# ------------------------------------------------------------------ the synthetic folder
def synthesize(seed: Path, out, n: int, sample: int) -> dict:
    """Write ``out/corals`` (``out`` a folder or an ``s3://`` URL) with ``n`` assets replicated from
    ``seed``; returns seconds per step, and ``full_pack_bytes_per_asset``."""
    import pyarrow as pa

    from manifests import io as mio
    from manifests import packs, remote
    from manifests.schemas import table_schema
    from pipeline.cli import reader
    from pipeline.run_record import utcnow
    from stages.sources.items import generator_items

    t0 = time.perf_counter()
    out = remote.as_root(out)
    root = out / DOMAIN
    root.mkdir(parents=True)
    cfg = json.loads((seed / "config.json").read_text())
    cfg["stages"]["ingest"]["count"] = n
    (root / "config.json").write_text(json.dumps(cfg, indent=2, sort_keys=True) + "\n")
    ds = reader(DOMAIN, out, None, None)
    sds = reader(DOMAIN, seed.parent, None, None)
    stages = [s for s in ds.stages if sds.current_rows(s.name)]
    last = stages[-1].name
    templ = {s.name: sds.current_rows(s.name) for s in stages}  # an asset rejected upstream has no later rows
    tids = sorted(templ[stages[0].name])
    # the key chain gives the seed's own keys and parents: the replicated rows are what a run would write
    parent_stage: dict[str, str | None] = {}
    for tid in tids:
        chainkeys = sds.key_chain(tid, last)
        for s in stages:
            row = templ[s.name].get(tid)
            if row is None:
                continue
            assert row["key"] == chainkeys[s.name][0], f"{s.name} {tid}: key chain does not give the row's key"
            ps = next((u for u, (k, _) in chainkeys.items() if k == row["parent_key"]), None)
            assert ps is not None or row["parent_key"] == tid, f"{s.name} {tid}: parent key not in the chain"
            parent_stage[s.name] = ps
    items = generator_items("corals", n, ds.domain.seed, dict(ds.cfg("ingest").families))
    times = {"ids": time.perf_counter() - t0}
    t0 = time.perf_counter()
    run_id = RUN_ID
    flush = ds.domain.runner.flush_rows
    seq = 0
    chains = [ds.key_chain(it.asset_id, last) for it in items]
    times["keys"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    for s in stages:
        st = ds.by_name[s.name]
        tables = {name: sds.table_rows(s.name, name) for name in st.tables}
        by_t = {name: {} for name in tables}
        for name, rows in tables.items():
            for r in rows:
                by_t[name].setdefault(r["asset_id"], []).append(r)
        for lo in range(0, n, flush):
            now = utcnow()
            rows, extra = [], {name: [] for name in tables}
            for j in range(lo, min(n, lo + flush)):
                aid, t = items[j].asset_id, templ[s.name].get(tids[j % len(tids)])
                if t is None:
                    continue
                key = chains[j][s.name][0]
                ps = parent_stage[s.name]
                tp, np_ = f"artifacts/{s.name}/{t['asset_id']}/", f"artifacts/{s.name}/{aid}/"
                row = {**t, "asset_id": aid, "key": key, "run_id": run_id, "finished_at": now}
                row["parent_key"] = chains[j][ps][0] if ps else aid
                row["seed"] = chains[j][s.name][1]
                row["artifacts"] = [np_ + a[len(tp) :] for a in t["artifacts"] or []]
                if s.name == "ingest":
                    row.update(items[j].columns)
                rows.append(row)
                for name in tables:
                    for r in by_t[name].get(t["asset_id"], []):
                        r = {**r, "asset_id": aid, "key": key, "run_id": run_id, "finished_at": now}
                        for c in st.path_columns:
                            if isinstance(r.get(c), str):
                                r[c] = r[c].replace(tp, np_, 1)
                        extra[name].append(r)
            for name, trows in extra.items():  # extra tables first, as RowWriter._flush
                seq += 1
                schema = table_schema(st.tables[name])
                trows = [{f.name: r.get(f.name) for f in schema} for r in trows]
                mio.write_part(ds.table_dir(name), pa.Table.from_pylist(trows, schema=schema), f"{run_id}-{seq:05d}")
            seq += 1
            mio.write_part(ds.manifest_dir(s.name), pa.Table.from_pylist(rows, schema=st.schema), f"{run_id}-{seq:05d}")
    times["parts"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    tmp = Path(tempfile.mkdtemp(prefix="volsurf-templates-"))
    full_bytes = 0.0  # a full-size asset's packs, every stage: the realistic bytes per asset
    for s in stages:
        seeds = {tid: p for tid in tids if (p := store_pack(sds, s.name, tid)).is_file()}
        if not seeds:
            continue
        full = {tid: PackTemplate(p, tmp / f"{s.name}-{tid}-full.zip", False) for tid, p in seeds.items()}
        full_bytes += sum(len(t.data) for t in full.values()) / len(full)
        thin = {tid: PackTemplate(p, tmp / f"{s.name}-{tid}-thin.zip", True) for tid, p in seeds.items()}
        folder = ds.artifact_root(s.name)
        folder.mkdir(parents=True, exist_ok=True)
        every = full_every(n, sample)
        batch: dict = {}
        for j, it in enumerate(items):
            tid = tids[j % len(tids)]
            if tid not in seeds:
                continue
            tpl = full[tid] if j % every == 0 else thin[tid]
            key = chains[j][s.name][0]
            # on a bucket the pack's own name, as the runner uploads it (manifests.packs); locally <asset_id>.zip
            name = (
                packs.unique_stem(it.asset_id, key, run_id) + packs.PACK_SUFFIX
                if remote.is_remote(folder)
                else f"{it.asset_id}.zip"
            )
            dest, data = folder / name, tpl.render(key)
            if not remote.is_remote(dest):
                dest.write_bytes(data)
                continue
            batch[dest.path] = data
            if len(batch) >= PUT_BATCH:
                dest.fs.pipe(batch)
                batch = {}
        if batch:
            folder.fs.pipe(batch)
    shutil.rmtree(tmp)
    times["packs"] = time.perf_counter() - t0
    times["full_pack_bytes_per_asset"] = full_bytes
    return times


def store_pack(ds, stage: str, asset_id: str) -> Path:
    from manifests import store

    return store.pack_path(ds.asset_dir(stage, asset_id))


def full_every(n: int, sample: int) -> int:
    """Asset ``j`` of ``n`` gets full-size packs when ``j % full_every(n, sample) == 0`` (``sample`` of them)."""
    return max(1, n // sample) if sample else n + 1


def compact_all(out) -> None:
    """Fold every manifest and extra table of ``out/corals`` as ``Runner.commit`` does."""
    from manifests import compaction
    from manifests import io as mio
    from manifests.schemas import table_schema
    from pipeline.cli import reader

    ds = reader(DOMAIN, out, None, None)
    for st in ds.stages:
        if not mio.part_paths(ds.manifest_dir(st.name)):
            continue
        compaction.compact(ds.manifest_dir(st.name), st.schema, f"20261216T000001Z-scale1-{st.name}c")
        for name, fields in st.tables.items():
            compaction.compact_table(
                ds.table_dir(name),
                table_schema(fields),
                lambda st=st: ds.current_keys(st.name),
                f"20261216T000001Z-scale1-{name}c",
                st.table_key(name),
                {},
            )


def read_sample(out, n: int, sample: int, count: int) -> dict:
    """Read every artifact the rows of ``count`` full-size assets list, every stage, through
    ``manifests.store.read_bytes`` (a pack's index once, then each member); returns members and bytes."""
    from manifests import store
    from pipeline.cli import reader

    ds = reader(DOMAIN, out, None, None)
    every = full_every(n, sample)
    ids = sorted(ds.current_rows(ds.stages[0].name))  # the generator's ids, as synthesized: index order
    from stages.sources.items import generator_items

    order = [it.asset_id for it in generator_items("corals", n, ds.domain.seed, dict(ds.cfg("ingest").families))]
    assert sorted(order) == ids, "the folder holds other assets than the generator's first n"
    picked = order[::every][:count]
    members = size = 0
    import pyarrow as pa

    for st in ds.stages:
        rows = ds.current_rows(st.name, ("artifacts",), pa.array(picked, pa.string()))  # theirs, one column
        for aid in picked:
            for rel in (rows.get(aid) or {}).get("artifacts") or []:
                size += len(store.read_bytes(ds.root / rel))
                members += 1
    return {"assets": len(picked), "members": members, "bytes": size}
