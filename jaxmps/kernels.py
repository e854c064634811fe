"""MPS weight function and lattice constants (Koshizuka & Oka 1996, eqs. 2–6)."""

from __future__ import annotations

import functools
import itertools

import jax.numpy as jnp
import numpy as np


def weight(distance, radius):
    """MPS weight ``w(r) = r_e / r - 1`` for ``0 < r < r_e``, else 0.

    Args:
        distance: array of pair distances (any shape).
        radius: effective radius ``r_e`` (scalar).

    Returns:
        Array of the same shape as ``distance``. Zero distances (padding, self)
        give zero weight and no division by zero in either direction of autodiff.
    """
    inside = (distance > 0) & (distance < radius)
    safe = jnp.where(inside, distance, radius)
    return jnp.where(inside, radius / safe - 1.0, 0.0)


def _lattice_neighbours(dim: int, radius_ratio: float):
    """Offsets ``[m, dim]``, distances ``[m]`` and weights ``[m]`` of an interior particle's
    neighbours within ``radius_ratio`` on a unit square (2D) or cubic (3D) lattice."""
    reach = int(np.ceil(radius_ratio))
    offsets = np.array(list(itertools.product(range(-reach, reach + 1), repeat=dim)), float)
    r = np.linalg.norm(offsets, axis=1)
    inside = (r > 0) & (r < radius_ratio)
    return offsets[inside], r[inside], radius_ratio / r[inside] - 1.0


@functools.lru_cache(maxsize=None)
def lattice_constants(dim: int, radius_ratio: float) -> tuple[float, float, int]:
    """Number density, λ and neighbour count of an interior particle of a unit lattice.

    Args:
        dim: 2 or 3.
        radius_ratio: ``r_e / l0``.

    Returns:
        ``(n0, lambda_over_l0_squared, neighbour_count)`` for a square (2D) or
        cubic (3D) lattice of spacing 1: ``n0 = Σ w(|r_j|)``,
        ``λ = Σ w |r_j|² / Σ w`` (Koshizuka & Oka 1996, eq. 6).
    """
    _, r, w = _lattice_neighbours(dim, radius_ratio)
    n0 = float(w.sum())
    lam = float((w * r**2).sum() / w.sum())
    return n0, lam, int(len(w))


@functools.lru_cache(maxsize=None)
def flat_surface_ghost_table(dim: int, radius_ratio: float, beta: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Virtual-particle weights that put ``P = 0`` half a spacing above a flat free surface.

    A particle ``k`` rows below a flat surface of a unit lattice (the surface half a spacing above
    the top row, at height ``δ = k + ½`` over it) misses the neighbours with ``Δy > k``. Counted as
    virtual neighbours at zero pressure, they make the Laplacian see ``P = 0`` at their weighted
    mean height (1.23 spacings above the top row for r_e = 3.1), so a still column carries about
    one spacing of extra head. Given instead the pressure extrapolated linearly to zero at the
    surface (a ghost value, ``P_v = P_i (1 - Δy/δ)``), they add ``Σ_missing w Δy / δ · P_i`` to the
    diagonal: the missing weight times ``κ = Σ_missing w Δy / (δ · deficit)``.

    Args:
        dim: 2 or 3.
        radius_ratio: the Laplacian's ``r_e / l0``.
        beta: the surface threshold: the deficit is ``β n0 - n`` (where positive).

    Returns:
        ``(deficits, kappas)``, increasing in the deficit, for the depths whose deficit is positive.
    """
    offsets, _, w = _lattice_neighbours(dim, radius_ratio)
    n0 = w.sum()
    rise = offsets[:, -1]
    points = []
    for k in range(int(np.ceil(radius_ratio))):
        missing = rise > k
        deficit = w[missing].sum() - (1.0 - beta) * n0
        if deficit > 0:
            points.append((float(deficit), float((w[missing] * rise[missing]).sum() / ((k + 0.5) * deficit))))
    points.sort()
    return tuple(p[0] for p in points), tuple(p[1] for p in points)
