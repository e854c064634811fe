"""Pressure Poisson equation: free surface, source terms, matrix-free operator, CG.

The semi-implicit MPS pressure equation (Koshizuka & Oka 1996, eq. 12), written
in symmetric positive-definite form for the particles not on the free surface:

    A P = b,   A P_i = 2d/(λ n0) Σ_j (P_i - P_j) w_ij + ρ α / dt² P_i

with Dirichlet ``P = 0`` on free-surface particles and the artificial
compressibility ``α`` on the diagonal. ``A`` is never assembled: it is applied
from the neighbour weights (``[n, k]``) alone. The solve is Jacobi-
preconditioned conjugate gradients, warm-started from the previous pressure,
and differentiated implicitly: the tangent of ``x = A⁻¹ b`` is the solution of
``A ẋ = ḃ - Ȧ x``, a second linear solve (``lax.custom_linear_solve``), so
reverse mode transposes it into one more solve rather than unrolling the loop.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import multigrid as multigrid_lib
from .neighbors import PairGeometry, slot_sum
from .spec import SolverSpec


def free_surface(n_star: jax.Array, count: jax.Array, spec: SolverSpec) -> jax.Array:
    """``[n]`` bool free-surface flag.

    A particle is a candidate when ``n* < β n0`` (Koshizuka & Oka 1996). Near a
    compressed or disordered interior a particle's number density can dip below
    the threshold although it is surrounded on all sides; the second test keeps a
    candidate on the surface only when it also lacks neighbours (fewer than
    ``surface_count_ratio`` of the lattice count within ``re_density``; Tanaka &
    Masunaga 2010 use the same count criterion).
    """
    candidate = n_star < spec.surface_beta * spec.n0_density
    if spec.surface_count_ratio > 0:
        candidate = candidate & (count < spec.surface_count_ratio * spec.count0_density)
    return candidate


def source_term(spec: SolverSpec, rho, dt, number_density, divergence_u=None):
    """Right-hand side ``b`` of ``A P = b`` (``[n]``; SPD sign convention).

    * ``original``: ``b = c ρ/dt² (n* - n0)/n0`` with ``n*`` at the predicted
      positions (Koshizuka & Oka 1996) and the relaxation coefficient
      ``c = spec.source_relaxation`` (0.2, as in published MPS codes; 1 is the
      literal 1996 form).
    * ``mixed``: ``b = -ρ/dt ∇·u* + γ ρ/dt² (n^k - n0)/n0`` (Tanaka & Masunaga
      2010; Lee et al. 2011), or ``ρ/τ² (n^k - n0)/n0`` for the density term where
      ``spec.source_time_model`` gives a relaxation time τ (γ = (dt/τ)²), with ``n^k``
      at the start of the step: ``n*`` already
      contains ``-dt n0 ∇·u*``, and using it would weight the divergence by
      ``1 + γ`` (an over-relaxed projection that feeds energy into still water).
      The divergence term enforces a divergence-free velocity; the γ-weighted
      density term slowly corrects accumulated density error without the
      pressure noise of the original source.
    """
    n0 = spec.n0_density
    density_error = (number_density - n0) / n0
    if spec.pressure_source == "original":
        return spec.source_relaxation * rho / dt**2 * density_error
    if spec.pressure_source == "mixed":
        tau = spec.source_time_model
        if tau is None:  # per step
            return -rho / dt * divergence_u + spec.source_gamma * rho / dt**2 * density_error
        return -rho / dt * divergence_u + rho / tau**2 * density_error
    raise ValueError(f"unknown pressure_source {spec.pressure_source!r}")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PressureSystem:
    """The matrix-free pressure operator ``A v = diagonal * v - Σ_k off[i, k] v[idx[i, k]]``.

    Attributes:
        idx: ``[n, k]`` neighbour indices.
        off: ``[n, k]`` off-diagonal couplings (zero unless both ends are unknowns).
        diagonal: ``[n]`` diagonal (1 on rows whose pressure is fixed at 0).
        multigrid: the aggregation hierarchy of this operator
            (:class:`jaxmps.multigrid.Multigrid`) when CG is multigrid-preconditioned, else None.
    """

    idx: jax.Array
    off: jax.Array
    diagonal: jax.Array
    multigrid: multigrid_lib.Multigrid | None = None

    def apply(self, v: jax.Array) -> jax.Array:
        """``A v`` → ``[n]``."""
        # idx holds only valid particle indices (empty slots point at 0 with zero coupling).
        return self.diagonal * v - slot_sum(self.off * v.at[self.idx].get(mode="promise_in_bounds"))


def build_system(spec: SolverSpec, geometry: PairGeometry, w_laplacian, unknown, rho, dt,
                 missing_weight=None, position=None) -> PressureSystem:
    """Assembles the operator's coefficients (not a matrix).

    Args:
        spec: static spec (n0, λ, compressibility).
        geometry: pair geometry at the predicted positions.
        w_laplacian: ``[rows, k]`` Laplacian weights over the neighbours that carry pressure.
        unknown: ``[rows]`` bool, rows whose pressure is solved for.
        rho, dt: density and time step (traced).
        missing_weight: optional ``[n]`` Laplacian weight missing from a particle's
            neighbourhood (``β n0 - Σ_j w_ij``, ≥ 0), counted as virtual neighbours at zero
            pressure (``free_surface="virtual"``): it adds to the diagonal only.
        position: ``[rows, dim]`` positions the weights were computed at; needed (and only
            used) by the multigrid preconditioner to aggregate the rows by cell.
    """
    coef = 2.0 * spec.dim / (spec.lambda_laplacian * spec.n0_laplacian)
    rows = geometry.idx.shape[0]
    # Only rows can be unknowns: couplings to other particles (trailing dummies) vanish, and their
    # slots are pointed at row 0 so the solve works on vectors of length `rows`.
    in_rows = geometry.idx < rows
    idx = jnp.where(in_rows, geometry.idx, 0)
    unknown_j = in_rows & unknown.at[idx].get(mode="promise_in_bounds")
    off = jnp.where(unknown[:, None] & unknown_j, coef * w_laplacian, 0.0)
    diag = coef * slot_sum(w_laplacian) + rho * spec.compressibility / dt**2
    if missing_weight is not None:
        diag = diag + coef * missing_weight
    diag = jnp.where(unknown, diag, 1.0)
    multigrid = None
    if uses_multigrid(spec, rows):
        if position is None:
            raise ValueError(f"build_system: the multigrid preconditioner (cg_preconditioner="
                             f"{spec.cg_preconditioner!r}, {rows} rows) aggregates rows by position; pass "
                             "position=[rows, dim] (the positions the weights were computed at), or use "
                             "cg_preconditioner='jacobi'")
        with jax.named_scope("multigrid_setup"):
            multigrid = multigrid_lib.build(pressure_hierarchy(spec), idx, off, diag, unknown, position)
    return PressureSystem(idx=idx, off=off, diagonal=diag, multigrid=multigrid)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ProjectionSystem:
    """The exact projection's operator ``A p = Gᵀ G p + α ρ/dt² p`` on the unknown rows
    (``SolverSpec.projection="exact"``), applied in two passes over the list, never assembled.

    ``G p_i = Σ_j (p_i + p_j) e_ij`` on the moving rows (zero elsewhere) with
    ``e_ij = d/n0 r_ij w_ij/|r_ij|²`` (the momentum-conserving sum form), and
    ``D v_i = Σ_j (v_j - v_i)·e_ij`` (:func:`jaxmps.operators.divergence` on the same weights)
    its negative adjoint on a symmetric list, ``D = -Gᵀ``; so ``A = -D G + α ρ/dt²``, symmetric
    positive definite on the unknowns.

    Attributes:
        idx: ``[rows, k]`` neighbour indices, empty slots and trailing dummies pointed at row 0.
        in_rows: ``[rows, k]`` bool, the slot holds a row (dummies carry no pressure and no velocity).
        coef: ``[rows, k]`` ``d/n0 w_ij/|r_ij|²`` (zero in empty slots, dummies included).
        displacement: ``[rows, k, dim]`` ``r_j - r_i``.
        moving: ``[rows]`` bool, rows the gradient moves (fluid and solid).
        unknown: ``[rows]`` bool, rows whose pressure is solved for.
        shift: ``[]`` the compressibility term ``α ρ/dt²``.
        diagonal: ``[rows]`` the Jacobi diagonal (1 on rows whose pressure is fixed at 0).
        multigrid: always None: CG is Jacobi-preconditioned (:func:`preconditioner`).
    """

    idx: jax.Array
    in_rows: jax.Array
    coef: jax.Array
    displacement: jax.Array
    moving: jax.Array
    unknown: jax.Array
    shift: jax.Array
    diagonal: jax.Array
    multigrid: None = None

    def gather_rows(self, values: jax.Array) -> jax.Array:
        """``values[j]`` of ``[rows, ...]`` values for every slot, 0 where the slot holds no row."""
        picked = values.at[self.idx].get(mode="promise_in_bounds")
        mask = self.in_rows.reshape(self.in_rows.shape + (1,) * (values.ndim - 1))
        return jnp.where(mask, picked, 0.0)

    def gradient(self, p: jax.Array) -> jax.Array:
        """``G p`` → ``[rows, dim]`` (zero on rows that do not move)."""
        p_j = self.gather_rows(p)
        dim = self.displacement.shape[-1]
        total = (p[:, None] + p_j) * self.coef
        g = jnp.stack([slot_sum(total * self.displacement[..., d]) for d in range(dim)], axis=-1)
        return jnp.where(self.moving[:, None], g, 0.0)

    def divergence(self, v: jax.Array) -> jax.Array:
        """``D v`` of ``[rows, dim]`` velocities (dummies at rest) → ``[rows]``."""
        v_j = self.gather_rows(v)
        dim = self.displacement.shape[-1]
        return slot_sum(self.coef * sum((v_j[..., d] - v[:, d, None]) * self.displacement[..., d]
                                        for d in range(dim)))

    def apply(self, v: jax.Array) -> jax.Array:
        """``A v`` → ``[rows]`` (the identity on rows whose pressure is fixed)."""
        p = jnp.where(self.unknown, v, 0.0)
        laplace = -self.divergence(self.gradient(p))
        return jnp.where(self.unknown, laplace + self.shift * p, v)


def build_projection_system(spec: SolverSpec, geometry: PairGeometry, w_gradient, moving, unknown, rho,
                            dt) -> ProjectionSystem:
    """The exact projection's operator from the gradient weights ``[rows, k]`` over every neighbour.

    Args:
        spec: static spec (n0 of the gradient radius, compressibility).
        geometry: pair geometry at the predicted positions.
        w_gradient: ``[rows, k]`` gradient weights, dummies included (their pressure is zero, but
            ``p_i`` pushes a particle away from them).
        moving: ``[rows]`` bool, rows the projection moves.
        unknown: ``[rows]`` bool, rows whose pressure is solved for.
        rho, dt: density and time step (traced).
    """
    rows = geometry.idx.shape[0]
    in_rows = geometry.idx < rows
    idx = jnp.where(in_rows, geometry.idx, 0)
    coef = (spec.dim / spec.n0_gradient) * jnp.where(w_gradient > 0, w_gradient / geometry.distance**2, 0.0)
    shift = rho * spec.compressibility / dt**2
    # Jacobi, |column i of G|²: e_sum_i on row i (if it moves) and e_ji = -e_ij on each moving neighbour j
    e_sq = coef**2 * geometry.distance**2
    e_sum_sq = sum(slot_sum(coef * geometry.displacement[..., d]) ** 2 for d in range(spec.dim))
    moving_j = in_rows & moving.at[idx].get(mode="promise_in_bounds")
    diagonal = jnp.where(moving, e_sum_sq, 0.0) + slot_sum(jnp.where(moving_j, e_sq, 0.0)) + shift
    diagonal = jnp.where(unknown, diagonal, 1.0)
    return ProjectionSystem(idx=idx, in_rows=in_rows, coef=coef, displacement=geometry.displacement,
                            moving=moving, unknown=unknown, shift=jnp.asarray(shift), diagonal=diagonal)


MULTIGRID_MIN_ROWS = 2000
"""``cg_preconditioner="auto"`` uses multigrid from this many pressure rows (dam break, 2 CPU
cores: multigrid 2 % slower per step at 1,640 rows, 10 % faster at 2,408, 2.7x at 47k)."""


def uses_multigrid(spec: SolverSpec, rows: int) -> bool:
    """Whether the pressure solve of ``rows`` rows is multigrid-preconditioned (decided while tracing)."""
    if spec.cg_preconditioner == "auto":
        return rows >= MULTIGRID_MIN_ROWS
    return spec.cg_preconditioner == "multigrid"


AGGREGATE = 4.0
"""First-level cell of the multigrid preconditioner over ``l0``: above the Laplacian radius (3.1),
so every coarse operator is a ``3^d`` stencil (at 2 l0 the first one reaches two cells and costs
as much per application as the particle operator)."""


@functools.lru_cache(maxsize=None)
def pressure_hierarchy(spec: SolverSpec) -> multigrid_lib.GridHierarchy:
    """The static aggregation grids of ``spec``'s domain box (cells of ``AGGREGATE l0``)."""
    return multigrid_lib.grid_hierarchy(spec.domain_lo, spec.domain_hi, spec.l0, spec.re_laplacian * spec.l0,
                                        AGGREGATE)


def preconditioner(spec: SolverSpec, system: PressureSystem):
    """``r ↦ M⁻¹ r`` for CG: Jacobi, or Jacobi plus the aggregation-multigrid coarse correction."""
    inv_diag = 1.0 / system.diagonal
    if system.multigrid is None:
        return lambda r: inv_diag * r
    return multigrid_lib.make_preconditioner(pressure_hierarchy(spec), inv_diag, system.multigrid)


def apply(system, v: jax.Array) -> jax.Array:
    """``A v`` → ``[n]`` (a :class:`PressureSystem` or a :class:`ProjectionSystem`: each applies itself)."""
    return system.apply(v)


STALL_FLOOR_EPS = 1000.0
"""CG counts a stall only once its residual is below this many machine epsilons of the size of its terms."""


def _pcg(matvec, b, x0, precondition, atol, max_iter, stall_window=40, term_scale=None):
    """Preconditioned CG (``precondition``: ``r ↦ M⁻¹ r``, SPD) → ``(x, iterations, residual_norm)``.

    Stops at ``|r| <= atol``, after ``max_iter`` iterations, or when the residual
    has stalled: not improved for ``stall_window`` iterations once it is within
    round-off reach, below ``STALL_FLOOR_EPS`` machine epsilons of ``term_scale``
    (the size of the terms whose difference the residual is: ``|b|`` for a cold
    start, ``|b| + 2 |D x0|`` warm-started; float32 stalls near a relative residual
    of 1e-6 of it, and iterating on only lets round-off move the answer about).
    Above that floor a long climb of the residual is CG's normal non-monotone
    behaviour on a poorly conditioned system (a cold start on 80 x 80 particles
    rises for over 40 iterations before it falls), not a stall.
    """
    r0 = b - matvec(x0)
    z0 = precondition(r0)
    rz0 = jnp.vdot(r0, z0)
    norm0 = jnp.linalg.norm(r0)
    term_scale = jnp.linalg.norm(b) if term_scale is None else term_scale
    stall_floor = STALL_FLOOR_EPS * float(jnp.finfo(b.dtype).eps) * term_scale

    def cond(carry):
        x, r, p, rz, k, rnorm, best, k_best = carry
        stalled = (k - k_best >= stall_window) & (best <= stall_floor)
        return (k < max_iter) & (rnorm > atol) & ~stalled

    def body(carry):
        x, r, p, rz, k, rnorm, best, k_best = carry
        ap = matvec(p)
        pap = jnp.vdot(p, ap)
        alpha = jnp.where(pap > 0, rz / jnp.where(pap > 0, pap, 1.0), 0.0)
        x = x + alpha * p
        r = r - alpha * ap
        z = precondition(r)
        rz_new = jnp.vdot(r, z)
        beta = jnp.where(rz > 0, rz_new / jnp.where(rz > 0, rz, 1.0), 0.0)
        p = z + beta * p
        rnorm = jnp.linalg.norm(r)
        improved = rnorm < best
        best = jnp.where(improved, rnorm, best)
        k_best = jnp.where(improved, k + 1, k_best)
        return x, r, p, rz_new, k + 1, rnorm, best, k_best

    init = (x0, r0, z0, rz0, jnp.zeros((), jnp.int32), norm0, norm0, jnp.zeros((), jnp.int32))
    x, _, _, _, k, rnorm, _, _ = jax.lax.while_loop(cond, body, init)
    return x, k, rnorm


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1, 2))
def solve(spec: SolverSpec, tol: float, max_iter: int, system: PressureSystem, b: jax.Array, x0: jax.Array):
    """Solves ``A x = b`` by warm-started preconditioned CG.

    Args:
        spec: static spec (which preconditioner; the multigrid grids).
        tol: relative residual tolerance (``|b - A x| <= tol |b|``).
        max_iter: iteration cap.
        system: the operator.
        b: ``[n]`` right-hand side.
        x0: ``[n]`` initial guess (the previous pressure); it does not affect the
            derivative.

    Returns:
        ``(x, iterations, relative_residual)``.
    """
    atol = tol * jnp.linalg.norm(b)
    # warm-started, the residual is the small difference of b and A x0, whose terms are ~|D x0|
    term_scale = jnp.linalg.norm(b) + 2.0 * jnp.linalg.norm(system.diagonal * x0)
    with jax.named_scope("cg"):
        x, k, rnorm = _pcg(functools.partial(apply, system), b, x0, preconditioner(spec, system), atol, max_iter,
                           term_scale=term_scale)
    bnorm = jnp.linalg.norm(b)
    rel = jnp.where(bnorm > 0, rnorm / jnp.where(bnorm > 0, bnorm, 1.0), 0.0)
    return x, k, rel


@solve.defjvp
def _solve_jvp(spec, tol, max_iter, primals, tangents):
    system, b, x0 = primals
    system_dot, b_dot, _ = tangents
    x, k, rel = solve(spec, tol, max_iter, system, b, x0)
    # A ẋ = ḃ - Ȧ x: the operator's tangent applied to x, by forward mode through A's coefficients
    a_dot_x = jax.jvp(lambda s: apply(s, x), (system,), (system_dot,))[1]
    rhs = b_dot - a_dot_x
    precondition = preconditioner(spec, system)

    tangent_tol = tol if spec.cg_tangent_tol is None else spec.cg_tangent_tol

    def tangent_solve(matvec, r):
        atol = tangent_tol * jnp.linalg.norm(r)
        return _pcg(matvec, r, jnp.zeros_like(r), precondition, atol, max_iter)[0]

    x_dot = jax.lax.custom_linear_solve(functools.partial(apply, system), rhs, tangent_solve, symmetric=True)
    k_dot = np.zeros(np.shape(k), jax.dtypes.float0)
    return (x, k, rel), (x_dot, k_dot, jnp.zeros_like(rel))
