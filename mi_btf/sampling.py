"""Measured direction sets (angular samplings) of BTFs.

Directions are unit vectors in the material's local frame: z is the surface
normal, x the texture u axis, y = z × x the texture v axis; the azimuth φ is
measured from +x towards +y.
"""
from __future__ import annotations

import numpy as np

#: Bonn UBO2003 / ATRIUM: 81 directions, used for both views and lights.
UBO2003 = ((0.0, 15.0, 30.0, 45.0, 60.0, 75.0), (1, 6, 12, 18, 20, 24))
#: Bonn UBO2014: 151 directions.
UBO2014 = ((0.0, 11.0, 23.5, 30.0, 37.5, 45.0, 52.5, 60.0, 67.5, 75.0),
           (1, 6, 12, 12, 12, 18, 18, 24, 24, 24))
SAMPLINGS = {"ubo2003": UBO2003, "ubo2014": UBO2014}


def ring_angles(thetas_deg, counts) -> np.ndarray:
    """(N, 2) float64 (θ, φ) in degrees: `counts[i]` azimuths evenly spaced
    from φ = 0 on the ring of inclination `thetas_deg[i]`, ring by ring."""
    out = []
    for theta, n in zip(thetas_deg, counts):
        for j in range(n):
            out.append((float(theta), 360.0 * j / n))
    return np.asarray(out, dtype=np.float64)


def angles_to_dirs(theta_deg, phi_deg) -> np.ndarray:
    """(N, 3) float32 unit vectors from inclination θ and azimuth φ (degrees)."""
    t = np.radians(np.asarray(theta_deg, dtype=np.float64))
    p = np.radians(np.asarray(phi_deg, dtype=np.float64))
    d = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=-1)
    return d.astype(np.float32)


def dirs_to_angles(d) -> tuple[np.ndarray, np.ndarray]:
    """Inclination θ in [0, 180] and azimuth φ in [0, 360) (degrees) of (N, 3) vectors."""
    d = np.asarray(d, dtype=np.float64)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    theta = np.degrees(np.arccos(np.clip(d[..., 2], -1.0, 1.0)))
    phi = np.degrees(np.arctan2(d[..., 1], d[..., 0])) % 360.0
    return theta, phi


def directions(name: str) -> np.ndarray:
    """(N, 3) float32 unit vectors of a built-in sampling ('ubo2003', 'ubo2014')."""
    try:
        thetas, counts = SAMPLINGS[name]
    except KeyError:
        raise ValueError(f"unknown sampling {name!r}; built in: {', '.join(SAMPLINGS)}") from None
    a = ring_angles(thetas, counts)
    return angles_to_dirs(a[:, 0], a[:, 1])


def identify(d, tol_deg: float = 0.05) -> str | None:
    """Name of the built-in sampling equal to the (N, 3) directions `d`, or None."""
    d = np.asarray(d, dtype=np.float64)
    for name in SAMPLINGS:
        ref = directions(name).astype(np.float64)
        if ref.shape == d.shape:
            cos = np.clip(np.sum(ref * d, axis=-1), -1.0, 1.0)
            if np.degrees(np.arccos(cos)).max() <= tol_deg:
                return name
    return None


def check_directions(d, what: str = "directions") -> np.ndarray:
    """Validate (N, 3) unit vectors in the upper hemisphere (at most 65536 of them);
    returns a float32 copy. Raises ValueError naming `what`."""
    if isinstance(d, list) and not all(isinstance(r, list) and len(r) == 3 and
                                       all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in r)
                                       for r in d):
        raise ValueError(f"{what}: expected a list of [x, y, z] number triples")
    try:
        d = np.asarray(d, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{what}: expected an (N, 3) array of numbers") from None
    if d.ndim == 2 and d.shape[0] > 1 << 16:
        raise ValueError(f"{what}: {d.shape[0]} directions, more than 65536")
    if d.ndim != 2 or d.shape[1] != 3 or d.shape[0] < 3:
        raise ValueError(f"{what}: expected an (N >= 3, 3) array, got shape {d.shape}")
    if not np.all(np.isfinite(d)):
        raise ValueError(f"{what}: non-finite values")
    n = np.linalg.norm(d, axis=1)
    if np.abs(n - 1.0).max() > 1e-3:
        raise ValueError(f"{what}: not unit vectors (|d| from {n.min():.4f} to {n.max():.4f})")
    if d[:, 2].min() <= 1e-4:
        raise ValueError(f"{what}: directions must lie strictly above the horizon (z > 0)")
    return (d / n[:, None]).astype(np.float32)
