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
import numpy as np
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


def _prefix_count(mask: jax.Array) -> jax.Array:
    """``[n, m]`` inclusive running count of ``mask`` along its rows (Hillis–Steele doubling).

    In the narrowest integer that holds ``m``: XLA:CPU's own ``cumsum`` costs 2.1 ms on the
    ``[3032, 180]`` candidate table of the paper's dam break, this doubling 0.6-0.8 ms.
    """
    m = mask.shape[1]
    count = mask.astype(jnp.uint8 if m < 2**8 else jnp.int16 if m < 2**15 else jnp.int32)
    column = jnp.arange(m)

    def double(step, count):
        shift = 2**step
        return count + jnp.where(column >= shift, jnp.roll(count, shift, axis=1), 0)

    # A loop, not unrolled: XLA:CPU fuses unrolled doubling steps into each other and recomputes the
    # earlier steps (and the mask's gathers) inside every later one (7.3 instead of 0.6 ms).
    return jax.lax.fori_loop(0, max(1, (m - 1).bit_length()), double, count)


def _rebuild_dense(position: jax.Array, nbrs, cutoff_sq: float, n_rows: int | None = None):
    """jax-md's dense rebuild from its cell list, its pair arithmetic written one coordinate at a time.

    The same list jax-md's ``update`` builds (same candidates from the 3^d cells around each
    particle's cell, same order, same overflow bits; tested equal), in 2.9 ms instead of
    9.5 ms for the paper's dam break (3,032 particles, 180 candidates a particle): jax-md
    gathers ``[n, m, dim]`` candidate positions twice and runs XLA's ``cumsum``, both of which
    XLA:CPU handles poorly (see :func:`pair_geometry`, :func:`_prefix_count`). jax-md still
    sizes the list and its cell list (``allocate``) and bins the particles into cells.

    Args:
        position: ``[n, dim]`` box coordinates.
        nbrs: a dense jax-md ``NeighborList`` with a cell list.
        cutoff_sq: squared list radius (interaction cutoff plus skin).
        n_rows: rebuild only the first ``n_rows`` rows (the particles that own an equation; the
            trailing dummies only appear as neighbours, see :func:`pair_geometry`). The other rows
            are left empty (``n``) and do not count towards overflow. ``None``: every row.
    """
    n, dim = position.shape
    rows = n if n_rows is None else n_rows
    cells = nbrs.cell_list_fn.update(position, nbrs.cell_list_capacity)
    id_buffer = cells.id_buffer  # [cells along dim-1, ..., cells along 0, capacity, 1]
    capacity = id_buffer.shape[dim]
    buffer_shape = id_buffer.shape[:dim]
    cells_per_side = buffer_shape[::-1]
    hash_multipliers = [1]
    for i in range(1, dim):
        hash_multipliers.append(hash_multipliers[-1] * buffer_shape[dim - i])
    shifts = np.stack(np.meshgrid(*[np.arange(-1, 2)] * dim, indexing="ij"), axis=-1).reshape(-1, dim)  # [3^d, dim]
    cell = sum(jnp.mod(cells.particle_cell_id[:rows, d, None] + shifts[None, :, d], cells_per_side[d])
               * hash_multipliers[d] for d in range(dim))  # [rows, 3^d]
    candidate = id_buffer.reshape(-1, capacity)[cell.reshape(-1)].reshape(rows, -1)  # [rows, m]
    real = (candidate < n) & (candidate != jnp.arange(rows)[:, None])
    safe = jnp.where(real, candidate, 0)
    sq = sum((position[:, d].at[safe].get(mode="promise_in_bounds") - position[:rows, d, None]) ** 2
             for d in range(dim))
    keep = real & (sq < cutoff_sq)
    rank = _prefix_count(keep).astype(jnp.int32)
    k = nbrs.idx.shape[1]
    slot = jnp.where(keep & (rank <= k), rank - 1, k) + (jnp.arange(rows, dtype=jnp.int32) * (k + 1))[:, None]
    idx = (jnp.full((rows * (k + 1),), n, jnp.int32).at[slot.reshape(-1)].set(candidate.reshape(-1),
                                                                                 mode="promise_in_bounds")
           .reshape(rows, k + 1)[:, :k])
    if rows < n:
        idx = jnp.concatenate([idx, jnp.full((n - rows, k), n, jnp.int32)])
    error = (nbrs.error.update(partition.PEC.CELL_LIST_OVERFLOW, cells.did_buffer_overflow)
             .update(partition.PEC.NEIGHBOR_LIST_OVERFLOW, jnp.max(rank[:, -1]) > nbrs.max_occupancy))
    return dataclasses.replace(nbrs, idx=idx, reference_position=position, error=error)


def make_neighbor_search(spec: SolverSpec, capacity_multiplier: float = 1.3,
                         coordinatewise_rebuild: bool = True) -> NeighborSearch:
    """Builds the jax-md neighbour search for ``spec``'s domain and radii.

    Args:
        spec: the static spec (domain, l0, radii, skin; ``n_dummy`` trailing dummy particles, whose
            own rows a rebuild leaves empty: no equation reads them).
        capacity_multiplier: head-room of the dense list over the occupancy seen at allocation.
        coordinatewise_rebuild: rebuild from jax-md's cell list with :func:`_rebuild_dense`
            (the same list in the rows that own an equation, 3x faster on the CPU); False:
            jax-md's own ``update``, every row.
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
    cutoff_sq = (spec.cutoff + spec.neighbor_skin * spec.l0) ** 2  # jax-md lists pairs within r_cutoff + dr_threshold

    def rebuild_if_moved(box_pos, nbrs):
        if not coordinatewise_rebuild or nbrs.cell_list_fn is None:  # jax-md's all-pairs path in tiny boxes
            return neighbor_fn.update(box_pos, nbrs)
        moved = jnp.any(jnp.sum((box_pos - nbrs.reference_position) ** 2, axis=-1) > half_skin_sq)
        rows = box_pos.shape[0] - spec.n_dummy
        return jax.lax.cond(moved, lambda: _rebuild_dense(box_pos, nbrs, cutoff_sq, rows), lambda: nbrs)

    def update(position, nbrs, axis_name=None):
        box_pos = _box_coordinates(position, lo.astype(position.dtype), size.astype(position.dtype))
        if axis_name is None:
            return rebuild_if_moved(box_pos, nbrs)
        # Under vmap, a `cond` on a batched predicate becomes a `select` that rebuilds every member's
        # list at every step. Decide once for the whole batch (a collective over the vmapped axis
        # gives an unbatched predicate, so this stays a real branch): rebuild when any member has
        # moved more than half the skin; inside, the members that need it are rebuilt.
        moved = jnp.sum((box_pos - nbrs.reference_position) ** 2, axis=-1) > half_skin_sq
        need = jax.lax.psum(jnp.any(moved).astype(jnp.int32), axis_name) > 0
        return jax.lax.cond(need, lambda: rebuild_if_moved(box_pos, nbrs), lambda: nbrs)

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


def compact_slots(geometry: PairGeometry, keep: jax.Array, width: int,
                  far: float) -> tuple[PairGeometry, jax.Array, jax.Array]:
    """The slots where ``keep`` holds, moved to the front of each row, the rows cut to ``width`` slots.

    For an iterative pair solve whose pairs are a few of a row's neighbours (the contacts within
    the number-density radius are about a third of the list at the largest radius plus the skin):
    its sweeps then run over ``[rows, width]`` instead of ``[rows, k]`` arrays. Kept slots stay in
    their order; the slots past a row's kept ones are empty (``valid`` False, distance beyond every
    radius, index 0).

    Args:
        geometry: pair geometry over the full list, ``[rows, k]``.
        keep: ``[rows, k]`` bool, the slots to keep.
        width: slots per row of the result (static); at most ``k`` is used.
        far: distance of the empty slots (beyond every radius, as in :func:`pair_geometry`).

    Returns:
        ``(sub, order, overflow)``: the geometry ``[rows, width]``; ``order`` ``[rows, width]`` int,
        the full list's slot of each kept slot (for :func:`take_slots`); ``overflow`` ``[]`` bool, a
        row had more than ``width`` slots to keep (the caller reports it as a list overflow, so the
        driver reallocates a longer list, with a proportionally wider sub-list, and re-runs).
    """
    k = keep.shape[1]
    width = max(1, min(int(width), k))
    order = jnp.argsort(~keep, axis=1, stable=True)[:, :width]
    kept = take_slots(keep, order)
    sub = PairGeometry(
        idx=jnp.where(kept, take_slots(geometry.idx, order), 0),
        valid=kept & take_slots(geometry.valid, order),
        displacement=jnp.where(kept[..., None], take_slots(geometry.displacement, order[..., None]), 0.0),
        distance=jnp.where(kept, take_slots(geometry.distance, order), far),
    )
    overflow = jnp.max(jnp.sum(keep, axis=1)) > width
    return sub, order, overflow


def take_slots(values: jax.Array, order: jax.Array) -> jax.Array:
    """``values[i, order[i, s], ...]``: a ``[rows, k, ...]`` pair array on the slots chosen by
    :func:`compact_slots` (``order`` with trailing unit axes for trailing dimensions)."""
    return jnp.take_along_axis(values, order, axis=1)


SLOT_BLOCK = 8
"""Width of the column blocks :func:`slot_sum` adds before it adds the block's columns."""


def _column_reduce(x: jax.Array, combine) -> jax.Array:
    """``[rows, k]`` → ``[rows]`` by ``combine`` (add, minimum): blocks of ``SLOT_BLOCK`` columns combined,
    then the columns of the block and the ``k mod SLOT_BLOCK`` left over (a third of the operations of a
    column-by-column chain, so the step compiles 1.5–3 s faster, at the same speed)."""
    k = x.shape[1]
    if k < 2 * SLOT_BLOCK:
        block, start = x[:, :1], 1
    else:
        block, start = x[:, :SLOT_BLOCK], k - k % SLOT_BLOCK
        for first in range(SLOT_BLOCK, start, SLOT_BLOCK):
            block = combine(block, x[:, first:first + SLOT_BLOCK])
    acc = block[:, 0]
    for column in range(1, block.shape[1]):
        acc = combine(acc, block[:, column])
    for column in range(start, k):
        acc = combine(acc, x[:, column])
    return acc


def _column_sum(x: jax.Array) -> jax.Array:
    return _column_reduce(x, jnp.add)


@jax.custom_jvp
def _slot_sum_by_columns(x: jax.Array) -> jax.Array:
    return _column_sum(x)


@_slot_sum_by_columns.defjvp
def _slot_sum_by_columns_jvp(primals, tangents):
    (x,), (x_dot,) = primals, tangents
    # The tangent as a product with ones: its transpose (reverse mode) is a broadcast, where the
    # transpose of the column-by-column sum would add k padded copies of [rows, k] (3.5x slower).
    return _column_sum(x), x_dot @ jnp.ones((x_dot.shape[1],), x_dot.dtype)


def slot_sum(x: jax.Array, *, read_by_neighbours: bool = False) -> jax.Array:
    """``Σ_k x[i, k]`` over the neighbour slots of a ``[rows, k]`` array → ``[rows]``.

    On the CPU the slots are added column by column (:func:`_column_sum`), which XLA fuses into
    one loop over the rows; ``jnp.sum(x, axis=1)`` is handed to a library reduction after ``x`` is
    materialised, and costs several times more on short rows (59 slots, 2,408 rows: 75 against 240 µs for the
    pressure operator's product with a vector in a loop; the 3,032-particle dam-break step fell
    from 9.1 to 7.8 ms). Other backends use ``jnp.sum``. The sum is exact up to the order of the
    additions.

    ``read_by_neighbours=True`` where the neighbours gather the sum before anything is written to
    memory (inside one sweep of an iterative pair solve): the column additions are cheap elementwise
    operations, so XLA:CPU fuses them into the consumer's gather and recomputes a neighbour's whole
    row sum for every slot that reads it. ``jnp.sum``, a library reduction, is written out once
    (the pairwise friction step at 3,032 particles, 10 steps from rest: 78 ms by columns, 34 ms this
    way).
    """
    if x.shape[1] == 0:
        return jnp.zeros(x.shape[:1], x.dtype)
    if read_by_neighbours or jax.default_backend() != "cpu":
        return jnp.sum(x, axis=1)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        return _column_sum(x)
    return _slot_sum_by_columns(x)


def slot_min(x: jax.Array, *, read_by_neighbours: bool = False) -> jax.Array:
    """``min_k x[i, k]`` over the neighbour slots of a ``[rows, k]`` array → ``[rows]`` (see :func:`slot_sum`,
    also for ``read_by_neighbours``)."""
    if read_by_neighbours or jax.default_backend() != "cpu" or x.shape[1] == 0:
        return jnp.min(x, axis=1)
    return _column_reduce(x, jnp.minimum)


def weighted_neighbor_sum(vectors: jax.Array, geometry: PairGeometry, w: jax.Array) -> jax.Array:
    """``Σ_j w_ij v_j`` for ``[n, dim]`` vectors → ``[rows, dim]``.

    One component at a time on ``[rows, k]`` arrays: XLA:CPU vectorises these far better than a
    ``[rows, k, dim]`` gather with a trailing dimension of 2 or 3.
    """
    return jnp.stack([slot_sum(w * gather(vectors[:, d], geometry)) for d in range(vectors.shape[-1])], axis=-1)


def brute_force_pairs(position, cutoff):
    """Set of ``(i, j)`` with ``0 < |r_i - r_j| < cutoff`` by all-pairs search (host numpy; tests)."""
    import numpy as np

    p = np.asarray(position)
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
    i, j = np.nonzero((d < cutoff) & ~np.eye(len(p), dtype=bool))
    return set(zip(i.tolist(), j.tolist()))
