"""Aggregation multigrid preconditioner for the matrix-free pressure equation.

The Jacobi-preconditioned CG of the pressure equation needs iterations that grow
like the number of particles across the domain (the condition number of a
Laplacian grows like ``(L / l0)²``). This module builds, once per step, a
hierarchy of coarse operators by *geometric aggregation*: the unknowns are
grouped by the cell of a regular grid over the (static) domain box that their
predicted position falls in, and the coarse operator is the Galerkin product
``A_c = Pᵀ A P`` with the piecewise-constant prolongation ``P`` (unsmoothed
aggregation; Vaněk, Mandel & Brezina 1996 use the smoothed form). Because the
aggregates are grid cells, every coarse operator is a *stencil* on a regular
grid, ``[(2R+1)^d, *grid]``, applied by shifted array slices instead of
gathers, and coarsened again by pairing cells (``2^d`` children per parent).
The coarsest grid (at most ``COARSEST_CELLS`` cells) is solved exactly with a
dense inverse.

The preconditioner is additive, ``M⁻¹ = ω D⁻¹ + P V Pᵀ``: Jacobi on the
particles plus the coarse correction, where ``V`` is one symmetric V-cycle over
the grids (damped-Jacobi smoothing, the same number of sweeps before and after
each coarser correction). ``M⁻¹`` is symmetric positive definite and can
precondition CG. Nothing is assembled at the particle level: the first grid is
built from the same ``[rows, k]`` couplings as the pressure operator.

Shapes: ``rows`` pressure rows, ``k`` neighbour slots, ``d`` dimensions; level
``l ≥ 1`` lives on a grid ``shape_l`` with ``prod(shape_l)`` cells.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np

from .neighbors import slot_sum

COARSEST_CELLS = 64
"""Grids with at most this many cells are solved with a dense inverse."""


@dataclasses.dataclass(frozen=True)
class GridHierarchy:
    """Static description of the grids (what changes the traced graph).

    Attributes:
        origin: lower corner of the first grid (m), the domain box's.
        cell: cell size of the first grid (m).
        shapes: grid shape of each coarse level, finest first.
        reaches: stencil reach ``R`` of each level (offsets in ``[-R, R]^d``).
    """

    origin: tuple[float, ...]
    cell: float
    shapes: tuple[tuple[int, ...], ...]
    reaches: tuple[int, ...]


def grid_hierarchy(domain_lo, domain_hi, l0: float, coupling_radius: float,
                   aggregate: float = 4.0) -> GridHierarchy:
    """Plans the grids for a domain box.

    Args:
        domain_lo, domain_hi: the domain box (m), static.
        l0: particle spacing (m).
        coupling_radius: largest distance of a nonzero coupling of the fine operator (m).
        aggregate: first-level cell size over ``l0`` (4: about ``4^d`` particles per aggregate).
    """
    cell = aggregate * l0
    shape = tuple(max(1, math.ceil((hi - lo) / cell)) for lo, hi in zip(domain_lo, domain_hi))
    reach = math.ceil(coupling_radius / cell)
    shapes, reaches = [shape], [reach]
    while math.prod(shapes[-1]) > COARSEST_CELLS:
        shapes.append(tuple(math.ceil(s / 2) for s in shapes[-1]))
        r = reaches[-1]
        reaches.append(max((1 + r) // 2, -((-r) // 2)))
    return GridHierarchy(origin=tuple(float(x) for x in domain_lo), cell=float(cell), shapes=tuple(shapes),
                         reaches=tuple(reaches))


def _offsets(dim: int, reach: int) -> list[tuple[int, ...]]:
    return list(itertools.product(range(-reach, reach + 1), repeat=dim))


def _flat_cell(coord, shape: tuple[int, ...]):
    """``[..., d]`` grid coordinates (jax or numpy) → row-major flat index."""
    flat = 0
    for axis, size in enumerate(shape):
        flat = flat * size + coord[..., axis]
    return flat


def _flat_offset(offset, reach: int):
    """``[..., d]`` offsets in ``[-R, R]`` → flat stencil index (the order of :func:`_offsets`)."""
    return _flat_cell(offset + reach, (2 * reach + 1,) * offset.shape[-1])


def stencil_apply(stencil: jax.Array, v: jax.Array, reach: int) -> jax.Array:
    """``(A v)[c] = Σ_o A[o, c] v[c + o]`` → grid shaped like ``v``."""
    padded = jnp.pad(v, reach)
    out = jnp.zeros_like(v)
    for s, offset in enumerate(_offsets(v.ndim, reach)):
        index = tuple(slice(reach + o, reach + o + n) for o, n in zip(offset, v.shape))
        out = out + stencil[s] * padded[index]
    return out


def _pad_even(x: jax.Array, axes_from: int) -> jax.Array:
    pad = [(0, 0)] * axes_from + [(0, n % 2) for n in x.shape[axes_from:]]
    return jnp.pad(x, pad)


def coarsen_stencil(stencil: jax.Array, reach: int, coarse_reach: int) -> jax.Array:
    """Galerkin product of a stencil operator with cell pairing → ``[(2R'+1)^d, *ceil(grid/2)]``.

    Fine cell ``i = 2I + s`` (``s ∈ {0,1}^d``) coupled to ``j = i + o`` lies in parent
    ``J = I + ⌊(s + o)/2⌋``, so ``A_c[O, I] = Σ_s Σ_{o: ⌊(s+o)/2⌋ = O} A[o, 2I + s]``.
    """
    dim = stencil.ndim - 1
    fine = _pad_even(stencil, 1)
    coarse_shape = tuple(n // 2 for n in fine.shape[1:])
    coarse = [jnp.zeros(coarse_shape, stencil.dtype) for _ in range((2 * coarse_reach + 1) ** dim)]
    for o_index, offset in enumerate(_offsets(dim, reach)):
        for sub in itertools.product((0, 1), repeat=dim):
            flat = int(_flat_offset(np.asarray([(s + o) // 2 for s, o in zip(sub, offset)]), coarse_reach))
            coarse[flat] = coarse[flat] + fine[(o_index,) + tuple(slice(s, None, 2) for s in sub)]
    return jnp.stack(coarse)


def restrict_grid(v: jax.Array) -> jax.Array:
    """Sum over the ``2^d`` children of each parent cell (``Pᵀ``)."""
    fine = _pad_even(v, 0)
    out = 0
    for sub in itertools.product((0, 1), repeat=v.ndim):
        out = out + fine[tuple(slice(s, None, 2) for s in sub)]
    return out


def prolong_grid(v: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """Copies each parent value to its children (``P``), cropped to ``shape``."""
    for axis in range(v.ndim):
        v = jnp.repeat(v, 2, axis=axis)
    return v[tuple(slice(0, n) for n in shape)]


def _dense(stencil: jax.Array, reach: int) -> jax.Array:
    """The stencil operator as a dense ``[cells, cells]`` matrix (coarsest level only)."""
    shape = stencil.shape[1:]
    cells = math.prod(shape)
    coords = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1).reshape(cells, -1)
    rows, cols, slots = [], [], []
    for s, offset in enumerate(_offsets(len(shape), reach)):
        target = coords + np.asarray(offset)
        inside = np.all((target >= 0) & (target < np.asarray(shape)), axis=1)
        rows.append(np.nonzero(inside)[0])
        cols.append(np.ravel_multi_index(tuple(target[inside].T), shape))
        slots.append(np.full(int(inside.sum()), s))
    rows, cols, slots = (np.concatenate(a) for a in (rows, cols, slots))
    flat = stencil.reshape(stencil.shape[0], cells)
    return jnp.zeros((cells, cells), stencil.dtype).at[rows, cols].add(flat[slots, rows])


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Multigrid:
    """The per-step hierarchy (traced data; shapes fixed by :class:`GridHierarchy`).

    Attributes:
        cell: ``[rows]`` int, first-level cell (flat index) of each row.
        unknown: ``[rows]`` bool, rows that take part (others are fixed at zero).
        stencils: per coarse level but the coarsest, ``[(2R+1)^d, *shape]`` operator.
        inv_center: per coarse level but the coarsest, ``[*shape]`` inverse diagonal (1 in empty cells).
        coarsest_inverse: ``[cells, cells]`` inverse of the coarsest operator.
    """

    cell: jax.Array
    unknown: jax.Array
    stencils: tuple
    inv_center: tuple
    coarsest_inverse: jax.Array


def build(hierarchy: GridHierarchy, idx: jax.Array, off: jax.Array, diagonal: jax.Array, unknown: jax.Array,
          position: jax.Array) -> Multigrid:
    """Aggregates the fine operator ``A v = diagonal v - Σ_k off v[idx]`` onto the grids.

    Args:
        hierarchy: the static grids.
        idx, off, diagonal: the fine operator (``[rows, k]``, ``[rows, k]``, ``[rows]``); ``off`` is
            zero unless both ends are unknowns.
        unknown: ``[rows]`` bool.
        position: ``[rows, d]`` positions the operator was built at (m).
    """
    shape, reach = hierarchy.shapes[0], hierarchy.reaches[0]
    dim = len(shape)
    origin = jnp.asarray(hierarchy.origin, position.dtype)
    coord = jnp.floor((position - origin) / hierarchy.cell).astype(jnp.int32)
    coord = jnp.clip(coord, 0, jnp.asarray(shape) - 1)
    cell = _flat_cell(coord, shape)
    offset = jnp.clip(coord[idx] - coord[:, None, :], -reach, reach)
    stencil_size = (2 * reach + 1) ** dim
    cells = math.prod(shape)
    center = stencil_size // 2
    # Each row's couplings summed per stencil offset (masked sums over the slots), then the rows
    # summed per cell: a scatter of [rows, S] instead of one of every slot (5x faster in the step).
    # Only the offsets up to the centre are summed: A is symmetric, so A_c[o, c] = A_c[-o, c + o], and
    # the offsets past the centre are the mirrored ones shifted (offset s and stencil_size - 1 - s are
    # negatives of each other). Half the masked sums, and a coarse operator symmetric to the last bit.
    flat_offset = _flat_offset(offset, reach)
    per_row = jnp.stack([slot_sum(jnp.where(flat_offset == s, -off, 0.0)) for s in range(center + 1)], axis=1)
    per_row = per_row.at[:, center].add(jnp.where(unknown, diagonal, 0.0))
    half = jax.ops.segment_sum(per_row, cell, num_segments=cells).T.reshape((center + 1,) + shape)
    padded = jnp.pad(half, ((0, 0),) + ((reach, reach),) * dim)
    mirrored = []
    for s, shift in enumerate(_offsets(dim, reach)):
        if s > center:  # A_c[shift][c] = A_c[-shift][c + shift], zero beyond the grid
            window = tuple(slice(reach + o, reach + o + n) for o, n in zip(shift, shape))
            mirrored.append(padded[(stencil_size - 1 - s,) + window])
    stencil = jnp.concatenate([half, jnp.stack(mirrored)]) if mirrored else half
    stencils, inv_center = [], []
    for level in range(1, len(hierarchy.shapes)):
        stencils.append(stencil)
        c = stencil[center]
        inv_center.append(jnp.where(c > 0, 1.0 / jnp.where(c > 0, c, 1.0), 0.0))
        stencil = coarsen_stencil(stencil, hierarchy.reaches[level - 1], hierarchy.reaches[level])
        stencil = stencil[(slice(None),) + tuple(slice(0, n) for n in hierarchy.shapes[level])]
        center = stencil.shape[0] // 2
    dense = _dense(stencil, hierarchy.reaches[-1])
    empty = jnp.diagonal(dense) <= 0
    dense = dense + jnp.diag(jnp.where(empty, 1.0, 0.0).astype(dense.dtype))
    return Multigrid(cell=cell, unknown=unknown, stencils=tuple(stencils), inv_center=tuple(inv_center),
                     coarsest_inverse=jnp.linalg.inv(dense))


def make_preconditioner(hierarchy: GridHierarchy, fine_inv_diag: jax.Array, mg: Multigrid,
                        coarse_sweeps: int = 2, omega: float = 0.7):
    """``r ↦ M⁻¹ r`` with ``M⁻¹ = ω D⁻¹ + P V Pᵀ`` (additive two-level; Jacobi on the particles).

    ``V`` is one symmetric V-cycle over the grids (``coarse_sweeps`` damped-Jacobi sweeps before
    and after each coarse correction, the coarsest grid solved exactly), so ``M⁻¹`` is symmetric
    positive definite. The additive form costs no particle-level matrix product: measured in the
    dam break, it needs more CG iterations than the multiplicative cycle with a Jacobi sweep on the
    particles (27 against 18 at 20k particles) but each is cheaper, and the step is as fast or
    faster. The hierarchy is held constant under differentiation (``stop_gradient``): the
    preconditioner changes how fast CG converges, not what it converges to.
    """
    mg = jax.tree_util.tree_map(jax.lax.stop_gradient, mg)
    fine_inv_diag = jax.lax.stop_gradient(fine_inv_diag)
    cells0 = math.prod(hierarchy.shapes[0])

    def smooth(x, r, matvec, inv_diag):
        # A loop, not unrolled sweeps: XLA:CPU fuses unrolled sweeps and the slices of their stencils
        # into one another and recomputes every earlier sweep at each of a cell's neighbours (and
        # strips optimization barriers before fusion); a loop boundary makes each sweep a grid in
        # memory. Same arithmetic, same result: 15.7 -> 12.5 ms per dam-break step at 3,032 particles.
        return jax.lax.fori_loop(0, coarse_sweeps, lambda _, x: x + omega * inv_diag * (r - matvec(x)), x)

    def grid_cycle(level, r):
        if level == len(hierarchy.shapes) - 1:
            return (mg.coarsest_inverse @ r.reshape(-1)).reshape(r.shape)
        stencil, inv_c, reach = mg.stencils[level], mg.inv_center[level], hierarchy.reaches[level]
        matvec = lambda v: stencil_apply(stencil, v, reach)
        x = smooth(jnp.zeros_like(r), r, matvec, inv_c)  # the first sweep from zero is omega D^-1 r
        coarse = grid_cycle(level + 1, restrict_grid(r - matvec(x)))
        return smooth(x + prolong_grid(coarse, r.shape), r, matvec, inv_c)

    def apply(r):
        r = jnp.where(mg.unknown, r, 0.0)
        coarse = jax.ops.segment_sum(r, mg.cell, num_segments=cells0).reshape(hierarchy.shapes[0])
        correction = grid_cycle(0, coarse).reshape(-1)[mg.cell]
        return jnp.where(mg.unknown, omega * fine_inv_diag * r + correction, 0.0)

    return apply
