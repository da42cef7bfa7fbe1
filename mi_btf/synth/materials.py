"""Built-in sample materials: tileable microgeometry with spatially varying reflectance.

A material is a periodic height field over the unit tile [0, 1)² of the
reference plane z = 0 (x = texture u, y = texture v, lengths in tile units),
a linear RGB colour on the same grid, and a Mitsuba BSDF dict whose
reflectance is that colour as a wrapping bitmap texture. Heights stay within
[0, 0.2] so that a ray between the slab's top and bottom moves less than one
tile sideways down to θ = 75°.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..meshes import grid_faces

MAX_HEIGHT = 0.2


@dataclass(frozen=True)
class Material:
    """A sample material. ``surface(m, seed)`` returns heights (m, m) and colours
    (m, m, 3) on the grid (i / m, j / m), rows = y; ``bsdf(reflectance)`` the
    Mitsuba BSDF dict around a reflectance texture dict."""

    name: str
    summary: str
    surface: Callable[[int, int], tuple[np.ndarray, np.ndarray]]
    bsdf: Callable[[dict], dict]
    flat: bool = False


def _grid(m: int):
    c = np.arange(m) / m
    x, y = np.meshgrid(c, c)                     # rows = y, columns = x
    return x, y


def colour_texture(col: np.ndarray) -> dict:
    """Bitmap texture dict of an (m, m, 3) colour grid for the mesh of :func:`tile_mesh`
    (linear values, bilinear, repeating)."""
    import mitsuba as mi
    return {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(col, dtype=np.float32)),
            "raw": True, "filter_type": "bilinear", "wrap_mode": "repeat"}


def _diffuse(reflectance: dict) -> dict:
    return {"type": "diffuse", "reflectance": reflectance}


def periodic_noise(m: int, beta: float, seed: int, lowest: int = 1) -> np.ndarray:
    """(m, m) zero-mean, unit-peak periodic noise with power spectrum ~ 1/f^beta."""
    rng = np.random.default_rng(seed)
    f = np.fft.fftfreq(m) * m
    fx, fy = np.meshgrid(f, f)
    r = np.hypot(fx, fy)
    amp = np.where(r >= lowest, np.maximum(r, 1) ** (-beta / 2), 0.0)
    spec = amp * np.exp(2j * np.pi * rng.random((m, m)))
    z = np.real(np.fft.ifft2(spec))
    z -= z.mean()
    return z / np.abs(z).max()


# --- woven cloth ----------------------------------------------------------------------------

WARP_COLOUR = np.array([0.50, 0.06, 0.05])       # deep red, yarns along u (x)
WEFT_COLOUR = np.array([0.70, 0.62, 0.40])       # sand, yarns along v (y)


def _yarn(coord_across, coord_along, n, radius, over, period, shift):
    """Height of n parallel yarns (cylinders of `radius`) running along
    `coord_along`, lifted where the weave pattern says they float over."""
    pitch = 1.0 / n
    j = np.floor(coord_across / pitch).astype(int)
    d = (coord_across - (j + 0.5) * pitch) / (0.48 * pitch)
    prof = np.sqrt(np.clip(1 - d * d, 0, 1))
    # position along the yarn in units of crossings; float over `over` of `period`
    s = coord_along * n
    phase = (s - shift * j) % period
    lift = 0.5 - 0.5 * np.cos(2 * np.pi * np.clip(phase / over, 0, 1))
    lift = np.where(phase < over, lift, 0.0)
    return radius * prof + 0.6 * radius * lift, prof > 0


YARNS = 8      #: yarns per tile in each direction: a multiple of the weave repeat (4), so the tile is periodic


def cloth_surface(m: int, seed: int):
    """3/1 warp-faced twill: warp (red, along u) floats over three weft yarns
    (sand, along v), which are thinner; the result is strongly anisotropic. The weave
    repeats every 4 yarns and a tile holds :data:`YARNS` of them, so it tiles exactly."""
    x, y = _grid(m)
    hw, _ = _yarn(y, x, YARNS, 0.034, over=3, period=4, shift=1)
    hf, _ = _yarn(x, y, YARNS, 0.026, over=1, period=4, shift=3)
    h = np.maximum(hw, hf) + 0.004 * periodic_noise(m, 2.0, seed)
    top_warp = hw >= hf
    fibre = 1.0 + 0.08 * periodic_noise(m, 1.0, seed + 1)
    col = np.where(top_warp[..., None], WARP_COLOUR, WEFT_COLOUR) * fibre[..., None]
    return h - h.min(), np.clip(col, 0, 1)


# --- stone ----------------------------------------------------------------------------------

def stone_surface(m: int, seed: int):
    """Rough granite-like relief: fractal height (1/f^3.2) with pits; grey-brown mottling."""
    n = periodic_noise(m, 3.2, seed, lowest=2)
    pits = np.minimum(periodic_noise(m, 2.0, seed + 7, lowest=6), 0.0)
    h = 0.12 * (n - n.min()) / (n.max() - n.min()) + 0.03 * pits
    tone = 0.5 + 0.5 * periodic_noise(m, 1.5, seed + 3, lowest=3)
    grain = np.random.default_rng(seed + 4).random((m, m)) < 0.04
    base = np.array([0.32, 0.28, 0.24]) * (0.7 + 0.6 * tone)[..., None]
    col = np.where(grain[..., None], np.array([0.75, 0.74, 0.72]), base)
    return h - h.min(), np.clip(col, 0, 1)


# --- glossy embossed ------------------------------------------------------------------------

def embossed_surface(m: int, seed: int):
    """Raised rounded diamonds on a flat ground, gold on dark blue, under a GGX coat."""
    x, y = _grid(m)
    n = 4
    u, v = (x * n) % 1.0 - 0.5, (y * n) % 1.0 - 0.5
    d = np.abs(u) + np.abs(v)                        # diamond distance
    bump = np.clip((0.38 - d) / 0.12, 0, 1)
    bump = bump * bump * (3 - 2 * bump)
    h = 0.05 * bump + 0.002 * periodic_noise(m, 2.0, seed)
    col = np.where((bump > 0.5)[..., None], np.array([0.60, 0.42, 0.10]), np.array([0.05, 0.08, 0.22]))
    return h - h.min(), col


def _coat(reflectance: dict) -> dict:
    return {"type": "roughplastic", "distribution": "ggx", "alpha": 0.12, "int_ior": 1.5,
            "diffuse_reflectance": reflectance}


# --- glossy leather ------------------------------------------------------------------------

def leather_surface(m: int, seed: int):
    """Pebbled leather grain: rounded cells between narrow creases (the zero crossings of
    a periodic 1/f^2.6 noise), dark brown, darker in the creases."""
    n = periodic_noise(m, 2.6, seed, lowest=4)
    cells = 1.0 - np.exp(-(n / 0.12) ** 2)                 # 0 in a crease, 1 on a cell
    h = 0.025 * cells + 0.004 * periodic_noise(m, 1.5, seed + 1, lowest=8)
    tone = 0.85 + 0.15 * periodic_noise(m, 1.2, seed + 2, lowest=2)
    col = np.array([0.20, 0.09, 0.04]) * (tone * (0.6 + 0.4 * cells))[..., None]
    return h - h.min(), np.clip(col, 0, 1)


def _leather_coat(reflectance: dict) -> dict:
    return {"type": "roughplastic", "distribution": "ggx", "alpha": 0.1, "int_ior": 1.5,
            "diffuse_reflectance": reflectance}


# --- flat Lambertian ------------------------------------------------------------------------

LAMBERT_ALBEDO = 0.5


def lambert_surface(m: int, seed: int):
    """Flat plane, albedo 0.5: every value is 0.5/π · cos θ_light."""
    return np.zeros((m, m)), np.full((m, m, 3), LAMBERT_ALBEDO)


MATERIALS = {
    "cloth": Material("cloth", "woven 3/1 twill, red warp along u, sand weft along v (anisotropic, diffuse)",
                      cloth_surface, _diffuse),
    "stone": Material("stone", "rough fractal stone relief, grey-brown with light grains (diffuse, deep shadows)",
                      stone_surface, _diffuse),
    "embossed": Material("embossed", "gold diamonds embossed on dark blue under a GGX coat (alpha 0.12)",
                         embossed_surface, _coat),
    "leather": Material("leather", "pebbled dark-brown leather grain under a GGX coat (alpha 0.1)",
                        leather_surface, _leather_coat),
    "lambert": Material("lambert", "flat Lambertian plane, albedo 0.5 (the analytic check)",
                        lambert_surface, _diffuse, flat=True),
}


def get(name: str) -> Material:
    try:
        return MATERIALS[name]
    except KeyError:
        raise ValueError(f"unknown material {name!r}; built in: {', '.join(MATERIALS)}") from None


def tile_mesh(material: Material, m: int = 128, copies: int = 1, seed: int = 0):
    """Triangle mesh of the microgeometry over (2·copies + 1)² periodic tiles.

    Returns vertices (N, 3) float32 (tile units, the central tile is [0, 1]²),
    faces (F, 3) uint32 (counter-clockwise seen from +z), uv (N, 2) float32
    (continuous across tiles; vertex (i, j) sits on the centre of colour texel
    (i, j) of a repeating texture) and the colour grid (m, m, 3) float32.
    """
    if material.flat:
        m = 1
    h, col = material.surface(m, seed)
    if h.max() > MAX_HEIGHT + 1e-9:
        raise ValueError(f"{material.name}: height {h.max():.3f} exceeds {MAX_HEIGHT}")
    k = 2 * copies + 1
    n = k * m + 1                                    # vertices per side of the whole patch
    idx = np.arange(n) % m
    c = np.arange(n) / m - copies
    gx, gy = np.meshgrid(c, c)
    hz = h[np.ix_(idx, idx)]
    verts = np.stack([gx, gy, hz], axis=-1).reshape(-1, 3)
    uv = (np.stack([gx, gy], axis=-1).reshape(-1, 2) + 0.5 / m)
    faces = grid_faces(n - 1, n - 1)
    return verts.astype(np.float32), faces.astype(np.uint32), uv.astype(np.float32), col.astype(np.float32)
