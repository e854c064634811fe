"""Particle lattices for blocks and rectangular tanks (host-side numpy, any dimension)."""

from __future__ import annotations

import itertools
import math

import numpy as np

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


def block(origin, size, l0: float, what: str = "block") -> np.ndarray:
    """Cell-centred lattice filling the box ``[origin, origin + size]`` → ``[n, dim]``."""
    counts = [cells(s, l0, f"{what} size[{a}]") for a, s in enumerate(size)]
    _check_count(math.prod(counts), l0, what)
    axes = [origin[a] + (np.arange(c) + 0.5) * l0 for a, c in enumerate(counts)]
    grid = np.meshgrid(*axes, indexing="ij")
    return np.stack([g.ravel() for g in grid], axis=-1)


def tank(inner_size, l0: float, wall_layers: int, dummy_layers: int):
    """Walls and dummies of an open-topped rectangular tank.

    The tank's inner faces are the planes ``x_a = 0`` and ``x_a = inner_size[a]`` for
    the horizontal axes and ``y = 0`` (the last axis) for the floor; the walls rise to
    ``inner_size[-1]``. Particles sit at cell centres, ``wall_layers`` of wall and then
    ``dummy_layers`` of dummy behind each face.

    Returns:
        ``(position [m, dim], kind [m])``.
    """
    dim = len(inner_size)
    layers = wall_layers + dummy_layers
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
