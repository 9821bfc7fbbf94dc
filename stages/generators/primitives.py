"""Analytic primitives with known volume and surface area.

The fixture for every correctness test downstream: each generated asset
records its analytic volume and area next to the tessellated mesh, so a
measurement can be checked against the exact answer (and against the
exact value of the tessellation, which differs by a known small amount).
Sizes are in arbitrary units; every shape is randomly rotated and moved.
"""

from __future__ import annotations

import math

import numpy as np

from stages.lazy import lazy

trimesh = lazy("trimesh")
special = lazy("scipy.special")

SHAPES = ("sphere", "box", "cylinder", "capsule", "cone", "torus", "ellipsoid")
#: Bump when the parameters drawn for an index, or the tessellation, change.
GENERATOR_VERSION = 1
#: Tessellation density: fine enough that mesh and analytic volume agree to
#: well under 0.1% (checked by tests/test_primitives.py).
SPHERE_SUBDIVISIONS = 5
SECTIONS = 256
TORUS_SECTIONS = (192, 96)


def draw_params(seed: int, index: int, weights: dict | None = None) -> dict:
    """Shape, sizes and pose of primitive ``index`` under domain ``seed``
    (shapes cycle; ``weights`` is unused).

    Returns a JSON-ready dict: ``shape``, ``size`` (shape-specific floats),
    ``rotation`` (unit quaternion w, x, y, z) and ``translation`` (3,).
    """
    rng = np.random.default_rng([int(seed), int(index), 0x5EED])
    shape = SHAPES[index % len(SHAPES)]
    u = lambda lo, hi: float(rng.uniform(lo, hi))  # noqa: E731
    if shape == "sphere":
        size = {"radius": u(0.5, 2.0)}
    elif shape == "box":
        size = {"extents": [u(0.3, 2.0), u(0.3, 2.0), u(0.3, 2.0)]}
    elif shape in ("cylinder", "cone"):
        size = {"radius": u(0.3, 1.0), "height": u(0.5, 2.5)}
    elif shape == "capsule":
        size = {"radius": u(0.3, 1.0), "height": u(0.2, 2.0)}
    elif shape == "torus":
        major = u(1.0, 2.0)
        size = {"major_radius": major, "minor_radius": major * u(0.15, 0.6)}
    else:
        size = {"radii": sorted([u(0.4, 2.0), u(0.4, 2.0), u(0.4, 2.0)], reverse=True)}
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return {
        "shape": shape,
        "size": size,
        "rotation": [float(x) for x in q],
        "translation": [u(-5.0, 5.0) for _ in range(3)],
    }


def ellipsoid_area(a: float, b: float, c: float) -> float:
    """Exact surface area of an ellipsoid with semi-axes a >= b >= c.

    Legendre's form with incomplete elliptic integrals of the first and
    second kind (scipy uses the parameter m = k**2).
    """
    a, b, c = sorted((a, b, c), reverse=True)
    if math.isclose(a, c):
        return 4.0 * math.pi * a * a
    phi = math.acos(c / a)
    m = (a * a * (b * b - c * c)) / (b * b * (a * a - c * c))
    s = math.sin(phi)
    return 2.0 * math.pi * c * c + 2.0 * math.pi * a * b / s * (
        special.ellipeinc(phi, m) * s * s + special.ellipkinc(phi, m) * math.cos(phi) ** 2
    )


def analytic(params: dict) -> tuple[float, float]:
    """Exact (volume, area) of the ideal shape, in the shape's units."""
    shape, s = params["shape"], params["size"]
    pi = math.pi
    if shape == "sphere":
        r = s["radius"]
        return 4 / 3 * pi * r**3, 4 * pi * r**2
    if shape == "box":
        x, y, z = s["extents"]
        return x * y * z, 2 * (x * y + y * z + z * x)
    if shape == "cylinder":
        r, h = s["radius"], s["height"]
        return pi * r * r * h, 2 * pi * r * (r + h)
    if shape == "capsule":
        r, h = s["radius"], s["height"]
        return pi * r * r * h + 4 / 3 * pi * r**3, 2 * pi * r * h + 4 * pi * r * r
    if shape == "cone":
        r, h = s["radius"], s["height"]
        return pi * r * r * h / 3, pi * r * (r + math.hypot(r, h))
    if shape == "torus":
        R, r = s["major_radius"], s["minor_radius"]
        return 2 * pi * pi * R * r * r, 4 * pi * pi * R * r
    if shape == "ellipsoid":
        a, b, c = s["radii"]
        return 4 / 3 * pi * a * b * c, ellipsoid_area(a, b, c)
    raise ValueError(f"unknown primitive shape {shape!r}")


def build(params: dict) -> trimesh.Trimesh:
    """Tessellate, rotate and move the primitive described by ``params``."""
    shape, s = params["shape"], params["size"]
    if shape == "sphere":
        mesh = trimesh.creation.icosphere(subdivisions=SPHERE_SUBDIVISIONS, radius=s["radius"])
    elif shape == "box":
        mesh = trimesh.creation.box(extents=s["extents"])
    elif shape == "cylinder":
        mesh = trimesh.creation.cylinder(radius=s["radius"], height=s["height"], sections=SECTIONS)
    elif shape == "capsule":
        mesh = trimesh.creation.capsule(height=s["height"], radius=s["radius"], count=[SECTIONS, SECTIONS // 2])
    elif shape == "cone":
        mesh = trimesh.creation.cone(radius=s["radius"], height=s["height"], sections=SECTIONS)
    elif shape == "torus":
        mesh = trimesh.creation.torus(
            major_radius=s["major_radius"],
            minor_radius=s["minor_radius"],
            major_sections=TORUS_SECTIONS[0],
            minor_sections=TORUS_SECTIONS[1],
        )
    elif shape == "ellipsoid":
        mesh = trimesh.creation.icosphere(subdivisions=SPHERE_SUBDIVISIONS, radius=1.0)
        mesh.apply_transform(np.diag([*s["radii"], 1.0]))
    else:
        raise ValueError(f"unknown primitive shape {shape!r}")
    transform = trimesh.transformations.quaternion_matrix(params["rotation"])
    transform[:3, 3] = params["translation"]
    mesh.apply_transform(transform)
    return mesh
