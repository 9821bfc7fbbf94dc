"""A scale model of a domain folder, checked by a synthetic run: manifests and packs of N assets, locally.

A seed folder is built by the real pipeline (the corals preset, ``artifacts.layout = packed``,
``--seed-count`` corals: every stage the preset runs here), or taken from ``--seed-dir`` (a domain
folder so built). Its rows are then replicated to ``N`` assets whose ids are the corals generator's
own first ``N`` (so ``status`` enumerates the same source), each row with the keys the real key chain
gives that id (checked against the seed's own rows first), its artifacts' paths, its extra-table rows
(``views``, ``samples``), written as the runner writes them: parts of ``runner.flush_rows`` rows through
``manifests.io.write_part``, then folded by ``manifests.io.compact`` / ``compact_table`` as
``Runner.commit`` does (timed). Every asset gets a pack per stage that writes artifacts, with every
member the seed's pack has and its own ``.key``: ``--sample`` assets get the seed's full-size members
(realistic bytes), the others thin ones (each PNG shrunk 32x per side, each array cut to its first
rows), so readers that decode members still decode them. Packs are the bytes ``manifests.store.PackWriter``
writes for the seed's members, with the ``.key`` member and its CRC-32 patched per asset.

Then it times the real commands a user runs, each in a child process with a timeout, and reports
seconds, the child's peak memory (``ru_maxrss`` from ``wait4``: its VmHWM) and what is on disk:
``volsurf status``, ``volsurf validate``, ``volsurf export --format parquet`` (and hf / webdataset
with ``--formats``), ``volsurf card``. Object storage (``--out s3://``) is not built yet: local disk only.

    python bench/scale_storage.py [--assets 100000] [--sizes 10000,100000] [--sample 50]
        [--seed-count 4] [--seed-dir PATH] [--timeout 900] [--formats parquet] [--keep DIR] [--json PATH]
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import zlib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from report import Figures, json_path  # noqa: E402

ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
DOMAIN = "corals"
#: Thin members: PNGs shrunk this many times per side, arrays cut to this many rows.
THIN_SHRINK = 32
THIN_ROWS = 64
KEY_NAME = ".key"


def _arg(name: str, default: str) -> str:
    return sys.argv[sys.argv.index(name) + 1] if name in sys.argv else default


# ------------------------------------------------------------------ the seed
def build_seed(out: Path, count: int) -> Path:
    """A real corals run in packed layout, ``count`` corals; returns its domain folder."""
    from pipeline.config import load_domain
    from pipeline.registry import STAGES
    from pipeline.runner import Runner, RunOptions

    cfg = load_domain(DOMAIN, STAGES, (f"ingest.count={count}", "artifacts.layout=packed"))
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
def synthesize(seed: Path, out: Path, n: int, sample: int) -> dict:
    """Write ``out/corals`` with ``n`` assets replicated from ``seed``; returns seconds per step."""
    import pyarrow as pa

    from manifests import io as mio
    from manifests.schemas import table_schema
    from pipeline.cli import reader
    from pipeline.run_record import utcnow
    from stages.sources.items import generator_items

    t0 = time.perf_counter()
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
    run_id = "20261216T000000Z-scale0"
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
    tmp = out / ".templates"
    tmp.mkdir()
    for s in stages:
        seeds = {tid: p for tid in tids if (p := store_pack(sds, s.name, tid)).is_file()}
        if not seeds:
            continue
        full = {tid: PackTemplate(p, tmp / f"{s.name}-{tid}-full.zip", False) for tid, p in seeds.items()}
        thin = {tid: PackTemplate(p, tmp / f"{s.name}-{tid}-thin.zip", True) for tid, p in seeds.items()}
        folder = ds.artifact_root(s.name)
        folder.mkdir(parents=True, exist_ok=True)
        every = max(1, n // sample) if sample else n + 1
        for j, it in enumerate(items):
            tid = tids[j % len(tids)]
            if tid not in seeds:
                continue
            tpl = full[tid] if j % every == 0 else thin[tid]
            (folder / f"{it.asset_id}.zip").write_bytes(tpl.render(chains[j][s.name][0]))
    shutil.rmtree(tmp)
    times["packs"] = time.perf_counter() - t0
    return times


def store_pack(ds, stage: str, asset_id: str) -> Path:
    from manifests import store

    return store.pack_path(ds.asset_dir(stage, asset_id))


def compact_all(out: Path) -> None:
    """Fold every manifest and extra table of ``out/corals`` as ``Runner.commit`` does."""
    from manifests import io as mio
    from manifests.schemas import table_schema
    from pipeline.cli import reader

    ds = reader(DOMAIN, out, None, None)
    for st in ds.stages:
        if not mio.part_paths(ds.manifest_dir(st.name)):
            continue
        mio.compact(ds.manifest_dir(st.name), st.schema, f"20261216T000001Z-scale1-{st.name}c")
        for name, fields in st.tables.items():
            mio.compact_table(
                ds.table_dir(name),
                table_schema(fields),
                lambda st=st: ds.current_keys(st.name),
                f"20261216T000001Z-scale1-{name}c",
                st.table_key(name),
                {},
            )


# ------------------------------------------------------------------ measuring
def timed(cmd: list[str], timeout: float) -> dict:
    """Run ``cmd``; its seconds, peak RSS (MB, the child's VmHWM), exit code; killed after ``timeout``."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    killed = []

    def kill():
        killed.append(True)
        os.killpg(p.pid, signal.SIGKILL)

    timer = threading.Timer(timeout, kill)
    timer.start()
    out = p.stdout.read()
    _, status, ru = os.wait4(p.pid, 0)
    timer.cancel()
    p.returncode = os.waitstatus_to_exitcode(status)
    return {
        "s": time.perf_counter() - t0,
        "mb": ru.ru_maxrss / 1024,
        "rc": p.returncode,
        "timed_out": bool(killed),
        "tail": out.decode(errors="replace")[-600:],
    }


def tally(folder: Path) -> dict[str, tuple[int, int]]:
    """Files and bytes under each top-level entry of a domain folder."""
    out = {}
    for top in sorted(folder.iterdir()):
        n = size = 0
        if top.is_file():
            n, size = 1, top.stat().st_size
        for dirpath, _, files in os.walk(top):
            for f in files:
                n, size = n + 1, size + os.stat(os.path.join(dirpath, f)).st_size
        out[top.name] = (n, size)
    return out


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "pipeline.cli", *args]


def measure(out: Path, n: int, sample: int, timeout: float, formats: list[str], seed: Path, figs: Figures) -> None:
    print(f"== {n} assets", flush=True)
    t0 = time.perf_counter()
    res = timed([sys.executable, __file__, "--_synth", str(seed), str(out), str(n), str(sample)], timeout)
    if res["rc"] != 0:
        raise SystemExit(f"synthesizing {n} assets failed ({res['rc']}): {res['tail']}")
    steps = json.loads(res["tail"].strip().splitlines()[-1])
    print(f"  synthesized in {time.perf_counter() - t0:.1f} s {steps}", flush=True)
    root = out / DOMAIN
    before = tally(root / "manifests")
    figs.add(f"{n}: manifest part files before compaction", sum(v[0] for v in before.values()))
    where = ["--domain", DOMAIN, "--out", str(out)]
    runs = [
        ("compaction (manifests.io.compact, every stage and table)", [sys.executable, __file__, "--_compact", str(out)])
    ]
    runs += [("volsurf status", cli("status", *where)), ("volsurf validate", cli("validate", *where))]
    runs += [(f"volsurf export --format {f}", cli("export", *where, "--format", f)) for f in formats]
    runs += [("volsurf card", cli("card", *where))]
    for what, cmd in runs:
        r = timed(cmd, timeout)
        state = "timed out" if r["timed_out"] else ("ok" if r["rc"] == 0 else f"exit {r['rc']}")
        print(f"  {what}: {r['s']:.1f} s, peak {r['mb']:.0f} MB, {state}", flush=True)
        if r["rc"] != 0 and not r["timed_out"]:
            print("    " + r["tail"].replace("\n", "\n    "), flush=True)
        figs.add(f"{n}: {what}: seconds" + (" (timed out)" if r["timed_out"] else ""), r["s"], "s")
        figs.add(f"{n}: {what}: peak memory", r["mb"], "MB")
        if state != "ok":
            figs.note(f"{n} assets, {what}: {state}")
    for top, (files, size) in tally(root).items():
        figs.add(f"{n}: {top}: files", files)
        figs.add(f"{n}: {top}: MB", size / 1e6, "MB")
        print(f"  {top}: {files} files, {size / 1e6:.1f} MB", flush=True)


def main() -> None:
    n_max = int(_arg("--assets", "100000"))
    sizes = [int(x) for x in _arg("--sizes", f"{min(10000, n_max)},{n_max}").split(",")]
    sizes = sorted({s for s in sizes if s <= n_max})
    sample, timeout = int(_arg("--sample", "50")), float(_arg("--timeout", "900"))
    formats = _arg("--formats", "parquet").split(",")
    figs = Figures("bench/scale_storage.py", "Storage at scale: 100k synthetic assets, status, validate, export, card")
    tmp = Path(_arg("--keep", "") or tempfile.mkdtemp(prefix="volsurf-scale-"))
    try:
        if "--seed-dir" in sys.argv:
            seed = Path(_arg("--seed-dir", ""))
        else:
            t0 = time.perf_counter()
            seed = build_seed(tmp / "seed", int(_arg("--seed-count", "4")))
            print(f"seed run: {time.perf_counter() - t0:.1f} s", flush=True)
        figs.note(
            f"seed: {len(list((seed / 'artifacts' / 'render').glob('*.zip')))} real corals (packed); "
            f"{sample} assets per size with full-size packs, the rest thin; local disk (S3 not built yet)"
        )
        for n in sizes:
            out = tmp / f"n{n}"
            measure(out, n, sample, timeout, formats, seed, figs)
            shutil.rmtree(out, ignore_errors=True)
    finally:
        if "--keep" not in sys.argv:
            shutil.rmtree(tmp, ignore_errors=True)
    figs.write(json_path())


if __name__ == "__main__":
    if "--_synth" in sys.argv:
        i = sys.argv.index("--_synth")
        seed_dir, out_dir, count, samp = sys.argv[i + 1 : i + 5]
        print(
            json.dumps(
                {k: round(v, 2) for k, v in synthesize(Path(seed_dir), Path(out_dir), int(count), int(samp)).items()}
            )
        )
    elif "--_compact" in sys.argv:
        compact_all(Path(sys.argv[sys.argv.index("--_compact") + 1]))
    else:
        main()
