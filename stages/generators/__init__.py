"""Procedural asset generators, by name.

A generator module provides ``GENERATOR_VERSION``, ``draw_params(seed,
index, weights=None) -> dict`` (JSON-ready; ``weights`` are family mixing
weights where the generator has families), ``build(params) ->
trimesh.Trimesh`` (vertex colours optional) and ``analytic(params) ->
(volume, area)`` (NaN where no closed form exists); optionally ``row_columns(mesh) -> dict``, columns
of the ingest row recorded from the built mesh (the corals' drawn colours).
"""

from stages.generators import corals, primitives

GENERATORS = {"primitives": primitives, "corals": corals}
