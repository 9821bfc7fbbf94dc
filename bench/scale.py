"""Scaling: the same workload on the process pool and on Ray, with 1 and 2 CPUs, in one run.

The workload is the geometry chain (ingest, watertight, normalize, metrics)
on generated corals, each configuration into its own fresh folder. Ray runs
on a local cluster started for the configuration (``ray.init(num_cpus=N)``);
the cluster start is reported apart and not counted, the per-stage node
checks and worker warm-up are. BLAS and libigl threads are pinned to 1 so
a worker is one CPU (libigl would otherwise run a 1-CPU worker on both
cores). Targets (issue 12): Ray 2 CPUs >= 1.8x Ray 1 CPU, Ray within 10% of
the process pool.

This machine's own ceiling for the workload is measured in the same run,
with no executor at all: half the corals in one process, then the same half
in two processes side by side (``ceiling = 2 x solo / pair``). On a shared
2-core VM that ceiling moves from run to run (measured 1.6 to 1.9), so each
configuration runs ``--reps`` times, interleaved, and the medians are
compared.

    python bench/scale.py [--count N (96)] [--reps R (2)] [--json PATH]
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "IGL_NUM_THREADS"):
    os.environ[_v] = "1"
os.environ.setdefault("RAY_worker_niceness", "0")  # as the executor sets for a local cluster

import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
_old = os.environ.get("PYTHONPATH")
os.environ["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + ([_old] if _old else []))  # Ray workers import this checkout

from report import Figures, json_path  # noqa: E402

from pipeline.config import load_domain  # noqa: E402
from pipeline.registry import STAGES  # noqa: E402
from pipeline.runner import Runner, RunOptions  # noqa: E402

WORKLOAD = ["ingest", "watertight", "normalize", "metrics"]
CONFIGS = [("process", 1), ("process", 2), ("ray", 1), ("ray", 2)]


def _arg(name: str, default: int) -> int:
    return int(sys.argv[sys.argv.index(name) + 1]) if name in sys.argv else default


def run_once(executor: str, cpus: int, count: int, out: Path) -> tuple[float, float]:
    """(seconds for the workload, seconds to start the cluster); ``cpus`` 0: in this process."""
    start = 0.0
    if executor == "ray":
        import ray

        t = time.perf_counter()
        ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False, configure_logging=False)
        start = time.perf_counter() - t
    try:
        cfg = load_domain("corals", STAGES, (f"ingest.count={count}", f"runner.executor={executor}",
                                             "runner.memory_mb=2048"))
        r = Runner(cfg, out, options=RunOptions(workers=cpus, quiet=True))
        t = time.perf_counter()
        r.run(WORKLOAD)
        secs = time.perf_counter() - t
        failed = sum(r.results[s].counts["failed"] for s in WORKLOAD)
        if failed:
            raise SystemExit(f"{executor} x{cpus}: {failed} failed assets")
    finally:
        if executor == "ray":
            import ray

            ray.shutdown()
    return secs, start


def ceiling(count: int, tmp: Path, rep: int) -> float:
    """This machine's parallel speed-up for the workload without an executor:
    2 x (one in-process run of ``count`` corals) / (two such runs side by side),
    each child timing its own run after its imports (a pair starts together)."""
    def solo(tag: str) -> subprocess.Popen:
        p = subprocess.Popen([sys.executable, __file__, "--solo", str(tmp / f"solo{rep}{tag}"), str(count)],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert p.stdout.readline().strip() == "ready"
        return p

    def go(procs: list) -> float:
        for p in procs:
            p.stdin.write("go\n")
            p.stdin.flush()
        return max(float(p.communicate()[0]) for p in procs)

    one = go([solo("a")])
    return 2 * one / go([solo("b"), solo("c")])


def main() -> None:
    if "--solo" in sys.argv:  # one in-process run (a child of ceiling())
        i = sys.argv.index("--solo")
        print("ready", flush=True)
        sys.stdin.readline()
        print(run_once("inprocess", 0, int(sys.argv[i + 2]), Path(sys.argv[i + 1]))[0])
        return
    count, reps = _arg("--count", 96), _arg("--reps", 2)
    out = json_path()
    figs = Figures("bench/scale.py", "Scaling: process pool and Ray at 1 and 2 CPUs")
    times: dict = {c: [] for c in CONFIGS}
    ceilings = []
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(reps):
            for executor, cpus in CONFIGS:
                secs, start = run_once(executor, cpus, count, Path(tmp) / f"{executor}{cpus}-{rep}")
                times[(executor, cpus)].append(secs)
                extra = f" (cluster start {start:.1f} s, not counted)" if executor == "ray" else ""
                print(f"rep {rep}: {executor:8s} {cpus} CPU: {secs:6.1f} s for {count} corals x {len(WORKLOAD)} "
                      f"stages{extra}", flush=True)
            ceilings.append(ceiling(count // 2, Path(tmp), rep))
            print(f"rep {rep}: machine ceiling (2 in-process runs of {count // 2} corals side by side): "
                  f"x{ceilings[-1]:.2f}", flush=True)
    med = {c: statistics.median(v) for c, v in times.items()}
    print(f"\nmedians of {reps} runs, {count} corals x {len(WORKLOAD)} stages:")
    for (executor, cpus), secs in med.items():
        print(f"  {executor:8s} {cpus} CPU: {secs:6.1f} s")
        figs.add(f"{executor} {cpus} CPU: median of {reps} runs, {count} corals x {len(WORKLOAD)} stages", secs, "s")
    ray_x, pool_x, top = med[("ray", 1)] / med[("ray", 2)], med[("process", 1)] / med[("process", 2)], \
        statistics.median(ceilings)
    print(f"ray 2 CPUs vs ray 1 CPU:        x{ray_x:.2f} (target >= 1.8)")
    print(f"process 2 vs process 1:         x{pool_x:.2f}")
    print(f"machine ceiling, no executor:   x{top:.2f} (runs: {', '.join(f'{c:.2f}' for c in ceilings)}); "
          f"ray reaches {ray_x / top:.0%} of it, the pool {pool_x / top:.0%}")
    for cpus in (1, 2):
        ratio = med[("ray", cpus)] / med[("process", cpus)]
        print(f"ray / process pool, {cpus} CPU:    {ratio:.2f} (target <= 1.10)")
        figs.add(f"ray / process pool, {cpus} CPU (target <= 1.10)", ratio, "x")
    figs.add("ray 2 CPUs / ray 1 CPU (target >= 1.8)", ray_x, "x")
    figs.add("process pool 2 CPUs / 1 CPU", pool_x, "x")
    figs.add("machine ceiling, no executor (median of the runs)", top, "x")
    figs.write(out)


if __name__ == "__main__":
    main()
