"""The summary a run command prints: per stage what this run did, then what holds assets back."""

from __future__ import annotations

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from pipeline.report import held_back


def print_summary(console: Console, runner, kw: dict | None = None) -> None:
    """The table of what this run did per stage, what holds assets back, skipped stages, where it wrote."""
    table = Table(title=f"{runner.domain.name}: this run", show_edge=False)
    for col in (
        "stage",
        "inputs",
        "done before",
        "ok",
        "rejected",
        "failed",
        "top reasons",
        "slots",
        "seconds",
        "MB/asset",
    ):
        table.add_column(col)
    for name, r in runner.results.items():
        reasons = ", ".join(f"{k} {v}" for k, v in r.reasons.most_common(3))
        per = r.bytes_per_asset()
        table.add_row(
            name,
            str(r.inputs),
            str(r.skipped),
            str(r.counts["ok"]),
            str(r.counts["rejected"]),
            str(r.counts["failed"]),
            reasons,
            "" if r.slots is None else f"{r.slots}" + (" (memory)" if r.slots_limited_by == "memory" else ""),
            f"{r.seconds:.1f}",
            f"{per / 1e6:.2f}" if per else "",
        )
    console.print(table)
    kw = kw or {"domain": runner.domain.name, "out": runner.root.parent}
    args = (kw["domain"], kw["out"], kw.get("source"), kw.get("overrides") or ())
    for line in held_back(runner.results, runner.root, *args):
        console.print(line, highlight=False, markup=False)
    for name, why in runner.skipped.items():
        console.print(f"[yellow]skipped {name}:[/] {escape(why)}", highlight=False)
    console.print(f"wrote {runner.root} (run {runner.run_id}; log runs/{runner.run_id}.log)", highlight=False)
