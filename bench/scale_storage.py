"""A scale model of a domain folder, checked by a synthetic run: N assets' manifests and packs, on local
disk and on a local S3 server, the same commands timed on both in one command.

The folder is :mod:`scale_synth`'s: the rows of a real packed corals run (the seed: built here with
``--seed-count`` corals, or ``--seed-dir``) replicated to N assets with the real key chain's keys, as the
runner writes them, a pack per asset and stage (``--sample`` of them at full size, the rest thin).

Then it times the real commands a user runs, each in a child process with a timeout and a memory cap,
and reports seconds (wall and CPU), the child's peak memory (its VmHWM) and what is
stored: compaction (``manifests.compaction.compact`` as ``Runner.commit`` does it), ``volsurf status``,
``volsurf validate``, ``volsurf export --format parquet`` (more formats with ``--formats``), reading
every artifact of ``--read`` full-size assets through ``manifests.store.read_bytes``, and ``volsurf card``.

``--target s3`` (or ``both``) does the same on ``s3://<bucket>/scale`` against moto's S3 server, started
here on 127.0.0.1 (``manifests.s3_server.LocalS3``), and counts the requests of each kind (LIST, HEAD,
GET, PUT, POST, DELETE) the server served during each step. **moto is an in-memory Python server on
localhost: its seconds are not S3's.** The request counts are what carries over to a real store, so the
1M extrapolation of the bucket is given in requests (and in seconds at an assumed
:data:`ASSUMED_S3_REQUEST_S` per request made one after another, which is what the code does today).
The card and ``export --format hf|webdataset`` are measured on local disk only: on a bucket they are not
built yet (another branch).

    python bench/scale_storage.py [--target local|s3|both] [--sizes 10000,100000] [--s3-sizes 10000,30000]
        [--sample 50] [--read 5] [--seed-count 4] [--seed-dir PATH] [--timeout 900] [--max-rss-mb 8000]
        [--formats parquet] [--steps compaction,status,...] [--keep DIR [--reuse]] [--json PATH]

The last table extrapolates each figure to 1M assets along the straight line through the two largest
sizes measured on that target (a slope per asset, not a measurement).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path[:0] = [str(HERE), str(ROOT)]

import scale_synth  # noqa: E402
from report import Figures  # noqa: E402
from scale_synth import DOMAIN  # noqa: E402

#: Seconds one request takes on a real S3 endpoint, assumed (an in-region small-object GET or HEAD is
#: tens of milliseconds), for the bucket's 1M figure: requests x this, made one after another.
ASSUMED_S3_REQUEST_S = 0.02
#: The size a figure is extrapolated to.
TARGET_N = 1_000_000
#: How often a child's resident memory is checked against ``--max-rss-mb`` (s).
RSS_POLL_S = 0.5
REQUEST_KINDS = ("LIST", "HEAD", "GET", "PUT", "POST", "DELETE")
#: The steps measured after the folder is written, in order (``--steps``).
STEPS = ("compaction", "status", "validate", "export", "read", "card")


def _env() -> dict:
    """The children's environment: this one (with the S3 server's variables once it runs), ROOT first."""
    path = os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return {**os.environ, "PYTHONPATH": path}


def _mem_mb(pid: int) -> tuple[float, float]:
    """(VmRSS, VmHWM) of ``pid`` in MB; zeros once it is gone."""
    got = {}
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith(("VmRSS:", "VmHWM:")):
                    got[line[:5]] = int(line.split()[1]) / 1024
    except OSError:
        pass
    return got.get("VmRSS", 0.0), got.get("VmHWM", 0.0)


def timed(cmd: list[str], timeout: float, max_rss_mb: float = 0) -> dict:
    """Run ``cmd``; its seconds (wall, and CPU: user + system, with its waited-for children), peak RSS (MB, its
    VmHWM, read every :data:`RSS_POLL_S`), exit code and output's tail; killed
    after ``timeout`` s, or as soon as its resident memory passes ``max_rss_mb`` (0: no cap)."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    why: list[str] = []
    done = threading.Event()
    # the peak is the child's own VmHWM, polled: wait4's ru_maxrss starts from this process's size at the fork
    # (with --target s3, moto's objects), so it would report that for every step
    hwm = [0.0]

    def watch():
        deadline = time.monotonic() + timeout
        while not done.wait(RSS_POLL_S):
            rss, hwm[0] = _mem_mb(p.pid)[0], max(hwm[0], _mem_mb(p.pid)[1])
            over = max_rss_mb and rss > max_rss_mb
            if over or time.monotonic() > deadline:
                why.append(f"over {max_rss_mb:.0f} MB" if over else "timed out")
                os.killpg(p.pid, signal.SIGKILL)
                return

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    out = p.stdout.read()
    _, status, ru = os.wait4(p.pid, 0)
    done.set()
    watcher.join()
    rc = os.waitstatus_to_exitcode(status)
    return {
        "s": time.perf_counter() - t0,
        "cpu": ru.ru_utime + ru.ru_stime,  # its own and its waited-for children's (a pool's workers)
        "mb": hwm[0],
        "rc": rc,
        "state": why[0] if why else ("ok" if rc == 0 else f"exit {rc}"),
        "tail": out.decode(errors="replace")[-600:],
    }


def tally(root) -> dict[str, tuple[int, int]]:
    """Files (objects) and bytes under each top-level entry of a domain folder, local or on a bucket."""
    from manifests import remote

    out: dict[str, list[int]] = {}
    if remote.is_remote(root):
        for key, info in root.fs.find(root.path, detail=True).items():
            top = key[len(root.path) + 1 :].split("/", 1)[0]
            acc = out.setdefault(top, [0, 0])
            acc[0], acc[1] = acc[0] + 1, acc[1] + int(info.get("size") or 0)
        return {k: tuple(v) for k, v in sorted(out.items())}
    for top in sorted(root.iterdir()):
        acc = out.setdefault(top.name, [0, 0])
        if top.is_file():
            acc[:] = [1, top.stat().st_size]
        for dirpath, _, files in os.walk(top):
            for f in files:
                acc[0], acc[1] = acc[0] + 1, acc[1] + os.stat(os.path.join(dirpath, f)).st_size
    return {k: tuple(v) for k, v in out.items()}


def row_counts(root) -> dict[str, int]:
    """Rows in each manifest and extra table (every part, from the parquet footers) and in
    ``dataset.parquet``, local or on a bucket."""
    import pyarrow.parquet as pq

    from manifests import remote

    def rows(path) -> int:
        if remote.is_remote(path):
            with path.fs.open(path.path, "rb") as fh:
                return pq.ParquetFile(fh).metadata.num_rows
        return pq.ParquetFile(path).metadata.num_rows

    out = {}
    for folder in sorted((root / "manifests").iterdir()):
        out[f"manifests/{folder.name}"] = sum(rows(p) for p in folder.glob("part-*.parquet"))
    if (root / "dataset.parquet").is_file():
        out["dataset.parquet"] = rows(root / "dataset.parquet")
    return out


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "pipeline.cli", *args]


def child(*args: str) -> list[str]:
    return [sys.executable, __file__, *args]


def steps(out: str, n: int, args, local: bool) -> list[tuple[str, list[str]]]:
    """The measured steps of ``args.steps`` (:data:`STEPS`), in that order: (name, command)."""
    where = ["--domain", DOMAIN, "--out", out]
    runs = []
    for step in args.steps:
        if step == "compaction":
            runs += [("compaction", child("--_compact", out))]
        elif step in ("status", "validate"):
            runs += [(f"volsurf {step}", cli(step, *where))]
        elif step == "export":
            fmts = args.formats if local else [f for f in args.formats if f == "parquet"]  # hf, wds: not on a bucket
            runs += [(f"volsurf export --format {f}", cli("export", *where, "--format", f)) for f in fmts]
        elif step == "read" and args.read:
            name = f"read {args.read} full-size assets' artifacts"
            runs += [(name, child("--_read", out, str(n), str(args.sample), str(args.read)))]
        elif step == "card" and local:  # card on a bucket: not built yet (another branch)
            runs += [("volsurf card", cli("card", *where))]
    return runs


def measure(target: str, out: str, n: int, seed: Path, args, server) -> dict:
    """Synthesize ``n`` assets under ``out`` and run every step there; what each cost, and the tally."""
    count = (lambda: server.requests.snapshot()) if server else dict
    since = (lambda b: server.requests.since(b)) if server else (lambda b: {})
    print(f"== {target}, {n} assets ({out})", flush=True)
    res: dict = {"steps": {}}
    before = count()
    kept = Path(f"{out}.synth.json")  # what synthesizing a kept folder took, for a --reuse run
    if args.reuse and not server and kept.is_file():
        res["synth"] = json.loads(kept.read_text())
        print(f"  reused the folder synthesized in {res['synth']['s']:.1f} s {res['synth']}", flush=True)
    else:
        r = timed(child("--_synth", str(seed), out, str(n), str(args.sample)), args.timeout)
        if r["rc"] != 0:
            raise SystemExit(f"synthesizing {n} assets on {target} failed ({r['state']}): {r['tail']}")
        res["synth"] = {**json.loads(r["tail"].strip().splitlines()[-1]), "s": r["s"], "req": since(before)}
        print(f"  synthesized in {r['s']:.1f} s {res['synth']}", flush=True)
        if args.keep and not server:
            kept.write_text(json.dumps(res["synth"]))
    from manifests import remote

    root = remote.as_root(out) / DOMAIN
    saved = Path(f"{out}.steps.json")  # the steps measured on a kept folder so far, for a --reuse run
    done = json.loads(saved.read_text()) if args.reuse and not server and saved.is_file() else {}
    res["parts_before"] = done.get("parts_before") or sum(v[0] for v in tally(root / "manifests").values())
    for what, cmd in steps(out, n, args, target == "local"):
        if what in done.get("steps", {}):
            res["steps"][what] = r = done["steps"][what]
            print(f"  {what}: measured before: {r['s']:.1f} s ({r['cpu']:.1f} s CPU), {r['mb']:.0f} MB", flush=True)
            continue
        before = count()
        r = timed(cmd, args.timeout, args.max_rss_mb)
        r["req"] = since(before)
        if what.startswith("read ") and r["rc"] == 0:
            r["read"] = json.loads(r["tail"].strip().splitlines()[-1])
        res["steps"][what] = r
        req = " ".join(f"{k} {r['req'][k]}" for k in REQUEST_KINDS if r["req"].get(k))
        by_type = ", ".join(f"{k} {v}" for k, v in sorted(r["req"].items()) if " " in k and v)
        req += f" ({by_type})" if by_type else ""
        print(
            f"  {what}: {r['s']:.1f} s ({r['cpu']:.1f} s CPU), peak {r['mb']:.0f} MB, {r['state']}"
            + (f"; {req}" if req else ""),
            flush=True,
        )
        if r["state"] != "ok":
            print("    " + r["tail"].replace("\n", "\n    "), flush=True)
        if args.keep and not server:
            done = {"parts_before": res["parts_before"], "steps": {**done.get("steps", {}), what: r}}
            saved.write_text(json.dumps(done))
    res["tally"], res["rows"] = tally(root), row_counts(root)
    print("  rows: " + ", ".join(f"{k} {v}" for k, v in res["rows"].items()), flush=True)
    for top, (files, size) in res["tally"].items():
        print(f"  {top}: {files} {'objects' if server else 'files'}, {size / 1e6:.1f} MB", flush=True)
    return res


# ------------------------------------------------------------------ reporting
def _line(n1: int, v1: float, n2: int, v2: float, n: int = TARGET_N) -> tuple[float, float]:
    """(per asset, value at ``n``) along the straight line through (n1, v1) and (n2, v2)."""
    slope = (v2 - v1) / (n2 - n1) if n2 != n1 else v2 / n2
    return slope, v2 + slope * (n - n2)


def report(results: dict, figs: Figures) -> None:
    """Print the side-by-side table and the 1M extrapolation; add every figure to ``figs``."""
    cols = [(t, n) for t in ("local", "s3") for n in sorted(results.get(t, {}))]
    names = list(dict.fromkeys(w for t, n in cols for w in results[t][n]["steps"]))
    print("\n| step | " + " | ".join(f"{t} {n:,}" for t, n in cols) + " |")
    print("|---" * (len(cols) + 1) + "|")
    for w in names:
        cells = []
        for t, n in cols:
            r = results[t][n]["steps"].get(w)
            if r is None:
                cells.append("not on a bucket yet" if t == "s3" else "")
                continue
            cell = f"{r['s']:.1f} s ({r['cpu']:.1f} CPU), {r['mb']:,.0f} MB" + (
                "" if r["state"] == "ok" else f" ({r['state']})"
            )
            if t == "s3":
                cell += f", {r['req']['requests']:,} req"
            cells.append(cell)
            tag = f"{t} {n}: {w}"
            figs.add(f"{tag}: seconds" + ("" if r["state"] == "ok" else f" ({r['state']})"), r["s"], "s")
            figs.add(f"{tag}: CPU seconds", r["cpu"], "s")
            figs.add(f"{tag}: peak memory", r["mb"], "MB")
            for k in ("requests", *REQUEST_KINDS) if t == "s3" else ():
                if r["req"].get(k):
                    figs.add(f"{tag}: " + ("requests" if k == "requests" else f"{k} requests"), r["req"][k])
        print(f"| {w} | " + " | ".join(cells) + " |")
    for t, n in cols:
        tal = results[t][n]["tally"]
        kind = "objects" if t == "s3" else "files"
        figs.add(f"{t} {n}: manifest {kind} before compaction", results[t][n]["parts_before"])
        for top, (files, size) in tal.items():
            figs.add(f"{t} {n}: {top}: {kind}", files)
            figs.add(f"{t} {n}: {top}: MB", size / 1e6, "MB")
        syn = results[t][n]["synth"]
        figs.add(f"{t} {n}: a full-size asset's packs, every stage", syn["full_pack_bytes_per_asset"] / 1e6, "MB")
        if t == "s3":
            figs.add(f"s3 {n}: writing the folder: PUT requests", syn["req"].get("PUT", 0))
    print("\n| at 1M assets, linear from the two largest sizes | " + " | ".join(["local", "bucket (moto)"]) + " |")
    print("|---|---|---|")
    for w in names:
        cells = []
        for t in ("local", "s3"):
            sizes = sorted(n for n in results.get(t, {}) if results[t][n]["steps"].get(w, {}).get("state") == "ok")
            if len(sizes) < 2:
                cells.append("")
                continue
            n1, n2 = sizes[-2:]
            a, b = results[t][n1]["steps"][w], results[t][n2]["steps"][w]
            _, s = _line(n1, a["s"], n2, b["s"])
            _, mb = _line(n1, a["mb"], n2, b["mb"])
            _, cpu = _line(n1, a["cpu"], n2, b["cpu"])
            cell = f"{s / 3600:.2f} h ({cpu / 3600:.2f} h CPU), {mb / 1e3:,.0f} GB"
            figs.add(f"{t} 1M (linear): {w}: CPU seconds", cpu, "s")
            figs.add(f"{t} 1M (linear): {w}: seconds", s, "s")
            figs.add(f"{t} 1M (linear): {w}: peak memory", mb / 1e3, "GB")
            if t == "s3":
                _, req = _line(n1, a["req"]["requests"], n2, b["req"]["requests"])
                serial_h = req * ASSUMED_S3_REQUEST_S / 3600
                cell += f"; {req / 1e6:,.2f} M requests = {serial_h:,.1f} h at {ASSUMED_S3_REQUEST_S * 1e3:.0f} ms each"
                figs.add(f"s3 1M (linear): {w}: requests", round(req))
            cells.append(cell)
        print(f"| {w} | " + " | ".join(cells) + " |")
    for t in ("local", "s3"):
        sizes = sorted(results.get(t, {}))
        if len(sizes) < 2:
            continue
        n1, n2 = sizes[-2:]
        t1, t2 = results[t][n1]["tally"], results[t][n2]["tally"]
        for top in t2:
            _, files = _line(n1, t1.get(top, (0, 0))[0], n2, t2[top][0])
            _, size = _line(n1, t1.get(top, (0, 0))[1], n2, t2[top][1])
            figs.add(f"{t} 1M (linear): {top}: {'objects' if t == 's3' else 'files'}", round(files))
            figs.add(
                f"{t} 1M (linear): {top}: GB" + (" (packs thin but --sample)" if top == "artifacts" else ""),
                size / 1e9,
                "GB",
            )
            print(f"  {t} at 1M: {top}: {files:,.0f} {'objects' if t == 's3' else 'files'}, {size / 1e9:,.2f} GB")
        full = results[t][n2]["synth"]["full_pack_bytes_per_asset"] * TARGET_N
        figs.add(f"{t} 1M: artifacts, every pack at full size", full / 1e12, "TB")
        print(f"  {t} at 1M: artifacts at full size ({n2:,}'s full packs x 1M): {full / 1e12:,.2f} TB")


def main(argv: list[str] | None = None, server=None) -> dict:
    """Run the bench with ``argv`` (default ``sys.argv[1:]``); returns the results by target and size.

    ``server``: a running :class:`manifests.s3_server.LocalS3` to use (and leave running) instead of
    starting one; with ``--keep``, the buckets stay on it (``results["s3"][n]["url"]``).
    """
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--target", choices=("local", "s3", "both"), default="local", help="where the folder is written")
    ap.add_argument("--s3", action="store_const", const="both", dest="target", help="the same as --target both")
    ap.add_argument("--sizes", default="10000,100000", help="asset counts measured on local disk")
    ap.add_argument("--s3-sizes", default="10000,30000", help="asset counts measured on the bucket")
    ap.add_argument("--sample", type=int, default=50, help="assets per size with full-size packs")
    ap.add_argument("--read", type=int, default=5, help="full-size assets whose every artifact is read (0: none)")
    ap.add_argument("--seed-count", type=int, default=4, help="corals in the seed run built here")
    ap.add_argument("--seed-set", action="append", default=[], help="a --set value for the seed run (repeatable)")
    ap.add_argument("--seed-dir", type=Path, help="a packed corals domain folder to replicate instead")
    ap.add_argument("--timeout", type=float, default=900, help="seconds a step may take")
    ap.add_argument("--max-rss-mb", type=float, default=8000, help="a step is killed past this resident memory")
    ap.add_argument("--formats", default="parquet", help="export formats, comma-separated (hf, wds: local only)")
    ap.add_argument(
        "--steps", default=",".join(STEPS), help="the steps to measure, comma-separated: " + ", ".join(STEPS)
    )
    ap.add_argument("--keep", type=Path, help="write the folders here and keep them")
    ap.add_argument("--json", type=Path, help="write the figures here")
    ap.add_argument(
        "--reuse",
        action="store_true",
        help="with --keep: measure the steps on the local folders a --keep run left instead of synthesizing them "
        "again, the steps it measured there not again (the synthesis and those steps' figures are that run's)",
    )
    args = ap.parse_args(argv)
    args.formats, args.steps = args.formats.split(","), args.steps.split(",")
    if set(args.steps) - set(STEPS):
        ap.error(f"--steps: unknown {sorted(set(args.steps) - set(STEPS))}; the steps are {', '.join(STEPS)}")
    sizes = {
        "local": [int(x) for x in args.sizes.split(",")] if args.target in ("local", "both") else [],
        "s3": [int(x) for x in args.s3_sizes.split(",")] if args.target in ("s3", "both") else [],
    }
    figs = Figures("bench/scale_storage.py", "Storage at scale: synthetic assets on local disk and a local S3 server")
    tmp = args.keep or Path(tempfile.mkdtemp(prefix="volsurf-scale-"))
    own = server is None
    results: dict = {}
    try:
        if args.seed_dir:
            seed = args.seed_dir
        else:
            t0 = time.perf_counter()
            seed = scale_synth.build_seed(tmp / "seed", args.seed_count, tuple(args.seed_set))
            print(f"seed run: {time.perf_counter() - t0:.1f} s", flush=True)
        figs.note(
            f"seed: {len(list((seed / 'artifacts' / 'render').glob('*.zip')))} real corals (packed); {args.sample} "
            "assets per size with full-size packs, the rest thin"
        )
        if args.reuse:
            figs.note(
                "--reuse: the local folders and the steps measured on them were kept by earlier runs of this "
                "command (<folder>.synth.json, <folder>.steps.json); each step was measured once, in one of them"
            )
        if sizes["s3"]:
            from manifests import remote
            from manifests.s3_server import LocalS3

            if own:
                server = LocalS3()
                server.start()
            figs.note(
                "s3: moto's S3 server, in this process's memory on 127.0.0.1: its seconds are not S3's; the request "
                f"counts carry over. 1M seconds on a real store assume {ASSUMED_S3_REQUEST_S * 1e3:.0f} ms a request, "
                "one after another. card and export hf/webdataset: local only (not built on a bucket yet)"
            )
            for n in sizes["s3"]:
                bucket = f"volsurf-scale-{uuid.uuid4().hex[:8]}"
                remote.filesystem("s3").mkdir(bucket)
                url = f"s3://{bucket}/scale"
                results.setdefault("s3", {})[n] = {**measure("s3", url, n, seed, args, server), "url": url}
                if not args.keep:
                    remote.filesystem("s3").rm(bucket, recursive=True)  # moto holds it in memory
            if own:  # moto's memory back before the local sizes
                server.stop()
                server = None
        for n in sizes["local"]:
            out = tmp / f"local-{n}"
            results.setdefault("local", {})[n] = measure("local", str(out), n, seed, args, None)
            if not args.keep:
                shutil.rmtree(out, ignore_errors=True)
        report(results, figs)
    finally:
        if own and server is not None:
            server.stop()
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    figs.write(args.json)
    return results


if __name__ == "__main__":
    if "--_synth" in sys.argv:
        i = sys.argv.index("--_synth")
        seed_dir, out_dir, count, samp = sys.argv[i + 1 : i + 5]
        took = scale_synth.synthesize(Path(seed_dir), out_dir, int(count), int(samp))
        print(json.dumps({k: round(v, 2) for k, v in took.items()}))
    elif "--_compact" in sys.argv:
        scale_synth.compact_all(sys.argv[sys.argv.index("--_compact") + 1])
    elif "--_read" in sys.argv:
        i = sys.argv.index("--_read")
        out_dir, count, samp, k = sys.argv[i + 1 : i + 5]
        print(json.dumps(scale_synth.read_sample(out_dir, int(count), int(samp), int(k))))
    else:
        main()
