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


LATTICES = ("square", "hexagonal")
"""Initial particle arrangements. ``"square"``: the square (2D) or cubic (3D) lattice of spacing l0
(Koshizuka & Oka 1996). ``"hexagonal"``: the close-packed arrangement with the same volume
``l0^d`` per particle: in 2D the triangular lattice of horizontal rows (nearest distance
``(2/√3)^½ l0`` = 1.0746 l0, rows 0.9306 l0 apart, odd rows shifted half a spacing); in 3D the
face-centred cubic lattice, the points of a cubic grid of spacing ``4^⅓ l0 / 2`` whose index sum
is even (nearest distance ``2^⅙ l0`` = 1.1225 l0, horizontal layers 0.7937 l0 apart)."""


def lattice_geometry(dim: int, lattice: str) -> tuple[float, float]:
    """``(spacing, row)`` of a unit lattice (l0 = 1): the grid step along a horizontal axis and the
    distance between horizontal rows (layers). Square: ``(1, 1)``; hexagonal 2D: ``(1.0746,
    0.9306)`` (the nearest distance and the row distance); face-centred cubic: ``(0.7937, 0.7937)``
    (the step of the cubic grid whose even-index points it is)."""
    if lattice == "square":
        return 1.0, 1.0
    if lattice != "hexagonal":
        raise ValueError(f"lattice={lattice!r} is not one of {LATTICES}")
    if dim == 2:
        a = (2.0 / 3.0**0.5) ** 0.5
        return a, a * 3.0**0.5 / 2.0
    step = 4.0 ** (1.0 / 3.0) / 2.0
    return step, step


def lattice_points(index: np.ndarray, dim: int, lattice: str) -> np.ndarray:
    """Positions (l0 = 1) of the lattice points with integer ``index [m, dim]`` (the last axis vertical),
    every point at half a row from the planes ``x_a = 0`` when the index is 0.

    Square: ``index + ½``. Hexagonal 2D: row ``m = index[:, 1]`` at height ``(m + ½) row``, its
    points at ``(n + ½ + ½ (m mod 2)) spacing``. Face-centred cubic: ``(index + ½) step`` for the
    indices whose sum is even (the others are dropped: pass them and filter with
    :func:`lattice_keeps`)."""
    index = np.asarray(index)
    spacing, row = lattice_geometry(dim, lattice)
    if lattice == "square":
        return index + 0.5
    if dim == 2:
        x = (index[:, 0] + 0.5 + 0.5 * (index[:, 1] % 2)) * spacing
        return np.stack([x, (index[:, 1] + 0.5) * row], axis=-1)
    return (index + 0.5) * spacing


def lattice_keeps(index: np.ndarray, dim: int, lattice: str) -> np.ndarray:
    """``[m]`` bool: which integer indices are lattice points (all but the odd-sum ones of the fcc)."""
    index = np.asarray(index)
    if lattice == "hexagonal" and dim == 3:
        return index.sum(axis=-1) % 2 == 0
    return np.ones(len(index), bool)


def _lattice_neighbours(dim: int, radius_ratio: float, lattice: str = "square"):
    """Offsets ``[m, dim]``, distances ``[m]`` and weights ``[m]`` of an interior particle's
    neighbours within ``radius_ratio`` on a unit lattice (:data:`LATTICES`, volume 1 per particle)."""
    spacing, row = lattice_geometry(dim, lattice)
    # the square lattice's own reach keeps its offsets, and the sums over them, in the order they always had
    reach = int(np.ceil(radius_ratio)) if lattice == "square" else int(np.ceil(radius_ratio / min(spacing, row))) + 1
    index = np.array(list(itertools.product(range(-reach, reach + 1), repeat=dim)))
    index = index[lattice_keeps(index, dim, lattice)]
    offsets = lattice_points(index, dim, lattice) - lattice_points(np.zeros((1, dim), int), dim, lattice)
    r = np.linalg.norm(offsets, axis=1)
    inside = (r > 1e-9) & (r < radius_ratio)
    return offsets[inside], r[inside], radius_ratio / r[inside] - 1.0


@functools.lru_cache(maxsize=None)
def lattice_constants(dim: int, radius_ratio: float, lattice: str = "square") -> tuple[float, float, int]:
    """Number density, λ and neighbour count of an interior particle of a unit lattice.

    Args:
        dim: 2 or 3.
        radius_ratio: ``r_e / l0``.
        lattice: ``"square"`` (square in 2D, cubic in 3D; Koshizuka & Oka's) or ``"hexagonal"``
            (triangular in 2D, face-centred cubic in 3D), both with volume ``l0^d`` per particle.

    Returns:
        ``(n0, lambda_over_l0_squared, neighbour_count)`` for the lattice of spacing 1:
        ``n0 = Σ w(|r_j|)``, ``λ = Σ w |r_j|² / Σ w`` (Koshizuka & Oka 1996, eq. 6).
    """
    _, r, w = _lattice_neighbours(dim, radius_ratio, lattice)
    n0 = float(w.sum())
    lam = float((w * r**2).sum() / w.sum())
    return n0, lam, int(len(w))


@functools.lru_cache(maxsize=None)
def flat_surface_ghost_table(dim: int, radius_ratio: float, beta: float,
                             lattice: str = "square") -> tuple[tuple[float, ...], tuple[float, ...]]:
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
        lattice: :data:`LATTICES`; its rows lie :func:`lattice_geometry`'s ``row`` apart, and the
            surface half a row above the top one.

    Returns:
        ``(deficits, kappas)``, increasing in the deficit, for the depths whose deficit is positive.
    """
    offsets, _, w = _lattice_neighbours(dim, radius_ratio, lattice)
    row = lattice_geometry(dim, lattice)[1]
    n0 = w.sum()
    rise = offsets[:, -1]
    points = []
    for k in range(int(np.ceil(radius_ratio / row))):
        missing = rise > (k + 1e-6) * row
        deficit = w[missing].sum() - (1.0 - beta) * n0
        if deficit > 0:
            points.append((float(deficit),
                           float((w[missing] * rise[missing]).sum() / ((k + 0.5) * row * deficit))))
    points.sort()
    return tuple(p[0] for p in points), tuple(p[1] for p in points)
