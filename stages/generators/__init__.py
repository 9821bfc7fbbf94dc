"""Procedural asset generators, by name.

A generator module provides ``GENERATOR_VERSION``, ``draw_params(seed,
index) -> dict`` (JSON-ready), ``build(params) -> trimesh.Trimesh`` and
``analytic(params) -> (volume, area)`` (NaN where no closed form exists).
"""

from stages.generators import primitives

GENERATORS = {"primitives": primitives}
