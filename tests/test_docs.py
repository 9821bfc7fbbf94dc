"""The README is a front door and the docs are true: size, links, code blocks, figures.

Code blocks of README.md and docs/*.md are run as far as they can be on a test
machine: every ``volsurf`` command line is parsed by the real CLI and its
``--domain``/``--set``/``--source``/``--shard`` resolved by the real config
loader (a wrong command, option, key or value fails here), every ``make``
line names a real target and variable, and every TOML block loads as a preset.
The Python examples of ``manifests/README.md`` run in test_export.py and
test_reconstruct.py.
"""

from __future__ import annotations

import importlib.util
import re
import shlex
import sys
import unicodedata
from pathlib import Path

import pytest
import typer

from pipeline.cli import app, parse_shard
from pipeline.config import load_domain
from pipeline.errors import ConfigError
from pipeline.registry import STAGES

REPO = Path(__file__).resolve().parent.parent
README_MAX_LINES = 150  # issue 19: the README is a front door
FIRST_SCREEN_LINES = 40  # what a terminal or a repository page shows before scrolling
DOCS = sorted((REPO / "docs").glob("*.md"))
PAGES = [REPO / "README.md", REPO / "CHANGELOG.md", REPO / "ARCHITECTURE.md", *DOCS]
# values for the shell variables the examples use (the Slurm array, the Ray head)
SHELL_VARS = {"SLURM_ARRAY_TASK_ID": "3", "SLURM_ARRAY_TASK_COUNT": "32", "SLURM_CPUS_PER_TASK": "16"}
# programs the examples call that are not volsurf or make: shown, not run here
OTHER_PROGRAMS = {"ray", "export", "sbatch", "rerun", "mv", "xdg-open", "pip"}


def _load_report():
    """bench/report.py (it writes docs/benchmarks.md), loaded by path: bench/ is not a package."""
    spec = importlib.util.spec_from_file_location("bench_report", REPO / "bench" / "report.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


report = _load_report()


def rel(p: Path) -> str:
    return p.relative_to(REPO).as_posix()


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = heading.strip().lower().replace("`", "")
    text = "".join(c for c in text if c in " -_" or unicodedata.category(c)[0] in "LN")
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    for m in re.finditer(r"^#{1,6} (.+)$", text, re.M):
        s = slug(m.group(1))
        n = seen.get(s, 0)
        seen[s] = n + 1
        out.add(s if n == 0 else f"{s}-{n}")
    return out


def links(page: Path) -> list[str]:
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    return re.findall(r"\]\(([^)\s]+)\)", text)


def code_blocks(page: Path) -> list[tuple[str, str]]:
    return re.findall(r"^```(\w*)\n(.*?)^```", page.read_text(), re.S | re.M)


def test_readme_is_a_front_door():
    lines = (REPO / "README.md").read_text().splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines; move sections into docs/"
    first = "\n".join(lines[:FIRST_SCREEN_LINES])
    for cmd in ("make dataset", "make test"):
        assert cmd in first, f"'{cmd}' is not in the README's first {FIRST_SCREEN_LINES} lines"


def test_every_relative_link_resolves():
    checked = 0
    for page in PAGES:
        for target in links(page):
            if re.match(r"[a-z]+:", target):
                continue
            path, _, anchor = target.partition("#")
            dest = (page.parent / path).resolve() if path else page
            assert dest.exists(), f"{rel(page)}: link {target!r} points at nothing"
            if anchor:
                assert dest.suffix == ".md", f"{rel(page)}: anchor on a non-Markdown file: {target!r}"
                assert anchor in anchors(dest), f"{rel(page)}: no heading for #{anchor} in {rel(dest)}"
            checked += 1
    assert checked > len(DOCS)


def test_every_doc_is_linked_from_the_readme_and_every_image_shown():
    readme = (REPO / "README.md").read_text()
    for doc in [*DOCS, REPO / "CHANGELOG.md", REPO / "ARCHITECTURE.md"]:
        assert f"]({rel(doc)}" in readme, f"README.md has no link to {rel(doc)}"
    shown = " ".join(" ".join(links(p)) for p in PAGES)
    for image in sorted((REPO / "docs").glob("*.png")):
        assert image.name in shown, f"docs/{image.name} is shown by no page"


def test_every_command_and_option_is_documented():
    group = typer.main.get_command(app)
    text = "\n".join(p.read_text() for p in [REPO / "README.md", *DOCS])
    for name, cmd in group.commands.items():
        assert re.search(rf"volsurf {name}\b", text), f"no page mentions 'volsurf {name}'"
        for p in cmd.params:
            long = [o for o in p.opts if o.startswith("--")]
            if long and long[0] != "--help":
                assert long[0] in text, f"'volsurf {name} {long[0]}' is documented on no page"


def logical_lines(block: str):
    for line in block.replace("\\\n", " ").splitlines():
        line = line.split(" #")[0].strip()
        if line and not line.startswith("#"):
            for part in re.split(r"&&|;", line):
                yield part.strip()


def expand(text: str) -> str:
    return re.sub(r"\$\{?(\w+)\}?", lambda m: SHELL_VARS.get(m.group(1), m.group(0)), text)


def check_volsurf(argv: list[str], where: str) -> None:
    """Parse a volsurf command line with the real CLI and resolve its config as the command would."""
    group = typer.main.get_command(app)
    name, args = argv[0], argv[1:]
    assert name in group.commands, f"{where}: no command 'volsurf {name}'"
    ctx = group.commands[name].make_context(name, list(args))
    p = ctx.params
    overrides = tuple(p.get("set_") or ())
    if p.get("executor"):
        overrides += (f"runner.executor={p['executor']}",)
    if p.get("ray_address"):
        overrides += (f'runner.ray.address="{p["ray_address"]}"',)
    load_domain(p["domain"], STAGES, overrides, p.get("source"))
    parse_shard(p.get("shard"))


def make_vars() -> tuple[set[str], set[str]]:
    text = (REPO / "Makefile").read_text()
    targets = set(re.findall(r"^([\w-]+):", text, re.M))
    variables = set(re.findall(r"^(\w+)\s*\?=", text, re.M))
    return targets, variables


def check_make(argv: list[str], where: str) -> None:
    targets, variables = make_vars()
    assigned = dict(a.split("=", 1) for a in argv if "=" in a)
    for t in (a for a in argv if "=" not in a):
        assert t in targets, f"{where}: no Makefile target {t!r}"
    for var in assigned:
        assert var in variables, f"{where}: the Makefile has no variable {var}"
    if "dataset" in argv:  # ARGS goes to every command of the target: run, export, card, status
        for cmd in ("run", "export", "card", "status"):
            check_volsurf(
                [cmd, "--domain", assigned.get("DOMAIN", "corals"), *shlex.split(assigned.get("ARGS", ""))], where
            )


def check_toml(block: str, where: str, tmp_path: Path) -> None:
    path = tmp_path / "doc_block.toml"
    path.write_text(block)
    load_domain(str(path), STAGES)


@pytest.mark.parametrize("page", [REPO / "README.md", *DOCS], ids=rel)
def test_code_blocks_run(page, tmp_path, monkeypatch):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    ran = 0
    for lang, block in code_blocks(page):
        where = f"{rel(page)} ```{lang}"
        if lang in ("bash", "sh"):
            for line in logical_lines(block):
                argv = shlex.split(expand(line))
                while argv and re.fullmatch(r"\w+=.*", argv[0]):  # VAR=value prefix
                    argv = argv[1:]
                if argv and argv[0] == "volsurf":
                    check_volsurf(argv[1:], f"{where}: {line}")
                elif argv and argv[0] == "make":
                    check_make(argv[1:], f"{where}: {line}")
                else:
                    assert argv and argv[0] in OTHER_PROGRAMS, f"{where}: {line!r}: teach tests/test_docs.py to run it"
                    continue
                ran += 1
        elif lang == "toml":
            check_toml(block, where, tmp_path)
            ran += 1
        else:
            assert lang == "", f"{where}: no runner for ```{lang} blocks in tests/test_docs.py"
    if page.name == "benchmarks.md":
        return
    if any(lang for lang, _ in code_blocks(page)):
        assert ran, f"{rel(page)}: no block was run"


def test_a_wrong_command_in_a_block_fails():
    with pytest.raises(ConfigError, match="nope"):
        check_volsurf(["run", "--domain", "corals", "--set", "nope.count=3"], "here")
    with pytest.raises(Exception, match="No such option"):  # typer vendors its own click
        check_volsurf(["status", "--workers", "2"], "here")  # status takes no --workers
    with pytest.raises(AssertionError, match="no Makefile target"):
        check_make(["datasets"], "here")


def test_benchmarks_page_is_written_from_the_results():
    results = report.load_results()
    benches = {  # the scripts (a module a bench imports, e.g. bench/kits.py, has no __main__)
        f"bench/{p.name}"
        for p in (REPO / "bench").glob("*.py")
        if p.name != "report.py" and "__main__" in p.read_text()
    }
    named = {r["bench"] for r in results}
    assert benches <= named, f"no bench/results/*.json for {sorted(benches - named)}"
    for r in results:
        assert r["date"] and r["machine"] and r["figures"], r["bench"]
    text = report.render(results)
    assert (REPO / "docs" / "benchmarks.md").read_text() == text, "docs/benchmarks.md is stale: python bench/report.py"
    for r in results:
        for f in r["figures"]:
            assert report._cell(report._value(f)) in text


def test_figures_round_trip_through_json(tmp_path, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["bench/x.py", "--n", "2", "--json", str(tmp_path / "x.json")])
    assert report.json_path() == tmp_path / "x.json"
    figs = report.Figures("bench/x.py", "X")
    figs.add("median per asset", 0.123456, "s")
    figs.add("yield", "24/25")
    figs.write(report.json_path())
    (r,) = report.load_results(tmp_path)
    assert r["command"] == "python bench/x.py --n 2" and r["figures"][0]["value"] == 0.1235
    page = report.render([r])
    assert "| median per asset | 0.1235 s |" in page and "| yield | 24/25 |" in page
