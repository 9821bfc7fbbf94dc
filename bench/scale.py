"""Scaling: the same workload through the CLI on the process pool and on a Ray cluster, 1 and 2 CPUs.

The workload is the geometry chain on generated corals, run as a user
would: ``volsurf ingest``, ``watertight``, ``normalize``, ``metrics``, one
command after another, ``--set ingest.count=N`` and otherwise the default
config, each configuration into a fresh folder. The pool runs with
``--workers N``. Ray runs on a cluster started the way docs/cluster.md says,
in its own processes (``RAY_worker_niceness=0 ray start --head --num-cpus N``,
with whatever memory the machine has free), the address passed with
``--ray-address`` and no ``--workers``: the slots are the cluster's. A
configuration's time is the four commands' wall time (each pays its start,
imports and, on Ray, joining the cluster); the cluster's start is reported
apart and not counted. Targets (issue 27): Ray 2 CPUs >= 1.8x Ray 1 CPU,
Ray within 10% of the process pool. The slots each stage ran with, and any
note the run made (memory limiting the slots), come from the run records.

This machine's own ceiling for the workload is measured in the same run,
with no executor at all: half the corals in one process, then the same half
in two processes side by side (``ceiling = 2 x solo / pair``). On a shared
2-core VM that ceiling moves from run to run (measured 1.6 to 1.9), so each
configuration runs ``--reps`` times, interleaved, and the medians are
compared.

    python bench/scale.py [--count N (96)] [--reps R (2)] [--one-command] [--no-ceiling] [--json PATH]

``--one-command`` runs the workload as one ``volsurf run --to metrics`` instead of a command a stage: one
interpreter, one executor start, one Ray job (its workers warm once).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from report import Figures, json_path

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
WORKLOAD = ["ingest", "watertight", "normalize", "metrics"]
CONFIGS = [("process", 1), ("process", 2), ("ray", 1), ("ray", 2)]
#: Seconds to wait for a head node to accept connections.
HEAD_START_S = 120.0
#: Seconds a head has to stop its processes before what is left of its session is killed.
STOP_S = 20.0
#: The CLI and the Ray workers import this checkout.
ENV = {
    **os.environ,
    "PYTHONPATH": os.pathsep.join([str(ROOT)] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else [])),
}
ENV.pop("RAY_ADDRESS", None)


#: ``--one-command``: the workload as ``volsurf run --to metrics`` (one start) instead of a command a stage.
ONE_COMMAND = "--one-command" in sys.argv
HOW = f"one `volsurf run --to {WORKLOAD[-1]}`" if ONE_COMMAND else "one `volsurf` command a stage"


def _arg(name: str, default: int) -> int:
    return int(sys.argv[sys.argv.index(name) + 1]) if name in sys.argv else default


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Head:
    """``RAY_worker_niceness=0 ray start --head --num-cpus N --block`` in its own session, on free
    ports and its own temp folder (other Ray instances on the machine are left alone); stopped by
    signalling that session, not ``ray stop`` (which stops every Ray on the machine)."""

    def __init__(self, cpus: int, tmp: Path):
        self.port = _free_port()
        ports = {
            f"--{k}": str(_free_port())
            for k in (
                "dashboard-agent-listen-port",
                "dashboard-agent-grpc-port",
                "runtime-env-agent-port",
                "metrics-export-port",
                "node-manager-port",
                "object-manager-port",
            )
        }
        self.temp = Path(tempfile.mkdtemp(prefix="rb", dir="/tmp"))  # short: Ray's socket paths have a limit
        ray = BIN / "ray" if (BIN / "ray").exists() else "ray"
        cmd = [
            str(ray),
            "start",
            "--head",
            "--port",
            str(self.port),
            "--num-cpus",
            str(cpus),
            "--block",
            "--include-dashboard=false",
            "--disable-usage-stats",
            "--temp-dir",
            str(self.temp),
            *[x for kv in ports.items() for x in kv],
        ]
        self.log = open(tmp / f"head-{self.port}.log", "w")
        t = time.perf_counter()
        self.proc = subprocess.Popen(
            cmd,
            env={**ENV, "RAY_worker_niceness": "0"},
            stdout=self.log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        self.address = f"127.0.0.1:{self.port}"
        self._wait()
        self.start_s = time.perf_counter() - t

    def _wait(self) -> None:
        code = (
            "import ray, sys; ray.init(address=sys.argv[1], log_to_driver=False, configure_logging=False); "
            "print(int(ray.cluster_resources().get('CPU', 0)))"
        )
        deadline = time.monotonic() + HEAD_START_S
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise SystemExit(f"ray start --head exited ({self.proc.returncode}); see {self.log.name}")
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=1).close()
            except OSError:
                time.sleep(0.5)
                continue
            res = subprocess.run([sys.executable, "-c", code, self.address], env=ENV, capture_output=True, text=True)
            if res.returncode == 0 and int(res.stdout.split()[-1]) > 0:
                return
            time.sleep(0.5)
        self.stop()
        raise SystemExit(f"no Ray head at {self.address} after {HEAD_START_S:g} s; see {self.log.name}")

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGTERM)  # `ray start --block` stops the processes it started
        try:
            self.proc.wait(STOP_S)
        except subprocess.TimeoutExpired:
            pass
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)  # what is left of the session this Head started
        except ProcessLookupError:
            pass
        self.proc.wait()
        self.log.close()
        subprocess.run(["rm", "-rf", str(self.temp)], check=False)


def volsurf(stage: str, out: Path, count: int, *extra: str) -> float:
    """One CLI command, as a user types it; returns its wall time."""
    exe = [str(BIN / "volsurf")] if (BIN / "volsurf").exists() else [sys.executable, "-m", "pipeline.cli"]
    cmd = [*exe, stage, "--domain", "corals", "--out", str(out), "--set", f"ingest.count={count}", "-q", *extra]
    t = time.perf_counter()
    res = subprocess.run(cmd, env=ENV, capture_output=True, text=True, cwd=out.parent)
    secs = time.perf_counter() - t
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({res.returncode}):\n{res.stdout}\n{res.stderr}")
    for line in res.stderr.splitlines():
        if line.startswith("note: "):
            print(f"    {stage}: {line}", flush=True)
    return secs


def records(out: Path) -> tuple[dict, int]:
    """Slots per stage and failed assets, from the run records."""
    slots, failed = {}, 0
    for p in sorted((out / "corals" / "runs").glob("*.json")):
        for stage, st in json.loads(p.read_text())["stages"].items():
            slots[stage] = f"{st['slots']}" + (f" ({st['slots_limited_by']})" if st.get("slots_limited_by") else "")
            failed += st["failed"]
    return slots, failed


def run_once(executor: str, cpus: int, count: int, out: Path, tmp: Path) -> tuple[float, float, dict]:
    """(seconds for the workload, seconds to start the cluster, slots per stage)."""
    head, start = None, 0.0
    if executor == "ray":
        head = Head(cpus, tmp)
        start, extra = head.start_s, ("--executor", "ray", "--ray-address", head.address)
    else:
        extra = ("--executor", "process", "--workers", str(cpus))
    out.mkdir(parents=True)
    try:
        if ONE_COMMAND:
            secs = volsurf("run", out, count, "--to", WORKLOAD[-1], *extra)
        else:
            secs = sum(volsurf(stage, out, count, *extra) for stage in WORKLOAD)
    finally:
        if head is not None:
            head.stop()
    slots, failed = records(out)
    if failed:
        raise SystemExit(f"{executor} x{cpus}: {failed} failed assets (see {out}/corals/runs)")
    return secs, start, slots


def _solo_run(out: Path, count: int) -> float:
    """The workload in this process (a child of ceiling()), one thread per library."""
    sys.path.insert(0, str(ROOT))
    from pipeline.config import load_domain
    from pipeline.registry import STAGES
    from pipeline.runner import Runner, RunOptions

    cfg = load_domain("corals", STAGES, (f"ingest.count={count}",))
    r = Runner(cfg, out, options=RunOptions(workers=0, quiet=True))
    t = time.perf_counter()
    r.run(WORKLOAD)
    return time.perf_counter() - t


def ceiling(count: int, tmp: Path, rep: int) -> float:
    """This machine's parallel speed-up for the workload without an executor:
    2 x (one in-process run of ``count`` corals) / (two such runs side by side),
    each child timing its own run after its imports (a pair starts together)."""
    one_cpu = {v: "1" for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "IGL_NUM_THREADS")}

    def solo(tag: str) -> subprocess.Popen:
        p = subprocess.Popen(
            [sys.executable, __file__, "--solo", str(tmp / f"solo{rep}{tag}"), str(count)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env={**ENV, **one_cpu},
        )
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
        print(_solo_run(Path(sys.argv[i + 1]), int(sys.argv[i + 2])))
        return
    count, reps, with_ceiling = _arg("--count", 96), _arg("--reps", 2), "--no-ceiling" not in sys.argv
    out = json_path()
    figs = Figures("bench/scale.py", "Scaling: process pool and Ray at 1 and 2 CPUs")
    figs.note(
        f"{count} corals, {' -> '.join(WORKLOAD)}: {HOW}, default config but "
        "`ingest.count`; Ray on a `ray start --head` cluster in its own processes (the memory the machine had "
        f"free), its address passed; the four commands' wall time, medians of {reps} interleaved runs"
    )
    slots_seen: dict = {}
    times: dict = {c: [] for c in CONFIGS}
    ceilings = []
    print(
        f"{count} corals, {' -> '.join(WORKLOAD)} through the CLI ({HOW}), default config; Ray on a `ray start --head` "
        f"cluster (RAY_worker_niceness=0) with the memory this machine has free; {reps} rep(s)",
        flush=True,
    )
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(reps):
            for executor, cpus in CONFIGS:
                secs, start, slots = run_once(executor, cpus, count, Path(tmp) / f"{executor}{cpus}-{rep}", Path(tmp))
                times[(executor, cpus)].append(secs)
                slots_seen[(executor, cpus)] = slots
                extra = f" (cluster start {start:.1f} s, not counted)" if executor == "ray" else ""
                print(
                    f"rep {rep}: {executor:8s} {cpus} CPU: {secs:6.1f} s{extra}; slots "
                    + ", ".join(f"{k} {v}" for k, v in slots.items()),
                    flush=True,
                )
            if with_ceiling:
                ceilings.append(ceiling(count // 2, Path(tmp), rep))
                print(
                    f"rep {rep}: machine ceiling (2 in-process runs of {count // 2} corals side by side): "
                    f"x{ceilings[-1]:.2f}",
                    flush=True,
                )
    med = {c: statistics.median(v) for c, v in times.items()}
    print(f"\nmedians of {reps} runs, {count} corals x {len(WORKLOAD)} stages (CLI wall time):")
    for (executor, cpus), secs in med.items():
        print(f"  {executor:8s} {cpus} CPU: {secs:6.1f} s")
        figs.add(f"{executor} {cpus} CPU: median of {reps} runs, {count} corals, {HOW}", secs, "s")
        figs.add(
            f"{executor} {cpus} CPU: slots a stage (last run)",
            ", ".join(f"{k} {v}" for k, v in slots_seen[(executor, cpus)].items()),
        )
    ray_x, pool_x = med[("ray", 1)] / med[("ray", 2)], med[("process", 1)] / med[("process", 2)]
    for executor in ("ray", "process"):  # each rep's own ratio: the machine's speed drifts between reps
        paired = [a / b for a, b in zip(times[(executor, 1)], times[(executor, 2)], strict=True)]
        print(f"{executor} 1 -> 2 CPUs, rep by rep: " + ", ".join(f"x{x:.2f}" for x in paired))
        figs.add(f"{executor} 2 CPUs / 1 CPU, rep by rep", ", ".join(f"{x:.2f}" for x in paired))
    print(f"ray 2 CPUs vs ray 1 CPU:        x{ray_x:.2f} (target >= 1.8)")
    print(f"process 2 vs process 1:         x{pool_x:.2f}")
    figs.add("ray 2 CPUs / ray 1 CPU (target >= 1.8)", ray_x, "x")
    figs.add("process pool 2 CPUs / 1 CPU", pool_x, "x")
    if ceilings:
        top = statistics.median(ceilings)
        print(
            f"machine ceiling, no executor:   x{top:.2f} (runs: {', '.join(f'{c:.2f}' for c in ceilings)}); "
            f"ray reaches {ray_x / top:.0%} of it, the pool {pool_x / top:.0%}"
        )
        figs.add("machine ceiling, no executor (median of the runs)", top, "x")
    for cpus in (1, 2):
        ratio = med[("ray", cpus)] / med[("process", cpus)]
        print(f"ray / process pool, {cpus} CPU:    {ratio:.2f} (target <= 1.10)")
        figs.add(f"ray / process pool, {cpus} CPU (target <= 1.10)", ratio, "x")
    figs.write(out)


if __name__ == "__main__":
    main()
