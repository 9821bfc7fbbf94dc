"""Benchmark figures as JSON, and ``docs/benchmarks.md`` written from them.

Every ``bench/*.py`` takes ``--json PATH``: besides printing its table it writes
the figures it printed to PATH, with the command, the date and the machine
(``Figures`` below). The results kept in the repository are
``bench/results/<bench>.json``; this script turns them into
``docs/benchmarks.md`` so no figure is typed twice:

    python bench/sizes.py --count 2 --json bench/results/sizes.json
    python bench/report.py            # rewrites docs/benchmarks.md
    python bench/report.py --check    # exit 1 when docs/benchmarks.md is out of date

A result file is ``{"bench", "command", "date", "machine", "title", "notes",
"figures": [{"name", "value", "unit"}]}``; ``value`` is a number or, for
figures carried over from the README before the JSON files existed, the text
as it was measured and written.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results"
DOC = ROOT / "docs" / "benchmarks.md"
# order of the sections in docs/benchmarks.md; files not named here follow, sorted
ORDER = ("make_dataset", "geometry", "pymeshlab_study", "render", "recon", "browser", "corals", "sizes", "scale")


def json_path(argv: list[str] | None = None) -> Path | None:
    """The value of ``--json PATH`` in argv (default ``sys.argv``), or None."""
    argv = sys.argv if argv is None else argv
    if "--json" not in argv:
        return None
    i = argv.index("--json")
    if i + 1 >= len(argv) or argv[i + 1].startswith("--"):
        raise SystemExit("--json needs a path: --json bench/results/NAME.json")
    return Path(argv[i + 1])


def machine() -> str:
    """One line naming this machine: CPUs, architecture, OS, Python, load average."""
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return (
        f"{os.cpu_count()} CPUs {platform.machine()}, {platform.system()} {platform.release()}, "
        f"Python {platform.python_version()}, load average {load:.1f} at the end"
    )


class Figures:
    """The figures one benchmark run printed, written as JSON by ``write``."""

    def __init__(self, bench: str, title: str):
        self.bench, self.title = bench, title
        self.figures: list[dict] = []
        self.notes: list[str] = []

    def add(self, name: str, value, unit: str = "") -> None:
        """One figure: ``value`` a number (rounded to 4 significant digits) or a short text."""
        if isinstance(value, float):
            value = float(f"{value:.4g}")
        self.figures.append({"name": name, "value": value, "unit": unit})

    def note(self, text: str) -> None:
        self.notes.append(text)

    def write(self, path: Path | None) -> None:
        """Write the figures to ``path`` (nothing when None), with command, UTC date and machine."""
        if path is None:
            return
        doc = {
            "bench": self.bench,
            "title": self.title,
            "command": "python " + " ".join([self.bench, *_without_json(sys.argv[1:])]),
            "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d"),
            "machine": machine(),
            "notes": self.notes,
            "figures": self.figures,
        }
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(doc, indent=1, ensure_ascii=False) + "\n")
        print(f"figures written to {path}")


def _without_json(args: list[str]) -> list[str]:
    out, skip = [], False
    for a in args:
        if skip:
            skip = False
        elif a == "--json":
            skip = True
        else:
            out.append(a)
    return out


def _value(fig: dict) -> str:
    v = fig["value"]
    text = f"{v:,}" if isinstance(v, int) and not isinstance(v, bool) else str(v)
    if fig["unit"] == "x":  # a ratio
        return f"×{text}"
    return f"{text} {fig['unit']}".strip()


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def load_results(folder: Path = RESULTS) -> list[dict]:
    """Every ``*.json`` under folder, in ``ORDER`` first."""
    found = {p.stem: json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))}
    names = [n for n in ORDER if n in found] + sorted(n for n in found if n not in ORDER)
    return [found[n] for n in names]


def render(results: list[dict]) -> str:
    """The text of docs/benchmarks.md."""
    lines = [
        "# Benchmarks",
        "",
        "<!-- written by `python bench/report.py` from bench/results/*.json: do not edit by hand -->",
        "",
        "Each section is one `bench/*.py` run: its command, date and machine, then its figures, as the "
        "script wrote them with `--json`. Timings taken on a shared machine are read as ratios against the "
        "baseline run in the same command. To refresh one: "
        "`python bench/NAME.py --json bench/results/NAME.json && python bench/report.py` "
        "(`make bench JSON=1` refreshes all). What the figures were before: [CHANGELOG](../CHANGELOG.md).",
        "",
    ]
    for r in results:
        lines += [f"## {r['title']}", "", f"`{r['command']}` — {r['date']}, {r['machine']}", ""]
        lines += ["| figure | value |", "|---|---|"]
        lines += [f"| {_cell(f['name'])} | {_cell(_value(f))} |" for f in r["figures"]]
        lines.append("")
        for n in r.get("notes", []):
            lines += [n, ""]
    return "\n".join(lines).rstrip("\n") + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="exit 1 when docs/benchmarks.md is out of date")
    args = ap.parse_args(argv)
    text = render(load_results())
    if args.check:
        if not DOC.is_file() or DOC.read_text() != text:
            print(f"{DOC.relative_to(ROOT)} is out of date: run python bench/report.py")
            return 1
        print(f"{DOC.relative_to(ROOT)} is up to date")
        return 0
    DOC.write_text(text)
    print(f"wrote {DOC.relative_to(ROOT)} from {len(list(RESULTS.glob('*.json')))} result files")
    return 0


if __name__ == "__main__":
    sys.exit(main())
