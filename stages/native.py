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

import ctypes.util
import importlib.util
import os

_DONE = False


def headless_window() -> None:
    """Without a display, have VTK open its EGL window first (when libEGL is there) instead of trying X.

    VTK's runtime window selection tries X first and prints "bad X server connection" on stderr before it
    falls back to EGL; that line then lands in every render row's ``warnings``. A user's own
    ``VTK_DEFAULT_OPENGL_WINDOW`` is kept; without libEGL VTK's own fallback (OSMesa) stays in charge.
    """
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY") or os.environ.get("VTK_DEFAULT_OPENGL_WINDOW"):
        return
    if ctypes.util.find_library("EGL"):
        os.environ["VTK_DEFAULT_OPENGL_WINDOW"] = "vtkEGLRenderWindow"


def before_vtk() -> None:
    """Import triton, when it is installed, before VTK loads Mesa (once per process)."""
    global _DONE
    if _DONE:
        return
    _DONE = True
    headless_window()
    try:
        if importlib.util.find_spec("triton") is None:
            return
        import triton  # noqa: F401
    except Exception:  # noqa: BLE001 - a broken triton install: a model stage reports it when it needs it
        return
