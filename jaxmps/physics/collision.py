"""Collision model for too-close particle pairs (Koshizuka-lab textbook, MPS-Basic).

Pairs closer than ``collision_ratio · l0`` that approach each other exchange
the normal part of their relative velocity with restitution ``e``; a fixed
particle (wall, dummy) acts as a partner of infinite mass.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..neighbors import PairGeometry, gather, own, slot_sum
from . import note_traced


def collide(velocity, moving, geometry: PairGeometry, distance_limit, restitution) -> jax.Array:
    """Velocities of the equation-owning rows after the collision impulses → ``[rows, dim]``.

    Args:
        velocity: ``[n, dim]`` predicted velocities.
        moving: ``[n]`` bool, particles integrated in time.
        geometry: pair geometry at the predicted positions.
        distance_limit: collision distance (m).
        restitution: coefficient of restitution in [0, 1].
    """
    note_traced("collision")
    close = geometry.valid & (geometry.distance < distance_limit)
    dim = velocity.shape[-1]
    # one coordinate at a time on [rows, k] arrays (faster on the CPU than a trailing dim of 2-3)
    normal = [geometry.displacement[..., d] / geometry.distance for d in range(dim)]  # i -> j
    u_i = own(velocity, geometry)
    approach = sum((u_i[:, d, None] - gather(velocity[:, d], geometry)) * normal[d]
                   for d in range(dim))  # > 0: closing in
    moving_j = gather(moving, geometry)
    # Equal masses share the impulse; a fixed partner takes none of it.
    share = jnp.where(moving_j, 0.5, 1.0) * (1.0 + restitution)
    impulse = jnp.where(close & (approach > 0), share * approach, 0.0)
    dv = -jnp.stack([slot_sum(impulse * normal[d]) for d in range(dim)], axis=-1)
    return jnp.where(own(moving, geometry)[:, None], u_i + dv, u_i)
