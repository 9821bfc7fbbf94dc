"""The stages in pipeline order.

Each stage module exposes ``STAGE``; the runner finds the stage again in a
worker process by that module path.
"""

from __future__ import annotations

from stages import features, ingest, metrics, normalize, reconstruct, render, watertight

STAGES = [ingest.STAGE, watertight.STAGE, normalize.STAGE, metrics.STAGE, render.STAGE, reconstruct.STAGE, features.STAGE]


def stage_ref(stage) -> str:
    """Importable reference ``module:STAGE`` of a stage declaration."""
    return f"{stage.run.__module__}:STAGE"


def resolve_ref(ref: str):
    """The Stage a :func:`stage_ref` names."""
    import importlib

    module, attr = ref.split(":")
    return getattr(importlib.import_module(module), attr)


def chain(stages: list, name: str) -> list:
    """The stages from the first down to ``name``, in order."""
    by_name = {s.name: s for s in stages}
    if name not in by_name:
        raise KeyError(f"unknown stage {name!r}; stages: {', '.join(by_name)}")
    out = [by_name[name]]
    while out[-1].needs is not None:
        out.append(by_name[out[-1].needs])
    return out[::-1]
