"""Dry walls: the wall and dummy particles above the local free surface, hidden from the fluid.

A wall that rises above the water is, above the water line, a wall in air. Seen by the fluid as it
is, it fills the neighbourhood of the particles at the contact line: their number density has no
deficit on that side, the dry wall particles' zero pressure sets the neighbourhood minimum their
gradient is referred to, and they sit in the Laplacian as zero-pressure neighbours. Those particles
are pushed off the wall and down, and the top rows circulate: in still water on the close-packed
lattice that is where the noise is (docs/model.md, *A close-packed start*). With the rule here, a
static particle ``j`` is left out of fluid particle ``i``'s pair terms of this step (number density,
free surface, pressure gradient and Laplacian, viscosity, shifting) when it lies more than
``margin`` above the highest fluid particle of ``i``'s neighbourhood (``i`` included):

    hidden_ij = static_j  and  y_j > max(y_i, max_{fluid k ∈ N(i)} y_k) + margin.

Below the water every wall particle stays seen, and a wall that the fluid runs up becomes seen
as the fluid reaches it. The collision model and the hard cores keep every pair, so a hidden
wall still stops a particle that reaches it; a lid above the fluid would be hidden from the
pressure until the fluid came within ``margin`` of its height, which is why the rule is an option
(``SolverSpec.hide_dry_walls``) for open tanks. Beyond the 1996 scheme.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from ..neighbors import PairGeometry
from . import note_traced

DRY_MARGIN = 0.5  # in l0: half a row above the fluid's top, so the wall beside the top row stays seen


def hide_dry_walls(geometry: PairGeometry, position: jax.Array, static: jax.Array, fluid: jax.Array,
                   fluid_rows: jax.Array, l0: float, far: float) -> PairGeometry:
    """``geometry`` with the dry static neighbours of fluid rows removed (empty slots).

    Args:
        geometry: pair geometry, ``[rows, k]`` slots.
        position: ``[n, dim]`` positions of every particle (the configuration of ``geometry``).
        static: ``[n]`` bool, wall and dummy particles.
        fluid: ``[n]`` bool, fluid particles.
        fluid_rows: ``[rows]`` bool, the rows whose neighbours are filtered.
        l0: spacing (m); the margin is :data:`DRY_MARGIN` l0.
        far: the distance of empty slots (beyond every radius, as in :func:`jaxmps.neighbors.pair_geometry`).

    Returns:
        A :class:`PairGeometry` whose hidden slots are invalid and beyond every radius.
    """
    note_traced("dry_walls")
    height = position[:, -1]
    rows = geometry.idx.shape[0]
    height_j = height.at[geometry.idx].get(mode="promise_in_bounds")
    fluid_j = fluid.at[geometry.idx].get(mode="promise_in_bounds") & geometry.valid
    top = jnp.maximum(jnp.max(jnp.where(fluid_j, height_j, -jnp.inf), axis=1), height[:rows])
    hidden = (static.at[geometry.idx].get(mode="promise_in_bounds") & geometry.valid
              & (height_j > top[:, None] + DRY_MARGIN * l0) & fluid_rows[:, None])
    return dataclasses.replace(geometry, valid=geometry.valid & ~hidden,
                               distance=jnp.where(hidden, far, geometry.distance))
