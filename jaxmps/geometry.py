"""Particle lattices for blocks and rectangular tanks (host-side numpy, any dimension)."""

from __future__ import annotations

import itertools
import math

import numpy as np

from .kernels import lattice_geometry, lattice_keeps, lattice_points
from .state import DUMMY, WALL


MAX_LATTICE_PARTICLES = 50_000_000
"""Most particles one lattice may hold: 50 times the largest size the GPU checks go to (about 1e6
particles, ``benchmarks/device_checks.py``), and a few GB of host memory to lay out. More is almost
always a spacing given in the wrong unit, which would otherwise end in a memory error or an
hours-long loop before anything runs."""


def cells(length: float, l0: float, what: str) -> int:
    """Number of lattice cells of size l0 in ``length``; errors if it is not a positive count."""
    if not (math.isfinite(length) and length > 0):
        raise ValueError(f"{what}={length!r} m: must be a positive finite length")
    ratio = length / l0
    if not ratio < MAX_LATTICE_PARTICLES:  # also an infinite ratio, before int() overflows on it
        _too_many(f"{what}={length!r} m spans {ratio:.3g} spacings of l0={l0} m")
    count = int(round(ratio))
    if count < 1:
        raise ValueError(f"{what}={length!r} m is smaller than the particle spacing l0={l0} m; "
                         f"make it larger or reduce l0")
    return count


def _too_many(what: str):
    raise ValueError(f"{what}: a lattice may hold at most {MAX_LATTICE_PARTICLES:,} particles; use a larger l0 "
                     f"(the spacing is in metres, e.g. 0.005)")


def _check_count(count: int, l0: float, what: str) -> None:
    if count > MAX_LATTICE_PARTICLES:
        _too_many(f"{what}: l0={l0} m gives {count:,} particles")


def block(origin, size, l0: float, what: str = "block", lattice: str = "square") -> np.ndarray:
    """Lattice points filling the box ``[origin, origin + size]`` → ``[n, dim]``.

    ``lattice="square"``: the cell centres of ``round(size / l0)`` cells along each axis.
    ``"hexagonal"`` (:data:`jaxmps.kernels.LATTICES`): the points of the close-packed lattice anchored
    at the coordinate origin, as :func:`tank` lays out its walls, that lie strictly inside the box
    along the horizontal axes (each size rounded to a whole number of spacings, as the square
    lattice rounds to whole cells) and in its ``round(size[-1] / row)`` lowest rows above ``origin[-1]``
    (rows :func:`jaxmps.kernels.lattice_geometry` apart). Against a tank's wall the block continues
    the walls' lattice without a gap or an overlap, so the number density at the wall is the
    interior's.
    """
    if lattice == "square":
        counts = [cells(s, l0, f"{what} size[{a}]") for a, s in enumerate(size)]
        _check_count(math.prod(counts), l0, what)
        axes = [origin[a] + (np.arange(c) + 0.5) * l0 for a, c in enumerate(counts)]
        grid = np.meshgrid(*axes, indexing="ij")
        return np.stack([g.ravel() for g in grid], axis=-1)
    dim = len(size)
    spacing, row = (l0 * v for v in lattice_geometry(dim, lattice))
    for a, s in enumerate(size):
        cells(s, l0, f"{what} size[{a}]")  # a positive length, not too many spacings
    rows = cells(size[-1], row, f"{what} size[{dim - 1}]")
    lo = [origin[a] for a in range(dim - 1)]
    hi = [origin[a] + _whole_spacings(size[a], spacing, dim) for a in range(dim - 1)]
    ranges = [range(int(math.floor(lo[a] / spacing)) - 1, int(math.ceil(hi[a] / spacing)) + 1)
              for a in range(dim - 1)]
    bottom = int(round(origin[-1] / row))
    ranges.append(range(bottom, bottom + rows))
    _check_count(math.prod(len(r) for r in ranges), l0, what)
    position = _points(ranges, dim, lattice, l0)
    tol = 1e-9 * l0
    inside = np.ones(len(position), bool)
    for a in range(dim - 1):
        inside &= (position[:, a] > lo[a] + tol) & (position[:, a] < hi[a] - tol)
    return position[inside]


def _whole_spacings(length: float, spacing: float, dim: int) -> float:
    """``length`` rounded to a whole number of horizontal spacings (odd in 3D), so that a tank of that
    width is its own mirror image on the close-packed lattice: its two side walls alike."""
    count = max(int(round(length / spacing)), 1)
    if dim == 3 and count % 2 == 0:  # the fcc's even-index-sum points mirror onto themselves for odd counts
        count += 1 if length / spacing > count else -1
    return max(count, 1) * spacing


def _points(ranges, dim: int, lattice: str, l0: float) -> np.ndarray:
    """Positions (m) of the lattice points whose integer indices span ``ranges`` (one per axis)."""
    index = np.array(list(itertools.product(*ranges)), dtype=np.int64).reshape(-1, dim)
    index = index[lattice_keeps(index, dim, lattice)]
    return lattice_points(index, dim, lattice) * l0


def tank(inner_size, l0: float, wall_layers: int, dummy_layers: int, lattice: str = "square"):
    """Walls and dummies of an open-topped rectangular tank.

    The tank's inner faces are the planes ``x_a = 0`` and ``x_a = inner_size[a]`` for
    the horizontal axes and ``y = 0`` (the last axis) for the floor; the walls rise to
    ``inner_size[-1]``. ``lattice="square"``: particles sit at cell centres, ``wall_layers``
    of wall and then ``dummy_layers`` of dummy behind each face. ``"hexagonal"``: the points of
    the close-packed lattice (:func:`block`'s) on a face or outside it, walls up to
    ``wall_layers · l0`` beyond the faces and dummies to ``(wall_layers + dummy_layers) · l0``;
    the horizontal sizes are rounded to whole spacings as :func:`block` rounds them.

    Returns:
        ``(position [m, dim], kind [m])``.
    """
    dim = len(inner_size)
    layers = wall_layers + dummy_layers
    if lattice != "square":
        return _close_packed_tank(inner_size, l0, wall_layers, layers, lattice)
    counts = [cells(s, l0, f"tank size[{a}]") for a, s in enumerate(inner_size)]
    ranges = [range(-layers, c + layers) for c in counts[:-1]] + [range(-layers, counts[-1])]
    _check_count(math.prod(len(r) for r in ranges), l0, "tank (walls and dummies included)")
    index = np.array(list(itertools.product(*ranges)))
    outside = np.zeros(len(index), int)  # Chebyshev layer count outside the inner box
    for a in range(dim):
        below = np.maximum(-index[:, a], 0)
        above = np.maximum(index[:, a] - (counts[a] - 1), 0) if a < dim - 1 else 0
        outside = np.maximum(outside, np.maximum(below, above))
    keep = outside > 0
    index, outside = index[keep], outside[keep]
    position = (index + 0.5) * l0
    kind = np.where(outside <= wall_layers, WALL, DUMMY).astype(np.int32)
    return position, kind


def _close_packed_tank(inner_size, l0: float, wall_layers: int, layers: int, lattice: str):
    dim = len(inner_size)
    spacing, row = (l0 * v for v in lattice_geometry(dim, lattice))
    for a, s in enumerate(inner_size):
        cells(s, l0, f"tank size[{a}]")
    inner_size = [_whole_spacings(s, spacing, dim) for s in inner_size[:-1]] + [inner_size[-1]]
    reach = layers * l0
    ranges = [range(int(math.floor(-reach / spacing)) - 1, int(math.ceil((s + reach) / spacing)) + 1)
              for s in inner_size[:-1]]
    ranges.append(range(int(math.floor(-reach / row)) - 1, int(math.ceil(inner_size[-1] / row))))
    _check_count(math.prod(len(r) for r in ranges), l0, "tank (walls and dummies included)")
    position = _points(ranges, dim, lattice, l0)
    position = position[position[:, -1] < inner_size[-1]]
    # distance outside the inner box (0 on a face), along the axis where it is largest
    outside = np.maximum(-position[:, -1], 0.0)
    for a in range(dim - 1):
        outside = np.maximum(outside, np.maximum(-position[:, a], position[:, a] - inner_size[a]))
    tol = 1e-9 * l0
    inner = np.ones(len(position), bool)
    for a in range(dim - 1):
        inner &= (position[:, a] > tol) & (position[:, a] < inner_size[a] - tol)
    inner &= position[:, -1] > tol
    keep = ~inner & (outside <= reach + tol)
    position, outside = position[keep], outside[keep]
    kind = np.where(outside <= wall_layers * l0 + tol, WALL, DUMMY).astype(np.int32)
    return position, kind
