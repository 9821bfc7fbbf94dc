"""Scaling: the same workload on the process pool and on Ray, with 1 and 2 CPUs, in one run.

The workload is the geometry chain (ingest, watertight, normalize, metrics)
on generated corals, each configuration into its own fresh folder. Ray runs
on a local cluster started for the configuration (``ray.init(num_cpus=N)``);
the cluster start is reported apart and not counted, the per-stage node
checks and worker warm-up are. BLAS threads are pinned to 1 so a worker is
one CPU. Targets (issue 12): Ray 2 CPUs >= 1.8x Ray 1 CPU, Ray within 10%
of the process pool.

    python bench/scale.py [--count N]
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"
os.environ.setdefault("RAY_worker_niceness", "0")  # as the executor sets for a local cluster

import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
_old = os.environ.get("PYTHONPATH")
os.environ["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + ([_old] if _old else []))  # Ray workers import this checkout

from pipeline.config import load_domain  # noqa: E402
from pipeline.registry import STAGES  # noqa: E402
from pipeline.runner import Runner, RunOptions  # noqa: E402

WORKLOAD = ["ingest", "watertight", "normalize", "metrics"]


def run_once(executor: str, cpus: int, count: int, out: Path) -> tuple[float, float]:
    """(seconds for the workload, seconds to start the cluster)."""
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


def main() -> None:
    count = int(sys.argv[sys.argv.index("--count") + 1]) if "--count" in sys.argv else 8
    times = {}
    with tempfile.TemporaryDirectory() as tmp:
        for executor in ("process", "ray"):
            for cpus in (1, 2):
                secs, start = run_once(executor, cpus, count, Path(tmp) / f"{executor}{cpus}")
                times[(executor, cpus)] = secs
                extra = f" (cluster start {start:.1f} s, not counted)" if executor == "ray" else ""
                print(f"{executor:8s} {cpus} CPU: {secs:6.1f} s for {count} corals x {len(WORKLOAD)} stages{extra}")
    print(f"ray 2 CPUs vs ray 1 CPU:        x{times[('ray', 1)] / times[('ray', 2)]:.2f} (target >= 1.8)")
    print(f"process 2 vs process 1:         x{times[('process', 1)] / times[('process', 2)]:.2f}")
    for cpus in (1, 2):
        ratio = times[("ray", cpus)] / times[("process", cpus)]
        print(f"ray / process pool, {cpus} CPU:    {ratio:.2f} (target <= 1.10)")


if __name__ == "__main__":
    main()
