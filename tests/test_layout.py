"""The code layout the architecture notes promise: imports run pipeline → stages → manifests, no stage
computes a path from another stage's folder, and a stage takes only artifact-name constants from another."""

from __future__ import annotations

import ast
from pathlib import Path

from pipeline.registry import STAGES

REPO = Path(__file__).resolve().parent.parent
STAGE_MODULES = {st.run.__module__ for st in STAGES}


def _imports(path: Path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            yield node.module, [a.name for a in node.names]
        elif isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, []


def test_imports_run_one_way():
    below = {"manifests": ("pipeline", "stages"), "stages": ("pipeline",)}
    for layer, forbidden in below.items():
        for path in (REPO / layer).rglob("*.py"):
            for module, _ in _imports(path):
                assert module.split(".")[0] not in forbidden, f"{path.relative_to(REPO)} imports {module}"


def test_stages_take_only_artifact_names_from_each_other():
    for path in (REPO / "stages").rglob("*.py"):
        rel = path.relative_to(REPO).with_suffix("").as_posix().replace("/", ".")
        own = rel.removesuffix(".__init__")
        for module, names in _imports(path):
            if module in STAGE_MODULES and not own.startswith(module):
                assert all(n.isupper() for n in names), f"{rel} imports {names} from stage module {module}"
        assert "parent.parent" not in path.read_text(), f"{rel} computes a path from a parent folder"


LAYERS = ("pipeline", "stages", "manifests")
#: The largest a module may grow (lines) before it is split by job.
MAX_MODULE_LINES = 500


def _module_name(path: Path) -> str:
    return path.relative_to(REPO).with_suffix("").as_posix().replace("/", ".").removesuffix(".__init__")


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for layer in LAYERS for p in (REPO / layer).rglob("*.py")}


def _import_graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports, at module level or inside a function (both count: a
    function-level import hides a cycle, it does not remove it). ``from a import b`` is an edge to ``a.b``
    when that is a module, else to ``a``."""
    mods = _modules()
    graph = {}
    for name, path in mods.items():
        edges = set()
        for module, names in _imports(path):
            if module.split(".")[0] not in LAYERS:
                continue
            subs = [f"{module}.{n}" for n in names if f"{module}.{n}" in mods]
            edges.update(subs or [module])
            if subs and len(subs) < len(names):
                edges.add(module)
        graph[name] = {e for e in edges if e in mods and e != name}
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
        while work:
            node, it = work[-1]
            nxt = next(it, None)
            if nxt is not None:
                if nxt not in index:
                    index[nxt] = low[nxt] = counter[0]
                    counter[0] += 1
                    stack.append(nxt)
                    on.add(nxt)
                    work.append((nxt, iter(sorted(graph[nxt]))))
                elif nxt in on:
                    low[node] = min(low[node], index[nxt])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                comp = []
                while True:
                    m = stack.pop()
                    on.discard(m)
                    comp.append(m)
                    if m == node:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def test_no_import_cycle_anywhere():
    assert _cycles(_import_graph()) == []


def test_the_cycle_check_sees_a_function_level_import():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycles(graph) == [["a", "b", "c"]]
    src = "def f():\n    from pipeline import config\n"
    assert ("pipeline", ["config"]) in list(_imports_text(src))


def _imports_text(text: str):
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.ImportFrom) and node.module:
            yield node.module, [a.name for a in node.names]


def test_no_stage_module_imports_another():
    graph = _import_graph()
    for mod in STAGE_MODULES:
        others = {m for m in graph[mod] if m in STAGE_MODULES and not m.startswith(mod + ".") and m != mod}
        assert not others, f"{mod} imports stage modules {sorted(others)}: take the constant from stages.artifacts"


def test_modules_stay_small():
    big = {name: n for name, p in _modules().items() if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES}
    assert not big, f"modules over {MAX_MODULE_LINES} lines (split them by job): {big}"
