"""Neighbour search via jax-md's cell list, and the per-step pair geometry.

One dense jax-md list is kept at the largest interaction radius plus a skin;
the smaller radii are masks on the same pairs. jax-md's cell list wants
positions inside its box ``[0, L)``, so positions are shifted to the domain's
lower corner and projected into the box before every search. The projection is
non-expansive (it never increases a distance), so every pair that is within
range in true coordinates is still found; particles that splash out of the
domain keep correct neighbourhoods and are only reported.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax_md import partition, space

from .spec import SolverSpec


class NeighborSearch(NamedTuple):
    """Pair of functions over a jax-md dense neighbour list.

    Attributes:
        allocate: ``allocate(position, extra_capacity=0) -> NeighborList`` (host side,
            not jittable: it sizes the list).
        update: ``update(position, nbrs, axis_name=None) -> NeighborList`` (jittable;
            rebuilds only when a particle has moved more than half the skin). Inside
            ``vmap(..., axis_name=name)`` pass the axis name: the decision is then taken
            once for the batch instead of rebuilding every member every step.
    """

    allocate: Callable
    update: Callable


def _box_coordinates(position, lo, size):
    shifted = jax.lax.stop_gradient(position) - lo
    # Stay strictly inside [0, size): jax-md hashes a position equal to size into a wrapped cell.
    return jnp.clip(shifted, 0.0, size * (1.0 - 1e-6))


def make_neighbor_search(spec: SolverSpec, capacity_multiplier: float = 1.3) -> NeighborSearch:
    """Builds the jax-md neighbour search for ``spec``'s domain and radii.

    Args:
        spec: the static spec (domain, l0, radii, skin).
        capacity_multiplier: head-room of the dense list over the occupancy seen at allocation.
    """
    lo = jnp.asarray(spec.domain_lo)
    size = jnp.asarray(spec.domain_hi) - lo
    displacement, _ = space.free()
    neighbor_fn = partition.neighbor_list(
        displacement,
        size,
        r_cutoff=spec.cutoff,
        dr_threshold=spec.neighbor_skin * spec.l0,
        capacity_multiplier=capacity_multiplier,
        format=partition.Dense,
    )

    cell_list_fns = {}

    def allocate(position, extra_capacity: int = 0):
        box_pos = _box_coordinates(jnp.asarray(position), lo.astype(position.dtype), size.astype(position.dtype))
        nbrs = neighbor_fn.allocate(box_pos, extra_capacity=extra_capacity)
        # jax-md makes a new (equivalent) cell-list function at every allocation; it is a static field
        # of the list, so reuse the first one of equal capacity to let jit reuse compiled code.
        key = (nbrs.cell_list_capacity, nbrs.cell_size)
        return dataclasses.replace(nbrs, cell_list_fn=cell_list_fns.setdefault(key, nbrs.cell_list_fn))

    half_skin_sq = (0.5 * spec.neighbor_skin * spec.l0) ** 2

    def update(position, nbrs, axis_name=None):
        box_pos = _box_coordinates(position, lo.astype(position.dtype), size.astype(position.dtype))
        if axis_name is None:
            return neighbor_fn.update(box_pos, nbrs)
        # Under vmap, jax-md's own `cond` on a batched predicate becomes a `select` that rebuilds every
        # member's list at every step. Decide once for the whole batch (a collective over the vmapped
        # axis gives an unbatched predicate, so this stays a real branch): rebuild when any member has
        # moved more than half the skin; inside, jax-md rebuilds the members that need it.
        moved = jnp.sum((box_pos - nbrs.reference_position) ** 2, axis=-1) > half_skin_sq
        need = jax.lax.psum(jnp.any(moved).astype(jnp.int32), axis_name) > 0
        return jax.lax.cond(need, lambda: neighbor_fn.update(box_pos, nbrs), lambda: nbrs)

    return NeighborSearch(allocate=allocate, update=update)


def overflowed(nbrs) -> jax.Array:
    """``[]`` bool: the list (or its cell list) ran out of capacity."""
    return jnp.asarray(nbrs.did_buffer_overflow) != 0


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PairGeometry:
    """Pair displacements and distances of one configuration, computed once per step.

    ``rows`` is the number of particles whose own equations are evaluated (all but the
    trailing dummies); neighbours ``j`` range over every particle.

    Attributes:
        idx: ``[rows, k]`` neighbour indices (empty slots point at particle 0).
        valid: ``[rows, k]`` bool, slot holds a real neighbour.
        displacement: ``[rows, k, dim]`` ``r_j - r_i``.
        distance: ``[rows, k]`` ``|r_j - r_i|`` (a value beyond every radius in empty slots).
    """

    idx: jax.Array
    valid: jax.Array
    displacement: jax.Array
    distance: jax.Array


def pair_geometry(position: jax.Array, idx: jax.Array, far: float, n_rows: int | None = None) -> PairGeometry:
    """Gathers the pair geometry of ``position`` over neighbour indices ``idx``.

    Args:
        position: ``[n, dim]``.
        idx: ``[n, k]`` int neighbour indices from jax-md (``n`` = empty).
        far: distance assigned to empty slots (beyond every radius).
        n_rows: keep only the first ``n_rows`` particles' rows (the ones whose own
            equations are evaluated; trailing dummies only appear as neighbours).
    """
    n = position.shape[0]
    rows = n if n_rows is None else n_rows
    idx = idx[:rows]
    valid = idx < n
    safe_idx = jnp.where(valid, idx, 0)
    # One coordinate at a time on [rows, k] arrays: XLA:CPU vectorises these far better than
    # [rows, k, dim] arrays with a trailing dimension of 2 or 3 (0.50 against 0.91 ms at 3k particles).
    components = [jnp.where(valid, position[:, d].at[safe_idx].get(mode="promise_in_bounds")
                            - position[:rows, d, None], 0.0) for d in range(position.shape[-1])]
    sq = sum(c * c for c in components)
    # sqrt has an infinite derivative at 0: keep empty and coincident slots off it.
    positive = valid & (sq > 0)
    dist = jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), far)
    return PairGeometry(idx=safe_idx, valid=valid, displacement=jnp.stack(components, axis=-1), distance=dist)


def own(values: jax.Array, geometry: PairGeometry) -> jax.Array:
    """The rows of ``values`` that own an equation: ``values[:n_rows]``."""
    return values[: geometry.idx.shape[0]]


def gather(values: jax.Array, geometry: PairGeometry) -> jax.Array:
    """``values[j]`` for every pair slot: ``[n, k, ...]``.

    The indices were made safe in :func:`pair_geometry` (empty slots point at 0 with
    zero weight), so the gather skips XLA's bounds handling.
    """
    return values.at[geometry.idx].get(mode="promise_in_bounds")


def weighted_neighbor_sum(vectors: jax.Array, geometry: PairGeometry, w: jax.Array) -> jax.Array:
    """``Σ_j w_ij v_j`` for ``[n, dim]`` vectors → ``[rows, dim]``.

    One component at a time on ``[rows, k]`` arrays: XLA:CPU vectorises these far better than a
    ``[rows, k, dim]`` gather with a trailing dimension of 2 or 3.
    """
    return jnp.stack([jnp.sum(w * gather(vectors[:, d], geometry), axis=1) for d in range(vectors.shape[-1])],
                     axis=-1)


def brute_force_pairs(position, cutoff):
    """Set of ``(i, j)`` with ``0 < |r_i - r_j| < cutoff`` by all-pairs search (host numpy; tests)."""
    import numpy as np

    p = np.asarray(position)
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
    i, j = np.nonzero((d < cutoff) & ~np.eye(len(p), dtype=bool))
    return set(zip(i.tolist(), j.tolist()))
