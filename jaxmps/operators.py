"""MPS particle operators (Koshizuka & Oka 1996, eqs. 2–6).

Every operator is a pure function of a :class:`~jaxmps.neighbors.PairGeometry`,
pair weights ``w`` of shape ``[rows, k]`` (already masked to the neighbours that
take part) and per-particle values of shape ``[n, ...]``; results have ``rows``
entries (the particles that own an equation, see ``PairGeometry``). ``n0`` and
``λ`` come from the spec's lattice constants.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .kernels import weight
from .neighbors import PairGeometry, gather, own, slot_min, slot_sum


def pair_weights(geometry: PairGeometry, radius: float, neighbor_mask=None) -> jax.Array:
    """``[n, k]`` MPS weights at ``radius`` (m), optionally masked per pair."""
    w = weight(geometry.distance, radius)
    if neighbor_mask is not None:
        w = jnp.where(neighbor_mask, w, 0.0)
    return w


def number_density(w: jax.Array) -> jax.Array:
    """``n_i = Σ_j w_ij`` → ``[n]``."""
    return slot_sum(w)


def neighbor_count(w: jax.Array) -> jax.Array:
    """Number of neighbours with non-zero weight → ``[n]`` int."""
    return slot_sum((w > 0).astype(jnp.int32))


def laplacian(values: jax.Array, geometry: PairGeometry, w: jax.Array, n0: float, lam: float) -> jax.Array:
    """``<∇²φ>_i = 2d/(λ n0) Σ_j (φ_j - φ_i) w_ij``.

    Args:
        values: ``[n]`` or ``[n, c]``.
        geometry: pair geometry.
        w: ``[n, k]`` Laplacian weights.
        n0, lam: lattice number density and λ (m²) of the Laplacian radius.
    """
    dim = geometry.displacement.shape[-1]
    scale = 2.0 * dim / (lam * n0)
    if values.ndim == 1:
        return scale * slot_sum((gather(values, geometry) - own(values, geometry)[:, None]) * w)
    # one component at a time on [n, k] arrays (faster on the CPU than a trailing dimension of 2-3)
    return jnp.stack([laplacian(values[:, c], geometry, w, n0, lam) for c in range(values.shape[-1])], axis=-1)


def _inverse_square(geometry: PairGeometry, w: jax.Array) -> jax.Array:
    """``w_ij / |r_ij|²`` with zero in empty slots."""
    return jnp.where(w > 0, w / (geometry.distance**2), 0.0)


def displacement_sum(geometry: PairGeometry, coef: jax.Array) -> jax.Array:
    """``Σ_j c_ij (r_j - r_i)`` → ``[rows, dim]``, one coordinate at a time (faster on the CPU than a
    trailing dimension of 2-3). ``coef`` is ``[rows, k]``, zero in empty slots."""
    dim = geometry.displacement.shape[-1]
    return jnp.stack([slot_sum(coef * geometry.displacement[..., d]) for d in range(dim)], axis=-1)


def gradient(values: jax.Array, geometry: PairGeometry, w: jax.Array, n0: float, reference=None) -> jax.Array:
    """``<∇φ>_i = d/n0 Σ_j (φ_j - φ̂_i) r_ij w_ij / |r_ij|²`` → ``[n, dim]``.

    Args:
        values: ``[n]``.
        geometry: pair geometry.
        w: ``[n, k]`` gradient weights.
        n0: lattice number density of the gradient radius.
        reference: ``[n]`` the subtracted value φ̂_i; default φ_i. The pressure
            gradient passes the neighbourhood minimum (:func:`neighborhood_min`),
            which keeps the force between particles repulsive.
    """
    dim = geometry.displacement.shape[-1]
    ref = own(values, geometry) if reference is None else reference
    diff = gather(values, geometry) - ref[:, None]
    return (dim / n0) * displacement_sum(geometry, diff * _inverse_square(geometry, w))


def gradient_correction_matrix(geometry: PairGeometry, w: jax.Array, n0: float, min_det: float = 0.2) -> jax.Array:
    """Corrective matrix ``C_i = (d/n0 Σ_j w_ij r_ij ⊗ r_ij / |r_ij|²)^-1`` → ``[n, dim, dim]``.

    Khayyer & Gotoh (2011, J. Comput. Phys. 230, "Enhancement of stability and accuracy of the
    moving particle semi-implicit method"): the MPS gradient multiplied by ``C_i`` is exact for
    linear fields on any neighbourhood, in particular on the truncated support of free-surface
    particles, where the uncorrected gradient under-predicts the hydrostatic ∇P by up to half.
    On a full lattice ``C_i = I``. Where the moment matrix is near-singular (an isolated particle
    or a pair; ``det < min_det`` with the lattice value 1), the identity is used.
    """
    dim = geometry.displacement.shape[-1]
    coef = (dim / n0) * _inverse_square(geometry, w)
    x = [geometry.displacement[..., d] for d in range(dim)]
    # the symmetric moment matrix entry by entry, then its inverse in closed form (adjugate over
    # determinant): batched LAPACK calls on [n, 2, 2] cost twice as much on the CPU
    m = {(a, b): slot_sum(coef * x[a] * x[b]) for a in range(dim) for b in range(a, dim)}
    entry = lambda a, b: m[(min(a, b), max(a, b))]  # noqa: E731
    if dim == 2:
        det = entry(0, 0) * entry(1, 1) - entry(0, 1) ** 2
        adjugate = [[entry(1, 1), -entry(0, 1)], [-entry(0, 1), entry(0, 0)]]
    else:
        cofactor = lambda a, b: (entry((a + 1) % 3, (b + 1) % 3) * entry((a + 2) % 3, (b + 2) % 3)  # noqa: E731
                                 - entry((a + 1) % 3, (b + 2) % 3) * entry((a + 2) % 3, (b + 1) % 3))
        det = sum(entry(0, b) * cofactor(0, b) for b in range(3))
        adjugate = [[cofactor(b, a) for b in range(3)] for a in range(3)]
    ok = det > min_det
    inv_det = 1.0 / jnp.where(ok, det, 1.0)
    rows_out = [jnp.stack([jnp.where(ok, adjugate[a][b] * inv_det, float(a == b)) for b in range(dim)], axis=-1)
                for a in range(dim)]
    return jnp.stack(rows_out, axis=-2)


def symmetric_gradient(values, geometry: PairGeometry, w, n0: float, reference) -> jax.Array:
    """Momentum-conserving gradient (Khayyer & Gotoh 2008, CMPS) → ``[n, dim]``.

    ``<∇φ>_i = d/n0 Σ_j ((φ_i + φ_j) - (φ̂_i + φ̂_j)) r_ij w_ij / |r_ij|²``: pair forces
    are equal and opposite.
    """
    dim = geometry.displacement.shape[-1]
    total = (own(values, geometry)[:, None] + gather(values, geometry) - own(reference, geometry)[:, None]
             - gather(reference, geometry))
    coef = total * _inverse_square(geometry, w)
    return (dim / n0) * jnp.stack([slot_sum(coef * geometry.displacement[..., d]) for d in range(dim)], axis=-1)


def divergence(vectors: jax.Array, geometry: PairGeometry, w: jax.Array, n0: float) -> jax.Array:
    """``<∇·u>_i = d/n0 Σ_j (u_j - u_i)·r_ij w_ij / |r_ij|²`` → ``[n]``."""
    dim = geometry.displacement.shape[-1]
    rows = geometry.idx.shape[0]
    proj = sum((gather(vectors[:, d], geometry) - vectors[:rows, d, None]) * geometry.displacement[..., d]
               for d in range(dim))
    return (dim / n0) * slot_sum(proj * _inverse_square(geometry, w))


def neighborhood_min(values: jax.Array, geometry: PairGeometry, w: jax.Array, *,
                     read_by_neighbours: bool = False) -> jax.Array:
    """``φ̂_i = min(φ_i, min_{j: w_ij>0} φ_j)`` → ``[n]`` (``read_by_neighbours``: see
    :func:`jaxmps.neighbors.slot_sum`; the symmetric gradient gathers the neighbours' minima)."""
    neighbor_values = jnp.where(w > 0, gather(values, geometry), jnp.inf)
    return jnp.minimum(own(values, geometry), slot_min(neighbor_values, read_by_neighbours=read_by_neighbours))
