"""Heavy libraries imported on first use, so a command that only plans never pays for them.

Every ``volsurf`` command imports every stage module (the registry), but only worker processes run a
stage's geometry: ``trimesh = lazy("trimesh")`` at the top of a module reads as a plain import and
loads trimesh (0.7 s, with scipy and networkx) when an attribute is first looked up. The driver of a
run, ``status`` and ``--help`` then start in a third of the time (``tests/test_lazy.py``).
"""

from __future__ import annotations

import importlib.util
import sys
from types import ModuleType


def lazy(name: str) -> ModuleType:
    """The module ``name``: the one already imported, else one that executes on first attribute access."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.find_spec(name)
    if spec is None or spec.loader is None:
        raise ModuleNotFoundError(f"No module named {name!r}", name=name)
    loader = importlib.util.LazyLoader(spec.loader)
    spec.loader = loader
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    loader.exec_module(module)
    return module


def load(name: str) -> ModuleType:
    """Import ``name`` now, executing it if a :func:`lazy` import deferred it (a worker warming up)."""
    module = importlib.import_module(name)
    getattr(module, "__file__", None)  # a lazy module executes on its first attribute lookup
    return module
