"""Cameras: sampling, intrinsics and extrinsics in the OpenCV convention.

Conventions (stated in ``manifests/README.md``):

* World frame: the normalized frame (min-sphere center at the origin,
  diameter 1), z up.
* Camera frame: OpenCV — x right, y down, z forward (optical axis).
* ``c2w`` (4, 4): camera-to-world, columns of the rotation are the camera's
  x, y, z axes in world coordinates, last column the camera position.
* ``K`` (3, 3): pixels, principal point with pixel centers at integer
  coordinates (the top-left pixel's center is (0, 0)), so an image W x H
  centered on the axis has cx = (W - 1) / 2, cy = (H - 1) / 2.
* ``quaternion``: (w, x, y, z) of the camera-to-world rotation.
* Azimuth from +x toward +y, elevation from the xy plane toward +z.
"""

from __future__ import annotations

import math

import numpy as np


def sample_directions(
    n: int, max_elev_deg: float, rng, min_elev_deg: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform directions on the sphere band min_elev < elev < max_elev.

    Uniform in azimuth and in sin(elevation) (uniform in elevation angle
    would crowd the poles). Returns (azimuth_deg, elevation_deg), each (n,).
    """
    lo = -max_elev_deg if min_elev_deg is None else min_elev_deg
    z = rng.uniform(math.sin(math.radians(lo)), math.sin(math.radians(max_elev_deg)), size=n)
    az = rng.uniform(0.0, 360.0, size=n)
    return az, np.degrees(np.arcsin(z))


def direction(az_deg: float, el_deg: float) -> np.ndarray:
    """Unit vector for azimuth/elevation in degrees."""
    a, e = math.radians(az_deg), math.radians(el_deg)
    return np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])


def look_at(position: np.ndarray, focal: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Camera-to-world (4, 4), OpenCV axes: z toward ``focal``, y down."""
    z = np.asarray(focal, float) - np.asarray(position, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking along up: any right vector
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = x, y, z, position
    return c2w


def intrinsics(width: int, height: int, fov_deg: float, shift: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """K for a vertical field of view ``fov_deg``; ``shift`` moves the image (pixels)."""
    fy = (height / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    return np.array(
        [[fy, 0.0, (width - 1) / 2.0 + shift[0]], [0.0, fy, (height - 1) / 2.0 + shift[1]], [0.0, 0.0, 1.0]]
    )


def quaternion(R: np.ndarray) -> np.ndarray:
    """(w, x, y, z) unit quaternion of a rotation matrix, w >= 0."""
    m = np.asarray(R, float)
    t = np.trace(m)
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def project(points: np.ndarray, K: np.ndarray, c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (n, 2) and camera depth z (n,) of world points."""
    w2c = np.linalg.inv(c2w)
    pc = points @ w2c[:3, :3].T + w2c[:3, 3]
    uv = pc @ K.T
    return uv[:, :2] / uv[:, 2:3], pc[:, 2]


def backproject(depth: np.ndarray, K: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """World points (n, 3) of the pixels with depth > 0 (depth along the optical axis)."""
    v, u = np.nonzero(depth > 0)
    z = depth[v, u]
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    pc = np.stack([x, y, z], axis=1)
    return pc @ c2w[:3, :3].T + c2w[:3, 3]
