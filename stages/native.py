"""Native libraries that must load in a fixed order in one process.

With the standard CUDA torch wheel (which brings triton), importing triton *after*
VTK has opened an off-screen OpenGL context on Mesa segfaults the process: Mesa's
LLVM is loaded first, then triton's own LLVM clashes with it. Loading triton first
is safe (both orders measured on torch 2.14.1+cu130 / triton 3.8.0 / VTK 9.7 with
Mesa; see tests/test_native.py). A worker that renders and later runs a model
(``--workers 0``, a Ray worker serving several stages) therefore calls
:func:`before_vtk` before its first VTK import. Without triton (the CPU torch
wheel) it does nothing.
"""

from __future__ import annotations

import importlib.util

_DONE = False


def before_vtk() -> None:
    """Import triton, when it is installed, before VTK loads Mesa (once per process)."""
    global _DONE
    if _DONE:
        return
    _DONE = True
    try:
        if importlib.util.find_spec("triton") is None:
            return
        import triton  # noqa: F401
    except Exception:  # noqa: BLE001 - a broken triton install: a model stage reports it when it needs it
        return
