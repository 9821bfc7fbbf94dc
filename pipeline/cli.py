"""The ``volsurf`` command line: a thin layer over :mod:`pipeline.runner` and, for
the read-only commands, :mod:`pipeline.dataset`.

Library code raises typed exceptions; only this module prints them and
picks exit codes (0 done, 1 problems found or --fail-fast stopped, 2 bad
configuration or input).
"""

from __future__ import annotations

import inspect
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from manifests import remote
from pipeline.config import check_out, load_domain
from pipeline.dataset import Dataset
from pipeline.errors import USER_ERRORS, ConfigError
from pipeline.progress import StageProgress
from pipeline.recorded import Basis, account, as_overrides, basis
from pipeline.registry import STAGES, stages_to
from pipeline.run_summary import print_summary
from pipeline.runner import FailFast, Runner, RunOptions, Terminated

app = typer.Typer(
    help="volsurf: build datasets of scale-normalized volume and surface area from 3D meshes.",
    no_args_is_help=True,
    add_completion=False,
)
# scripts and CI get a wide, unwrapped table
console = Console(soft_wrap=True, width=None if sys.stdout.isatty() else 160)
err = Console(stderr=True, soft_wrap=True)

DEFAULT_DOMAIN = "corals"

# Options shared by every command, defined once.
DomainOpt = Annotated[
    str, typer.Option("--domain", "-d", help="Domain preset name (see pipeline/domains/) or a path to a .toml preset.")
]
OutOpt = Annotated[
    Path,
    typer.Option(
        "--out",
        "-o",
        parser=remote.as_root,
        help="Dataset root; the domain writes to OUT/<domain>/. A folder, file://PATH, or s3://BUCKET/PREFIX "
        "(gs:// too; packed layout; docs/storage.md).",
    ),
]
SourceOpt = Annotated[
    str | None, typer.Option("--source", help="Folder of meshes or s3://BUCKET/PREFIX (replaces the preset's).")
]
WorkersOpt = Annotated[
    int | None,
    typer.Option(
        "--workers",
        "-w",
        help="Worker processes; 0 runs in this process (debugging). Default: the preset's runner.workers "
        "(usable CPUs). "
        "On Ray: at most N tasks at a time (a local instance gets N CPUs); default there: the cluster's slots.",
    ),
]
LimitOpt = Annotated[int | None, typer.Option("--limit", help="Process at most this many assets (in id order).")]
ForceOpt = Annotated[bool, typer.Option("--force", help="Re-run assets even when they are done.")]
FailFastOpt = Annotated[bool, typer.Option("--fail-fast", help="Stop at the first failed asset (exit code 1).")]
ShardOpt = Annotated[
    str | None,
    typer.Option("--shard", help="Run only shard I of N, written I/N with 0 <= I < N (assets split by id hash)."),
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--set", help="Override a config value: stage.field=value (TOML value), runner.field=value, seed=N. Repeatable."
    ),
]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar; print only the summary.")]
ExecutorOpt = Annotated[
    str | None,
    typer.Option("--executor", help="Where assets run: process (default), ray or inprocess; sets runner.executor."),
]
RayAddressOpt = Annotated[
    str | None,
    typer.Option(
        "--ray-address",
        help="Ray cluster to join (host:6379 or ray://host:10001); default $RAY_ADDRESS, else a local cluster. "
        "Sets runner.ray.address.",
    ),
]
RetryOpt = Annotated[
    bool, typer.Option("--retry-failed", help="Try again assets that gave up (failed runner.max_attempts times).")
]
PresetOpt = Annotated[
    str | None,
    typer.Option(
        "--preset",
        help="A domain preset (name or .toml path) whose keys go on top of the folder's recorded config "
        "(config.json); the command says what it would re-run.",
    ),
]
OnlyOpt = Annotated[
    list[str] | None,
    typer.Option("--only", help="Run only this asset id (repeatable); retries it even when it gave up."),
]
ToOpt = Annotated[
    str | None,
    typer.Option(
        "--to",
        help="Stop after this stage: one command and one executor start for the leading stages "
        "(e.g. --to metrics: the labels without renders).",
    ),
]


def parse_shard(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise ConfigError(f"--shard {text!r}: expected I/N, e.g. --shard 0/4") from None
    if not (n >= 1 and 0 <= i < n):
        raise ConfigError(f"--shard {text!r}: need 0 <= I < N")
    return i, n


def make_runner(
    domain,
    out,
    source,
    workers,
    limit,
    force,
    fail_fast,
    shard,
    overrides,
    quiet,
    executor=None,
    ray_address=None,
    retry_failed=False,
    only=None,
) -> Runner:
    overrides = tuple(overrides or ())
    if executor is not None:
        overrides += (f"runner.executor={executor}",)
    if ray_address is not None:
        overrides += (f'runner.ray.address="{ray_address}"',)
    cfg = load_domain(domain, STAGES, overrides, source)
    opts = RunOptions(
        workers=workers,
        limit=limit,
        force=force,
        fail_fast=fail_fast,
        shard=parse_shard(shard),
        quiet=quiet,
        retry_failed=retry_failed,
        only=tuple(only) if only else None,
    )
    return Runner(cfg, out, options=opts)


def reader(domain, out, source, overrides, preset=None) -> Dataset:
    """The domain folder, for the commands that only read it (status, validate, export, card,
    failures, view), judged against its recorded config with ``preset`` and ``overrides`` on
    top: no run id, no run log."""
    return read_basis(domain, out, source, overrides, preset)[0]


def read_basis(domain, out, source, overrides, preset=None) -> tuple[Dataset, Basis]:
    """The domain folder under its recorded config and layers, and that config's account."""
    b = basis(domain, out, STAGES, tuple(overrides or ()), source, preset)
    return Dataset(b.config, out), b


def _say_basis(ds: Dataset, b: Basis, always: bool = False) -> None:
    """What config a read-only command judged the folder by and what a layer would re-run."""
    for line in account(b, ds, always):
        console.print(line, highlight=False, markup=False)


def _fail(message: str, code: int) -> None:
    err.print(f"[red]error:[/] {escape(message)}", highlight=False)  # messages may hold [brackets]: pip install 'x[y]'
    raise typer.Exit(code)


def _execute(stage_names: list[str], **kw) -> None:
    try:
        runner = make_runner(**kw)
        check_out(runner.root)
        with StageProgress(quiet=kw["quiet"]) as progress:
            runner.run(stage_names, progress)
    except FailFast as exc:
        print_summary(console, runner, kw)
        _fail(str(exc), 1)
    except Terminated as exc:  # SIGTERM: what finished was written and the run record closed
        print_summary(console, runner)
        _fail(f"{exc}: finished assets are kept; rerun the same command to go on", exc.exit_code)
    except USER_ERRORS as exc:
        _fail(str(exc), 2)
    print_summary(console, runner, kw)


def _run_command(stage_names: list[str], upto: bool = False):
    """A command running ``stage_names`` with the shared options; ``upto`` adds ``--to STAGE``."""

    def command(
        domain: DomainOpt = DEFAULT_DOMAIN,
        out: OutOpt = Path("data"),
        source: SourceOpt = None,
        workers: WorkersOpt = None,
        limit: LimitOpt = None,
        force: ForceOpt = False,
        fail_fast: FailFastOpt = False,
        shard: ShardOpt = None,
        set_: SetOpt = None,
        quiet: QuietOpt = False,
        executor: ExecutorOpt = None,
        ray_address: RayAddressOpt = None,
        retry_failed: RetryOpt = False,
        only: OnlyOpt = None,
        to: ToOpt = None,
    ):
        try:
            names = stages_to(stage_names, to)
        except ConfigError as exc:
            _fail(str(exc), 2)
        _execute(
            names,
            domain=domain,
            out=out,
            source=source,
            workers=workers,
            limit=limit,
            force=force,
            fail_fast=fail_fast,
            shard=shard,
            overrides=set_,
            quiet=quiet,
            executor=executor,
            ray_address=ray_address,
            retry_failed=retry_failed,
            only=only,
        )

    if not upto:  # a one-stage command has nothing to stop after
        sig = inspect.signature(command)
        command.__signature__ = sig.replace(parameters=[p for p in sig.parameters.values() if p.name != "to"])
    return command


for _st in STAGES:
    app.command(name=_st.name, help=f"{_st.doc} (stage '{_st.name}', needs: {_st.needs or 'a source'})")(
        _run_command([_st.name])
    )
app.command(name="run", help="Run every stage in order (or up to --to), each on what the one before it passed.")(
    _run_command([s.name for s in STAGES], upto=True)
)


FORMAT_HELP = (
    "parquet (dataset.parquet only), hf (a Hugging Face dataset folder in export/hf) or webdataset "
    "(tar shards in export/webdataset); each writes dataset.parquet too."
)

QA_HELP = "QA marks saved from the card's page (qa.json, a file or s3://BUCKET/KEY): drop the assets marked exclude."
RRD_HELP = "Where to write the recording, a file or s3://BUCKET/KEY (default OUT/<domain>/rerun/<asset_id>.rrd)."


@app.command("export")
def export_cmd(
    domain: DomainOpt = DEFAULT_DOMAIN,
    out: OutOpt = Path("data"),
    source: SourceOpt = None,
    set_: SetOpt = None,
    preset: PresetOpt = None,
    require: Annotated[
        list[str] | None, typer.Option("--require", help="Keep only complete rows: --require features.")
    ] = None,
    qa: Annotated[Path | None, typer.Option("--qa", parser=remote.as_root, help=QA_HELP)] = None,
    fmt: Annotated[str, typer.Option("--format", "-f", help=FORMAT_HELP)] = "parquet",
):
    """Write the trainer table dataset.parquet (one row per sample: ground truth, views, points, features,
    split), and with --format an hf or webdataset copy."""
    from pipeline.card.qa import load_qa
    from pipeline.export import FORMATS, export, export_as

    bad = [r for r in (require or []) if r != "features"]
    try:
        if bad:
            raise ConfigError(f"--require {bad[0]!r}: only 'features' can be required")
        if fmt not in FORMATS:
            raise ConfigError(f"--format {fmt!r}: use one of {', '.join(FORMATS)}")
        ds, b = read_basis(domain, out, source, set_, preset)
        check_out(ds.root)
        _say_basis(ds, b)
        marks = load_qa(qa, ds.domain.name) if qa is not None else None
        table, path = export(ds, ds.domain.export, require_features="features" in (require or []), qa=marks)
        folder = export_as(ds, table, fmt, ds.domain.export)
    except USER_ERRORS as exc:
        _fail(str(exc), 2)
    splits = table.column("split").to_pylist()
    feats = sum(table.column("has_features").to_pylist())
    excluded = f"; {len(marks.excluded())} excluded by QA marks" if marks is not None else ""
    counts = ", ".join(f"{s} {splits.count(s)}" for s in dict.fromkeys(splits))
    assets = len(set(table.column("asset_id").to_pylist()))
    console.print(
        f"wrote {path}: {table.num_rows} samples of {assets} assets ({counts or 'empty'}; "
        f"{feats} with features{excluded})",
        highlight=False,
    )
    if folder:
        console.print(f"wrote {folder} ({fmt})", highlight=False)


@app.command("card")
def card_cmd(
    domain: DomainOpt = DEFAULT_DOMAIN,
    out: OutOpt = Path("data"),
    source: SourceOpt = None,
    set_: SetOpt = None,
    preset: PresetOpt = None,
):
    """Write the dataset card to OUT/<domain>/card/: index.html (browser, QA marks), card.md, plots, contact sheet."""
    from pipeline.card import write_card
    from pipeline.report import status

    try:
        ds, b = read_basis(domain, out, source, set_, preset)
        check_out(ds.root)
        _say_basis(ds, b)
        folder = write_card(ds, status(ds))
    except USER_ERRORS as exc:
        _fail(str(exc), 2)
    console.print(
        f"wrote {folder}/index.html (open it in a browser), card.md, histograms.png, volume_area.png, "
        f"reasons.png, contact_sheet.png",
        highlight=False,
    )


@app.command("view")
def view_cmd(
    asset_id: Annotated[str, typer.Argument(help="Asset id (or a unique prefix of it), as on the card's page.")],
    domain: DomainOpt = DEFAULT_DOMAIN,
    out: OutOpt = Path("data"),
    source: SourceOpt = None,
    set_: SetOpt = None,
    preset: PresetOpt = None,
    rrd: Annotated[Path | None, typer.Option("--rrd", parser=remote.as_root, help=RRD_HELP)] = None,
    spawn: Annotated[bool, typer.Option("--spawn", help="Open the Rerun viewer on the recording.")] = False,
):
    """Write a Rerun recording (.rrd) of one asset: GT mesh, cameras as pinholes, images, masks, depth, point cloud."""
    from pipeline.view import (
        require_rerun,
        resolve_asset,
        spawn_viewer,
        write_recording,
    )

    try:
        require_rerun()
        ds, b = read_basis(domain, out, source, set_, preset)
        _say_basis(ds, b)
        full = resolve_asset(ds, asset_id)
        path = rrd or ds.root / "rerun" / f"{full}.rrd"
        info = write_recording(ds, full, path)
        if spawn:
            spawn_viewer(Path(info["local"]))
    except USER_ERRORS as exc:
        _fail(str(exc), 2)
    copy = f"; a copy in {info['local']}" if info["local"] != str(path) else ""
    console.print(
        f"wrote {path}{copy}: {'mesh, ' if info['mesh'] else ''}{info['cameras']} cameras, {info['images']} images, "
        f"{info['points']} points" + ("" if spawn else f" (open it: rerun {info['local']})"),
        highlight=False,
    )


@app.command("status")
def status_cmd(
    domain: DomainOpt = DEFAULT_DOMAIN,
    out: OutOpt = Path("data"),
    source: SourceOpt = None,
    set_: SetOpt = None,
    preset: PresetOpt = None,
):
    """Per stage: ok / rejected / failed / pending counts, the yield (ok share of the decided) and the top reasons."""
    from pipeline.report import status

    try:
        ds, b = read_basis(domain, out, source, set_, preset)
        rows = status(ds)
    except USER_ERRORS as exc:
        _fail(str(exc), 2)
    table = Table(title=f"{ds.domain.name} — {ds.root}", show_edge=False)
    for col in ("stage", "ok", "rejected", "failed", "pending", "stale", "yield", "top reasons"):
        table.add_column(col)
    for s in rows:
        reasons = ", ".join(f"{k} {v}" for k, v in s.reasons)
        pending = "?" if s.pending is None else str(s.pending)
        share = "-" if s.yield_share is None else f"{s.yield_share:.0%}"
        table.add_row(s.stage, str(s.ok), str(s.rejected), str(s.failed), pending, str(s.stale), share, reasons)
    console.print(table)
    for s in rows:
        if s.note:
            console.print(f"{s.stage}: pending unknown: {s.note}", highlight=False)
        if s.passing:
            console.print(f"{s.stage}: does not apply to {s.passing} asset(s) (they pass it by)", highlight=False)
    from pipeline.report import census_line

    if census_line(ds):
        console.print(f"source census: {census_line(ds)}", highlight=False)
    _say_basis(ds, b, always=True)


@app.command("failures")
def failures_cmd(
    domain: DomainOpt = DEFAULT_DOMAIN,
    out: OutOpt = Path("data"),
    source: SourceOpt = None,
    set_: SetOpt = None,
    preset: PresetOpt = None,
    show: Annotated[int, typer.Option("--show", help="Asset ids listed per reason.")] = 5,
):
    """Failed assets grouped by stage and reason, with a stderr tail and the command that reproduces one in-process."""
    from pipeline.report import failures, reproduce_command

    try:
        ds, b = read_basis(domain, out, source, set_, preset)
        groups = failures(ds)
        # the stage command rebuilds the config from the preset: give it what the folder was built with
        built = as_overrides(load_domain(domain, STAGES), b.config)
    except USER_ERRORS as exc:
        _fail(str(exc), 2)
    _say_basis(ds, b)
    if not groups:
        console.print(f"{ds.root}: no failed assets", highlight=False)
        return
    for g in groups:
        extra = (
            f" (last tries: {', '.join(f'{k} {v}' for k, v in g.last_reasons.most_common())})" if g.last_reasons else ""
        )
        console.print(
            f"[bold]{g.stage}: {g.reason}[/] — {len(g.assets)} asset(s), attempts up to {max(g.attempts)}{extra}",
            highlight=False,
        )
        ids = ", ".join(g.assets[:show]) + (f" … (+{len(g.assets) - show})" if len(g.assets) > show else "")
        console.print(f"  assets: {ids}", highlight=False)
        tail = g.tail()
        if tail:
            console.print(
                "  error (" + g.assets[0] + "):\n" + "\n".join("    " + ln for ln in tail.splitlines()),
                highlight=False,
                markup=False,
            )
        console.print(
            "  reproduce: " + reproduce_command(g.stage, g.assets[0], domain, out, None, tuple(built)),
            highlight=False,
            markup=False,
        )


@app.command("validate")
def validate_cmd(
    domain: DomainOpt = DEFAULT_DOMAIN,
    out: OutOpt = Path("data"),
    set_: SetOpt = None,
    preset: PresetOpt = None,
):
    """Check a domain folder: manifests readable, no duplicate rows, every artifact present."""
    from pipeline.report import validate

    try:
        ds, b = read_basis(domain, out, None, set_, preset)
        problems = validate(ds)
    except USER_ERRORS as exc:
        _fail(str(exc), 2)
    _say_basis(ds, b)
    if problems:
        for p in problems:
            err.print(f"[red]invalid:[/] {p}", highlight=False)
        raise typer.Exit(1)
    console.print(f"{ds.root}: valid", highlight=False)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
