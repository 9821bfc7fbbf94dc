"""The reconstruct backend interface and its registry (name → :class:`Backend`).

A backend turns an asset's masked views into a :class:`Prediction`. To add one,
write a module that builds a :class:`Backend` and calls :func:`register_backend`;
``reconstruct.backend = "<name>"`` then selects it (the config's choices are
this registry, read when the config is loaded).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass
class View:
    """One masked view: image (H, W, 3) uint8 composited on black, mask (H, W) bool,
    depth (H, W) float32 or None, K (3, 3), c2w (4, 4)."""

    image: np.ndarray
    mask: np.ndarray
    depth: np.ndarray | None
    K: np.ndarray
    c2w: np.ndarray


@dataclass
class Prediction:
    """A backend's output: world points with confidence and validity.

    Attributes
    ----------
    points : (n, 3) float
    conf : (n,) float
    valid : (n,) bool
      False for points the model marks invalid (masked-out pixels that a
      model fills with zeros, say).
    background : (n,) bool
      True for points on background pixels of our masks.
    view : (n,) int
    model_revision : str
      The checkpoint's revision, when the backend is a model.
    dtype : str
      The precision a model ran in (fp32, bf16, fp16); empty for the others.
    level : int, optional
      The hull's finest level.
    """

    points: np.ndarray
    conf: np.ndarray
    valid: np.ndarray
    background: np.ndarray
    view: np.ndarray
    model_revision: str = ""
    level: int | None = None
    dtype: str = ""


@dataclass(frozen=True)
class Backend:
    """A reconstruct backend.

    Attributes
    ----------
    name : str
      The value of ``reconstruct.backend`` that selects it.
    predict : callable
      ``predict(views, cfg, rng) -> Prediction``; ``cfg`` is the stage's ReconstructConfig.
    needs_cameras : bool
      Every view must carry K and c2w (else the asset is rejected ``no_cameras``).
    needs_depth : bool
      Every view must carry a depth map (else rejected ``no_depth``); read only then.
    needs_images : bool
      The views' RGB images are read for ``predict`` (model backends, with
      ``load``, always get them); else only masks and cameras are read.
    requires : tuple of str
      Modules it imports (checked before the first asset).
    install : str
      How to install them.
    preflight : callable, optional
      ``preflight(cfg) -> dict`` run once before any asset (load a model, say);
      raises :class:`stages.base.Unavailable` with the fix.
    load, infer : callable, optional
      Model backends: ``load(model, device) -> (model, device)`` and
      ``infer(model_obj, views, device, load_images=None, dtype="fp32") -> Prediction``.
    conf_min, conf_percentile : float
      The backend's default low-confidence filter (``reconstruct.conf_min`` /
      ``conf_percentile`` = -1): drop points with confidence below
      ``conf_min``, and below this percentile of the sample's confidences.
    """

    name: str
    predict: Callable[..., Prediction]
    needs_cameras: bool = False
    needs_depth: bool = False
    needs_images: bool = False
    requires: tuple = ()
    install: str = ""
    preflight: Callable | None = None
    load: Callable | None = None
    infer: Callable | None = None
    conf_min: float = 0.0
    conf_percentile: float = 0.0


#: name → Backend; the choices of ``reconstruct.backend``.
BACKENDS: dict[str, Backend] = {}


def register_backend(backend: Backend) -> Backend:
    """Add (or replace) a backend under its name; returns it."""
    BACKENDS[backend.name] = backend
    return backend
