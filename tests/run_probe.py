"""Run ingest + probe on a preset, for subprocess tests (kill -9): preset out workers [executor]."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

from probe_stage import STAGE as PROBE

from pipeline.config import load_domain
from pipeline.runner import Runner, RunOptions
from stages.ingest import STAGE as INGEST

if __name__ == "__main__":
    preset, out, workers = sys.argv[1], sys.argv[2], int(sys.argv[3])
    overrides = (f"runner.executor={sys.argv[4]}",) if len(sys.argv) > 4 else ()  # ray: the cluster at $RAY_ADDRESS
    stages = [INGEST, PROBE]
    cfg = load_domain(preset, stages, overrides)
    Runner(cfg, Path(out), stages, RunOptions(workers=workers, quiet=True)).run(["ingest", "probe"])
