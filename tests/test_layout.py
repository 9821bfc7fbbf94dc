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
