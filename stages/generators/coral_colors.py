"""Coral appearance after Infinigen's ``CoralFactory.shader_coral``: colours drawn per coral, mixed by noise.

Infinigen (``infinigen/assets/objects/corals/generate.py``, read at princeton-vl/infinigen
``25a7d28``) gives every coral, whatever its family:

* a base hue: uniform in [0, 1) with probability 0.25, else uniform in [-0.2, 0.3) mod 1
  (``build_base_hue``: reds, oranges, yellows, magentas most of the time);
* three colours in Blender's (scene-linear) HSV: ``dark`` = (base, U(0.5, 0.7), 0.1),
  ``bright`` = (base +- U(0.05, 0.1), U(0.7, 0.9), 0.2), ``light`` = (base + U(-0.2, 0.2), U(0.2, 0.4), 0.4);
* a colour ramp on a first fBM field m1 (``musgrave(U(10, 20))`` mapped [-1, 1] -> [0, 1]): ``dark``
  below 0.3, ``bright`` above 0.7, interpolated in HSV between; then mixed (MixRGB, linear RGB) towards
  ``light`` by the factor ``max(0, 1 - m2 / t)``, t = U(0.3, 0.4), of a second fBM field m2 (its
  float curve (0, 1), (t, 0), (1, 0)).

The fields are Blender's Musgrave fBM (detail 2, dimension 2, lacunarity 2: two octaves of signed
Perlin noise, the second at a quarter weight) on the object's generated coordinates (the bounding box
mapped to the unit cube, so the pattern does not depend on the coral's scale or stretch). Here: the
same fBM over an improved-Perlin gradient noise evaluated at the vertices, each field at a random
offset in the noise (Blender's noise is unseeded; the offset stands for "a different coral").

Colour conversion: the shader's colours are linear reflectances, and so is what VTK's lighting takes:
it multiplies the 8-bit colour / 255 by the summed light (ambient + diffuse and specular over the
scene lights) and writes the sum to the 8-bit framebuffer, with no sRGB decoding of colours or
textures (``vtkTexture.UseSRGBColorSpace`` and the window's ``UseSRGBColorSpace`` are off by default)
and no encoding of the result. So the vertex colours are the linear mix times 255 (glTF's convention for
vertex colours, too). The paper's coral lights (32 x 0.18, diffuse 0.9, ambient 0.2) sum to about 1.3
(a sideways face) to 3.6 (an upward face) times the albedo: that exposes Infinigen's linear values
(0.1-0.4) without clipping, and clips the same values sRGB-encoded (0.35-0.66), as a baked texture
of the coral stores them (measured: ``bench/exposure.py``; docs/rendering.md).
Tentacles, subsurface scattering and the roughness noise are not reproduced (no geometry change here;
VTK's Phong shading has no such terms).
"""

from __future__ import annotations

import colorsys
import json

import numpy as np

#: Infinigen's coral shader, as read (see the module docstring).
BASE_HUE_ANY_P = 0.25
BASE_HUE_RANGE = (-0.2, 0.3)
SHIFT_RANGE = (0.05, 0.1)
DARK_S, DARK_V = (0.5, 0.7), 0.1
BRIGHT_S, BRIGHT_V = (0.7, 0.9), 0.2
LIGHT_S, LIGHT_V, LIGHT_HUE_SPREAD = (0.2, 0.4), 0.4, 0.2
NOISE_SCALE_RANGE = (10.0, 20.0)
RAMP_LO, RAMP_HI = 0.3, 0.7
LIGHT_THRESHOLD_RANGE = (0.3, 0.4)
#: Blender's Musgrave defaults: detail 2 (two octaves), lacunarity 2, dimension 2 (gain 2**-2).
FBM_OCTAVES, FBM_LACUNARITY, FBM_GAIN = 2, 2.0, 0.25
#: Cycles scales its 3-D Perlin noise by this (``noise_scale3``).
PERLIN_SCALE_3D = 0.9820
#: Version of the appearance model, recorded with the colours.
APPEARANCE_VERSION = 1


def draw(rng: np.random.Generator) -> dict:
    """One coral's appearance: hues, the three linear HSV colours and the noise parameters (JSON-ready)."""
    if rng.uniform() < BASE_HUE_ANY_P:
        base = float(rng.uniform(0.0, 1.0))
    else:
        base = float(rng.uniform(*BASE_HUE_RANGE) % 1.0)
    shift = float(rng.uniform(*SHIFT_RANGE) * (-1) ** int(rng.integers(2)))
    dark = [base, float(rng.uniform(*DARK_S)), DARK_V]
    bright = [(base + shift) % 1.0, float(rng.uniform(*BRIGHT_S)), BRIGHT_V]
    light_hue = float((base + rng.uniform(-LIGHT_HUE_SPREAD, LIGHT_HUE_SPREAD)) % 1.0)
    light = [light_hue, float(rng.uniform(*LIGHT_S)), LIGHT_V]
    return {
        "version": APPEARANCE_VERSION,
        "base_hue": base,
        "hsv": {"dark": dark, "bright": bright, "light": light},
        "ramp_scale": float(rng.uniform(*NOISE_SCALE_RANGE)),
        "mix_scale": float(rng.uniform(*NOISE_SCALE_RANGE)),
        "light_threshold": float(rng.uniform(*LIGHT_THRESHOLD_RANGE)),
        "offsets": rng.uniform(0.0, 256.0, size=(2, 3)).round(6).tolist(),
    }


def hsv_to_linear(hsv) -> np.ndarray:
    """(3,) linear RGB of a Blender HSV triple (Blender's HSV is taken on the linear values)."""
    return np.array(colorsys.hsv_to_rgb(float(hsv[0]) % 1.0, float(hsv[1]), float(hsv[2])))


def to_rgb8(linear: np.ndarray) -> np.ndarray:
    """Linear RGB (..., 3) in [0, 1] -> uint8 linear, what the renderer's lighting takes."""
    return np.round(np.clip(np.asarray(linear, float), 0.0, 1.0) * 255.0).astype(np.uint8)


# ------------------------------------------------------------------ noise
_PERM = np.random.default_rng(0x5EED).permutation(256)
_PERM = np.concatenate([_PERM, _PERM])
#: Perlin's 12 edge gradients (improved noise), and 4 repeats to fill 16.
_GRAD = np.array(
    [[1, 1, 0], [-1, 1, 0], [1, -1, 0], [-1, -1, 0], [1, 0, 1], [-1, 0, 1], [1, 0, -1], [-1, 0, -1],
     [0, 1, 1], [0, -1, 1], [0, 1, -1], [0, -1, -1], [1, 1, 0], [0, -1, 1], [-1, 1, 0], [0, -1, -1]],
    float,
)  # fmt: skip


def perlin(p: np.ndarray) -> np.ndarray:
    """Signed improved-Perlin gradient noise (n,) at points p (n, 3), roughly in [-1, 1]."""
    p = np.asarray(p, float)
    cell = np.floor(p)
    f = p - cell
    i = cell.astype(np.int64) & 255
    u = f * f * f * (f * (f * 6 - 15) + 10)  # quintic fade
    out = np.zeros(len(p))
    for corner in range(8):
        o = np.array([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1])
        h = _PERM[_PERM[_PERM[i[:, 0] + o[0]] + i[:, 1] + o[1]] + i[:, 2] + o[2]] & 15
        dot = np.einsum("ij,ij->i", _GRAD[h], f - o)
        w = np.prod(np.where(o == 1, u, 1 - u), axis=1)
        out += w * dot
    return PERLIN_SCALE_3D * out


def fbm(p: np.ndarray) -> np.ndarray:
    """Blender's Musgrave fBM with its default detail, dimension and lacunarity (signed)."""
    value, amp, q = np.zeros(len(p)), 1.0, np.asarray(p, float)
    for _ in range(FBM_OCTAVES):
        value += amp * perlin(q)
        amp *= FBM_GAIN
        q = q * FBM_LACUNARITY
    return value


def _musgrave01(gen: np.ndarray, scale: float, offset) -> np.ndarray:
    """``nw.musgrave(scale)``: the fBM mapped from [-1, 1] to [0, 1], clamped (MapRange's default)."""
    return np.clip(0.5 + 0.5 * fbm(gen * scale + np.asarray(offset, float)), 0.0, 1.0)


def _hsv_lerp(a, b, t: np.ndarray) -> np.ndarray:
    """HSV interpolation of a colour ramp (Blender's HSV mode, hue the near way): (n, 3) HSV."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    dh = (b[0] - a[0] + 0.5) % 1.0 - 0.5
    h = (a[0] + t * dh) % 1.0
    s = a[1] + t * (b[1] - a[1])
    v = a[2] + t * (b[2] - a[2])
    return np.stack([h, s, v], -1)


def _hsv_to_rgb_array(hsv: np.ndarray) -> np.ndarray:
    h, s, v = hsv[:, 0] * 6.0, hsv[:, 1], hsv[:, 2]
    k = np.stack([(5 + h) % 6, (3 + h) % 6, (1 + h) % 6], -1)
    return v[:, None] - (v * s)[:, None] * np.clip(np.minimum(k, 4 - k), 0, 1)


def linear_colors(vertices: np.ndarray, app: dict) -> np.ndarray:
    """Linear RGB (n, 3) of the shader at ``vertices`` (n, 3), on their generated coordinates."""
    v = np.asarray(vertices, float)
    lo, ext = v.min(0), np.ptp(v, axis=0)
    gen = (v - lo) / np.where(ext > 0, ext, 1.0)
    hsv = app["hsv"]
    m1 = _musgrave01(gen, app["ramp_scale"], app["offsets"][0])
    t = np.clip((m1 - RAMP_LO) / (RAMP_HI - RAMP_LO), 0.0, 1.0)
    ramp = _hsv_to_rgb_array(_hsv_lerp(hsv["dark"], hsv["bright"], t))
    m2 = _musgrave01(gen, app["mix_scale"], app["offsets"][1])
    fac = np.clip(1.0 - m2 / app["light_threshold"], 0.0, 1.0)[:, None]
    return ramp * (1 - fac) + hsv_to_linear(hsv["light"])[None] * fac


def vertex_colors(vertices: np.ndarray, app: dict) -> np.ndarray:
    """RGBA uint8 (n, 4): the shader's linear colours, 8-bit (see the module docstring)."""
    rgb = to_rgb8(linear_colors(vertices, app))
    return np.c_[rgb, np.full(len(rgb), 255, np.uint8)]


def columns(app: dict) -> dict:
    """The ingest row's record of a drawn appearance (see manifests/README.md)."""
    names = ("dark", "bright", "light")
    hsv = [float(x) for n in names for x in app["hsv"][n]]
    rgb = [float(x) for n in names for x in hsv_to_linear(app["hsv"][n])]
    return {
        "color_base_hue": float(app["base_hue"]),
        "colors_hsv": hsv,
        "colors_rgb": rgb,
        "appearance": json.dumps(app, sort_keys=True),
    }
