"""Per-step CPU seconds inside the geometry stages, for the benches (no stage code changes).

``timed()`` wraps the named functions where the stages look them up (module attributes), adds
the CPU seconds of each call (this process, all threads: on shared cores wall seconds measure the
other users' load) to a dict, and restores them on exit. Times are inclusive: a step that calls
another (the definition check orients the source) counts the inner one too.
"""

from __future__ import annotations

import contextlib
import importlib
import time

#: (label, module the caller looks the name up in, attribute); a module or name an older tree lacks is
#: skipped (the benches time a baseline tree too).
STEPS = (
    ("repair.assemble", "stages.geometry.repair", "assemble"),
    ("orient parts", "stages.geometry.winding", "orient_parts"),
    ("side winding", "stages.geometry.winding", "side_winding"),
    ("oriented source", "stages.geometry.winding", "oriented_source"),
    ("remesh grid", "stages.geometry.winding_grid", "winding_remesh"),
    ("grid ray counts", "stages.geometry.winding_grid", "_signed_counts"),
    ("libigl gwn", "stages.geometry.winding", "gwn"),
    ("libigl gwn (grid)", "stages.geometry.winding_grid", "gwn"),
    ("libigl gwn exact (caps)", "stages.geometry.winding_grid", "gwn_exact"),
    ("points inside (rays)", "stages.geometry.inside", "points_inside"),
    ("libigl gwn (points inside)", "stages.geometry.inside", "gwn"),
    ("definition check", "stages.watertight", "definition_check"),
    ("surface distance", "stages.watertight", "surface_distance"),
    ("verify", "stages.watertight", "verify"),
    ("metrics rays", "stages.metrics", "ray_volume"),
    ("point distance", "stages.geometry.winding_grid", "point_distance"),
)


@contextlib.contextmanager
def timed(acc: dict):
    """Within the block, ``acc[label]`` accumulates the CPU seconds spent in each step."""
    saved = []
    for label, modname, name in STEPS:
        try:
            mod = importlib.import_module(modname)
        except ImportError:
            continue
        fn = getattr(mod, name, None)
        if fn is None:
            continue

        def wrap(*a, _fn=fn, _label=label, **k):
            t0 = time.process_time()
            try:
                return _fn(*a, **k)
            finally:
                acc[_label] = acc.get(_label, 0.0) + time.process_time() - t0

        saved.append((mod, name, fn))
        setattr(mod, name, wrap)
    try:
        yield acc
    finally:
        for mod, name, fn in reversed(saved):
            setattr(mod, name, fn)
