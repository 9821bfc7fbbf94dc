"""The stages in pipeline order.

Each stage module exposes ``STAGE``; the runner finds the stage again in a
worker process by that module path.
"""

from __future__ import annotations

from pipeline.errors import ConfigError
from stages import features, ingest, metrics, normalize, reconstruct, render, segment, sfm, watertight

STAGES = [
    ingest.STAGE,
    watertight.STAGE,
    normalize.STAGE,
    metrics.STAGE,
    segment.STAGE,
    sfm.STAGE,
    render.STAGE,
    reconstruct.STAGE,
    features.STAGE,
]


def stage_ref(stage) -> str:
    """Importable reference ``module:STAGE`` of a stage declaration."""
    return f"{stage.run.__module__}:STAGE"


def resolve_ref(ref: str):
    """The Stage a :func:`stage_ref` names."""
    import importlib

    module, attr = ref.split(":")
    return getattr(importlib.import_module(module), attr)


def chain(stages: list, name: str) -> list:
    """The stages from the first down to ``name``, in order. A stage ``needs``
    names that is not in ``stages`` (one that does not apply to the domain,
    see ``Stage.applies``) is skipped over: its own ``needs`` is followed."""
    by_name = {s.name: s for s in stages}
    if name not in by_name:
        raise KeyError(f"unknown stage {name!r}; stages: {', '.join(by_name)}")
    known = {**{s.name: s for s in STAGES}, **by_name}
    out = [by_name[name]]
    needs = out[-1].needs
    while needs is not None:
        if needs not in known:
            raise KeyError(f"stage {out[-1].name!r} needs unknown stage {needs!r}")
        st = known[needs]
        if st.name in by_name:
            out.append(st)
        needs = st.needs
    return out[::-1]


def domain_stages(stages: list, domain) -> list:
    """The stages that are part of ``domain``'s pipeline (``Stage.applies``)."""
    return [s for s in stages if s.applies is None or s.applies(domain)]


def stages_to(stage_names: list[str], to: str | None) -> list[str]:
    """``stage_names`` up to and including ``to`` (all of them when None)."""
    if to is None:
        return stage_names
    if to not in stage_names:
        raise ConfigError(f"--to {to!r} is not a stage; the stages are {', '.join(stage_names)}")
    return stage_names[: stage_names.index(to) + 1]
