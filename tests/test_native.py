"""A process that renders with VTK and later runs a model must not crash.

With the CUDA torch wheel (which brings triton), importing triton after a VTK
off-screen render on Mesa segfaults; ``stages.native.before_vtk`` (called by the
renderer) loads triton first. The test needs triton, i.e. a CUDA torch wheel
(``pip install torch torchvision`` from PyPI on x86-64); the Makefile's CPU torch
pin has none, and then it skips saying so."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
#: Seconds for one render-then-import child (imports of torch, triton, transformers and VTK).
CHILD_TIMEOUT = 300

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("triton") is None,
    reason="needs triton, i.e. a CUDA torch wheel (this venv has the CPU build, which cannot clash): "
    "pip install torch torchvision (PyPI, x86-64) in a separate venv to run it",
)

RENDER_THEN_MODEL = """
import sys
if sys.argv[1] == "volsurf":
    from stages.render.renderer import _selftest
    print("rendered", _selftest(), flush=True)
else:  # VTK straight, as any other code in the worker might
    import pyvista as pv
    p = pv.Plotter(off_screen=True, window_size=(64, 64)); p.add_mesh(pv.Sphere()); p.screenshot(); p.close()
    print("rendered", flush=True)
import torch
from transformers import DINOv3ViTConfig, DINOv3ViTModel
m = DINOv3ViTModel(DINOv3ViTConfig(hidden_size=48, num_hidden_layers=1, num_attention_heads=2,
                                   intermediate_size=96, patch_size=16, image_size=64, num_register_tokens=0))
print("model ok", tuple(m(torch.zeros(1, 3, 64, 64)).last_hidden_state.shape), flush=True)
"""


def child(how: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.run(
        [sys.executable, "-c", RENDER_THEN_MODEL, how], env=env, capture_output=True, text=True, timeout=CHILD_TIMEOUT
    )


def test_render_then_model_in_one_process():
    pytest.importorskip("transformers")
    out = child("volsurf")
    assert out.returncode == 0, f"rc {out.returncode}: {out.stdout[-500:]} {out.stderr[-1500:]}"
    assert "model ok" in out.stdout


def test_the_hazard_is_real_without_the_fix():
    """VTK first, then triton, without before_vtk: the crash the fix avoids (on Mesa)."""
    pytest.importorskip("transformers")
    out = child("raw")
    if out.returncode == 0:
        pytest.skip("VTK here does not render through Mesa's LLVM (a GPU driver, say): no clash to show")
    assert out.returncode < 0 and "rendered" in out.stdout and "model ok" not in out.stdout
