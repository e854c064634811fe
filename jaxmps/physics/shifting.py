"""Particle shifting: fluid positions nudged towards a uniform distribution (beyond the 1996 scheme).

Each step, after the projection, a fluid particle moves away from where its neighbours crowd,

    δr_i = -C l0² (d/n0) Σ_j (r_j - r_i) w_ij / |r_ij|²,

the MPS gradient of a uniform field evaluated over the number-density neighbourhood (walls
and dummies included), so ``δr = 0`` on a perfect lattice and a particle that has come too
close to a neighbour is pushed back towards the middle of its gap. This is the repulsive
shifting of Xu, Stansby & Laurence (2009) with a fixed strength ``C`` per step instead of
their ``C · u_max dt``: still water, whose speeds are spurious, needs the shift as much as a
fast flow does. Velocities are not corrected (the shift is at most ``0.1 l0`` per step and
zero where the particles are evenly spaced).

At the free surface (particles whose Laplacian neighbourhood has a deficit) only the
tangential part is kept (Lind et al. 2012): the neighbourhood is one-sided there, and its
normal part would push the particle out of the fluid. The surface normal is the direction
of ``Σ_j (r_j - r_i) w_ij`` over the Laplacian radius.

Measured on still water (20 rows at l0 = 1 cm, 5 s after settling, three runs that differ by
round-off; ``docs/model.md``), with ghost virtual pressures: ``C = 0.01`` halves the spurious
speed (max 10.0-13.2 % of sqrt(gH) to 5.3-5.7 %, RMS 1.4-1.5 % to 0.58-0.66 %) and keeps the
bottom pressure as steady (std over time 0.20-0.28 % without, 0.10-0.17 % with). With
zero-pressure virtual particles it took the std from 4.0-7.3 % to 0.13-1.99 %.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..neighbors import PairGeometry
from ..operators import _inverse_square, displacement_sum
from . import note_traced

MAX_SHIFT = 0.1  # largest shift per step, in l0


def shifting_displacement(geometry: PairGeometry, w_density, w_surface, at_surface, strength: float, n0: float,
                          l0: float) -> jax.Array:
    """Shift of every row's position this step → ``[rows, dim]`` (m).

    Args:
        geometry: pair geometry of the configuration being shifted.
        w_density: ``[rows, k]`` weights at the number-density radius over every neighbour.
        w_surface: ``[rows, k]`` weights at the Laplacian radius (the surface normal).
        at_surface: ``[rows]`` bool, rows that keep only the tangential part.
        strength: ``C``, static.
        n0: lattice number density of the ``w_density`` radius.
        l0: spacing (m).
    """
    note_traced("shifting")
    dim = geometry.displacement.shape[-1]
    # the MPS gradient of a uniform field with zero reference: d/n0 Σ_j r_ij w_ij / |r_ij|²
    crowding = displacement_sum(geometry, _inverse_square(geometry, w_density))
    shift = -strength * l0 * l0 * (dim / n0) * crowding
    inward = displacement_sum(geometry, w_surface)
    normal = inward / jnp.sqrt(jnp.sum(inward * inward, axis=-1, keepdims=True) + (1e-6 * l0) ** 2)
    tangential = shift - jnp.sum(shift * normal, axis=-1, keepdims=True) * normal
    shift = jnp.where(at_surface[:, None], tangential, shift)
    size = jnp.sqrt(jnp.sum(shift * shift, axis=-1, keepdims=True) + (1e-9 * l0) ** 2)
    return shift * (MAX_SHIFT * l0 / jnp.maximum(size, MAX_SHIFT * l0))
