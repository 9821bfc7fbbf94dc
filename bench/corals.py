"""Seconds per coral per family of the procedural generator.

Builds ``--n`` corals of every family (seeds 0..n-1, unit scale) and prints
the median and max build time and face count, against a baseline in the same
command: a trimesh icosphere of the same face count (the cheapest closed mesh
of that size), so the ratio says what the family's growth costs.

    python bench/corals.py [--n 3] [--json PATH]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import trimesh

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from report import Figures, json_path  # noqa: E402

from stages.generators import corals  # noqa: E402


def main() -> None:
    n = int(sys.argv[sys.argv.index("--n") + 1]) if "--n" in sys.argv else 3
    out = json_path()
    figs = Figures("bench/corals.py", "Procedural corals: seconds per coral")
    print(f"{'family':12s} {'median s':>9s} {'max s':>7s} {'faces':>8s} {'icosphere s':>12s} {'ratio':>7s}")
    for fam in corals.FAMILIES:
        times, faces = [], []
        for seed in range(n):
            t0 = time.perf_counter()
            m = corals.build({"family": fam, "seed": seed, "scale": 1.0, "stretch": [1.0, 1.0, 1.0]})
            times.append(time.perf_counter() - t0)
            faces.append(len(m.faces))
        sub = int(np.clip(np.round(np.log(np.median(faces) / 20) / np.log(4)), 0, 7))
        t0 = time.perf_counter()
        trimesh.creation.icosphere(subdivisions=sub)
        base = time.perf_counter() - t0
        print(
            f"{fam:12s} {np.median(times):9.2f} {max(times):7.2f} {int(np.median(faces)):8d} {base:12.3f} "
            f"{np.median(times) / max(base, 1e-6):7.0f}x"
        )
        figs.add(f"{fam}: median s per coral ({int(np.median(faces))} faces)", float(np.median(times)), "s")
        figs.add(f"{fam}: icosphere of the same faces (baseline)", base, "s")
    figs.write(out)


if __name__ == "__main__":
    main()
