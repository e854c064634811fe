"""Granular friction with the particle stacking weight (the paper's model, SEED-MODEL §4).

Solid particles feel, instead of viscosity, a static-friction acceleration

    a_f,i = μ N_i e_i / m_i,     e_i = a_i / |a_i|,     a_i = 2d/(λ n0) Σ_j (u_j - u_i) w_ij

with walls entering ``a_i`` at zero velocity. The normal force is either the
paper's stacking weight ``N_i = C_w W_i`` — the weight of the solid particles
above ``i`` inside a vertical strip of half-width ``C_x l0`` — or, as an
alternative beyond the paper, the solved pressure acting on a particle face,
``N_i = P_i l0^(d-1)``. Friction is static: the velocity change it causes in
one step is capped at the weighted relative speed it opposes, so it can stop
relative sliding but never reverse it.

Force balance and the angle it predicts. On a lattice the binned strip covers on average ``2 C_x``
columns, so a particle at vertical depth ``h`` below the surface has ``N_i ≈ C_w 2 C_x m g h / l0`` and
the friction budget is ``μ N_i / m ≈ μ C_w 2 C_x g h / l0`` (the ``"pressure"`` option gives
``μ P l0^(d-1)/m ≈ μ g h cosθ / l0``). The surface row carries no stacking weight (and P = 0) and always
slides; the first row below it (``h ≈ l0``) holds on a slope of angle θ when its budget exceeds the
driving ``g sin θ``:

    stacking:  sin θ ≈ 2 μ C_w C_x       (μ = 0.2 → 15.1°, μ = 0.4 → 31.3° at C_w = 0.65, C_x = 1)
    pressure:  tan θ ≈ μ                 (Coulomb, Glover 1995)

so the stacking law gives angles above tan θ = μ whenever ``2 C_w C_x > 1/cos θ``, as the paper found.
Caveat of the explicit formula (measured; the default is :func:`implicit_friction`): the static cap ``|Δu| ≤ |mean relative velocity|`` uses
the velocities at the start of the step, so a particle at rest feels no friction and a fully locked
region relaxes toward its neighbours' mean only once per step. The friction then acts at most like a
viscosity ``ν ≈ λ / (2d dt)`` (λ of the Laplacian radius; ~0.08 m²/s at l0 = 0.01, dt = 0.8 ms), and a
pile under the residual outward push of a non-hydrostatic slope keeps creeping rather than stopping.

Choices made for differentiability (documented in docs/model.md):

* the direction ``e_i`` is ``a_i / sqrt(|a_i|² + ε²)`` with ε a relative speed of
  1e-6 m/s over l0²; at zero relative velocity the friction is zero, not NaN;
* the stacking strip's hard edge is softened to the overlap of the strip with
  column bins of width ``l0``: particles in a bin count with the fraction of the
  bin inside the strip, which is piecewise linear (and so differentiable almost
  everywhere) in ``C_x`` and in the particle's ``x``. On average a strip counts
  ``2 C_x`` columns of particles;
* "above" is a hard comparison of heights: its derivative is zero almost
  everywhere, and a particle never counts itself.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from ..neighbors import PairGeometry, gather, own, slot_sum, weighted_neighbor_sum
from ..operators import _inverse_square, laplacian
from . import note_traced

# Column bins of width l0 whose edges sit on multiples of l0 from the domain corner, so lattice
# columns fall on bin centres: a strip of half-width C_x l0 around a particle then counts its own
# column fully and each neighbouring column with the strip's overlap (1/2 each for C_x = 1), i.e.
# on average 2 C_x columns -- symmetric left/right, between the strict and inclusive readings of
# |x_j - x_i| < C_x l0 on a perfect lattice (1 or 3 columns).
BINS_PER_L0 = 1
MAX_CX = 3.0  # largest strip half-width (l0) the bins are laid out for


def stacking_weight(position, has_mass, mass, g_norm, c_x, l0, domain_lo, domain_hi) -> jax.Array:
    """Weight of the massive particles stacked above each particle → ``[n]`` (N).

    ``W_i = Σ_{j≠i, y_j > y_i, j in strip(i)} m_j |g|``, the vertical axis being the
    last coordinate. In 2D the strip is ``|x_j - x_i| < C_x l0``; in 3D it is the
    square column of equal area to the cylinder of radius ``C_x l0``.

    Cost: one sort of the particles by (column bin, height rank) and
    ``O(n · bins_in_strip)`` binary searches — ``O(n log n)``, never a pair sum.

    Args:
        position: ``[n, dim]``.
        has_mass: ``[n]`` bool, particles whose weight is stacked (the solids).
        mass: particle mass (kg), scalar.
        g_norm: ``|g|`` (m/s²), scalar.
        c_x: strip half-width in units of l0 (traced, ≤ MAX_CX).
        l0: spacing (m), static.
        domain_lo, domain_hi: static domain corners (bins cover the domain).
    """
    note_traced("stacking_weight")
    n, dim = position.shape
    pos = jax.lax.stop_gradient(position)
    height = pos[:, -1]
    horizontal = pos[:, :-1]
    half_width = c_x * l0 * (math.sqrt(math.pi) / 2.0 if dim == 3 else 1.0)
    bin_width = l0 / BINS_PER_L0
    reach = int(math.ceil(MAX_CX * BINS_PER_L0 * (math.sqrt(math.pi) / 2 if dim == 3 else 1.0))) + 1
    lo = jnp.asarray(domain_lo[:-1], pos.dtype)
    counts = [int(math.ceil((hi - l) / bin_width)) + 2 * reach + 1 for l, hi in zip(domain_lo[:-1], domain_hi[:-1])]
    cell = jnp.floor((horizontal - lo) / bin_width).astype(jnp.int32) + reach
    cell = jnp.clip(cell, reach, jnp.asarray(counts) - reach - 1)
    strides = [1]
    for c in counts[:-1]:
        strides.append(strides[-1] * c)
    flat_bin = sum(cell[:, a] * strides[a] for a in range(dim - 1))

    # Height rank (0 = highest) and, for each particle, how many are strictly higher.
    neg_height = jnp.where(has_mass, -height, jnp.inf)
    order = jnp.argsort(neg_height)
    sorted_neg = neg_height[order]
    rank = jnp.zeros(n, jnp.int32).at[order].set(jnp.arange(n, dtype=jnp.int32))
    higher = jnp.searchsorted(sorted_neg, -height, side="left").astype(jnp.int32)

    # Sort by (bin, rank); massless particles go to the end.
    big = jnp.int32(sum(c * s for c, s in zip(counts, strides)))
    bin_key = jnp.where(has_mass, flat_bin, big)
    key_order = jnp.lexsort((rank, bin_key))
    sorted_bin = bin_key[key_order]
    sorted_rank = rank[key_order]
    sorted_mass = jnp.where(has_mass, mass * g_norm, 0.0)[key_order].astype(pos.dtype)
    cumulative = jnp.concatenate([jnp.zeros(1, pos.dtype), jnp.cumsum(sorted_mass)])

    def count_above(target_bin):
        # Entries of target_bin with rank < higher_i sit in [start, stop).
        start = jnp.searchsorted(sorted_bin, target_bin, side="left")
        end = jnp.searchsorted(sorted_bin, target_bin, side="right")
        # Binary search on rank inside [start, end): first position with rank >= higher.
        lo_i, hi_i = start, end
        for _ in range(max(1, int(math.ceil(math.log2(n + 1))) + 1)):
            mid = (lo_i + hi_i) // 2
            mid_rank = sorted_rank[jnp.clip(mid, 0, n - 1)]
            go_right = (mid < hi_i) & (mid_rank < higher)
            lo_i = jnp.where(go_right, mid + 1, lo_i)
            hi_i = jnp.where(go_right, hi_i, mid)
        return cumulative[lo_i] - cumulative[start]

    total = jnp.zeros(n, pos.dtype)
    x_i = position[:, :-1]  # traced: the overlap fraction is differentiable in x_i and c_x
    offsets = range(-reach, reach + 1)
    import itertools

    for offset in itertools.product(offsets, repeat=dim - 1):
        target_cell = cell + jnp.asarray(offset, jnp.int32)
        target = sum(target_cell[:, a] * strides[a] for a in range(dim - 1))
        fraction = jnp.ones(n, position.dtype)
        for a in range(dim - 1):
            edge = lo[a] + (target_cell[:, a] - reach).astype(position.dtype) * bin_width
            overlap = jnp.minimum(edge + bin_width, x_i[:, a] + half_width) - jnp.maximum(edge, x_i[:, a] - half_width)
            fraction = fraction * jnp.clip(overlap / bin_width, 0.0, 1.0)
        total = total + fraction * count_above(target)
    return total


def friction_acceleration(velocity, solid, geometry: PairGeometry, w_laplacian, normal_force, mass, mu, dt, n0,
                          lam, l0) -> jax.Array:
    """Static-friction acceleration of solid particles → ``[rows, dim]``.

    Args:
        velocity: ``[n, dim]`` velocities at the start of the step.
        solid: ``[n]`` bool, particles that feel friction.
        geometry: pair geometry at the start of the step.
        w_laplacian: ``[n, k]`` weights over the neighbours that take part (walls at rest count).
        normal_force: ``[rows]`` normal force ``N_i`` (N).
        mass: particle mass (kg).
        mu: friction coefficient (traced).
        dt: time step (traced).
        n0, lam: lattice constants of the Laplacian radius.
        l0: spacing (m).
    """
    note_traced("friction")
    a = laplacian(velocity, geometry, w_laplacian, n0, lam)
    eps = 1e-6 / l0**2
    direction = a / jnp.sqrt(jnp.sum(a * a, axis=-1, keepdims=True) + eps**2)
    wsum = slot_sum(w_laplacian)
    u_rows = own(velocity, geometry)
    relative = jnp.stack([slot_sum((gather(velocity[:, d], geometry) - u_rows[:, d, None]) * w_laplacian)
                          for d in range(velocity.shape[-1])], axis=-1)
    relative = relative / jnp.where(wsum > 0, wsum, 1.0)[:, None]
    relative_speed = jnp.sqrt(jnp.sum(relative * relative, axis=-1) + (1e-12) ** 2)
    magnitude = jnp.minimum(mu * normal_force / mass, relative_speed / dt)
    return jnp.where(own(solid, geometry)[:, None], magnitude[:, None] * direction, 0.0)


def _ball_scale(norm_sq, radius):
    """Factor ``[...]`` that projects vectors of squared norm ``norm_sq`` onto balls of radius ``radius``."""
    norm = jnp.sqrt(norm_sq + 1e-30)
    return jnp.where(radius > 0, radius / jnp.maximum(norm, radius), 0.0)


def _clip_to_ball(impulse, radius):
    """Projects ``[..., dim]`` vectors onto balls of radius ``[...]`` (smooth away from |v| = radius)."""
    return impulse * _ball_scale(jnp.sum(impulse * impulse, axis=-1), radius)[..., None]


def implicit_friction(velocity, solid, geometry: PairGeometry, w_laplacian, budget, sweeps: int,
                      relaxation: float = 0.7, initial=None) -> jax.Array:
    """Static friction solved implicitly: the velocity change ``[rows, dim]`` it imposes this step.

    The static-friction condition of the paper's model, imposed on the velocities that gravity
    and pressure produced this step (``velocity``): a solid particle moves with the weighted mean
    velocity of its neighbours (walls at rest count), i.e. its relative sliding vanishes, unless
    the velocity change needed exceeds what friction can supply in one step,
    ``|Δu_i| ≤ budget_i = μ N_i dt / m``; then it takes the largest change in the direction of
    the relative velocity. The coupled conditions are solved by ``sweeps`` projected Jacobi
    iterations (the iteration of rigid-contact friction solvers):

        ū_i = Σ_j w_ij (u_j + Δu_j) / Σ_j w_ij,
        Δu_i ← Proj_{|·| ≤ budget_i}(Δu_i + ω (ū_i - u_i - Δu_i)).

    Started from zero, the first sweep points along the paper's e_i (the weighted relative
    velocity); at the fixed point friction never reverses the relative motion it opposes, and a
    region whose budget suffices moves rigidly with what holds it (a wall: at rest). The
    iteration count is static, so the solve is an ordinary differentiable loop; the projection is
    Lipschitz and has finite derivatives everywhere.

    The sweeps spread a correction by about one neighbourhood each, so a deep body at rest is far
    from converged after a fixed count: started from zero, the 30 default sweeps left settled heaps
    slipping at the residual (of six μ = 0.4 heaps, two never came to rest within 3 s and a third
    moved at 1.4 mm/s after settling; ``tests/test_granular.py::test_settled_pile_does_not_creep``).
    ``initial`` starts them instead from a guess, clipped onto the budgets; the step passes
    ``u^k - u``, the change that returns each particle to its velocity at the start of the step
    (a warm start, as contact solvers start from the last step's impulses). Where a body is at rest
    that is the solution, and elsewhere a guess of the same size as the answer; the fixed point the
    sweeps iterate towards is the same.

    Args:
        velocity: ``[n, dim]`` velocities after the pressure projection (walls and dummies 0).
        solid: ``[n]`` bool, particles that feel friction.
        geometry: pair geometry (rows = particles with an equation).
        w_laplacian: ``[rows, k]`` weights over the neighbours that take part.
        budget: ``[rows]`` largest velocity change friction supplies this step (m/s).
        sweeps: number of projected Jacobi iterations (static).
        relaxation: Jacobi relaxation ω in (0, 1]; below 1 damps the sign-alternating mode.
        initial: optional ``[rows, dim]`` starting guess of the velocity change (default zero).
    """
    note_traced("friction")
    rows = geometry.idx.shape[0]
    n = velocity.shape[0]
    wsum = slot_sum(w_laplacian)
    inv_wsum = 1.0 / jnp.where(wsum > 0, wsum, 1.0)
    is_solid = own(solid, geometry)
    radius = jnp.where(is_solid & (wsum > 0), budget, 0.0)
    u_rows = own(velocity, geometry)

    def sweep(_, delta):
        full = velocity + jnp.concatenate([delta, jnp.zeros((n - rows,) + delta.shape[1:], delta.dtype)])
        mean = weighted_neighbor_sum(full, geometry, w_laplacian) * inv_wsum[:, None]
        return _clip_to_ball(delta + relaxation * (mean - u_rows - delta), radius)

    start = jnp.zeros_like(u_rows) if initial is None else _clip_to_ball(initial, radius)
    return jax.lax.fori_loop(0, sweeps, sweep, start)


def contact_crossing_constant(dim: int, re: float) -> float:
    """Shear capacity of a lattice's contacts across a horizontal plane, per particle column → ``K``.

    On the square lattice of spacing l0, the pairs of one particle with its neighbours below it
    (within ``re`` l0, MPS weight ``w = re/r - 1``) cross ``|Δy|/l0`` horizontal planes each, and a
    tangential friction force along the pair resists a horizontal slip with the fraction
    ``sqrt(1 - r̂_x²)`` of its magnitude. ``K = Σ_{Δy<0} w (|Δy|/l0) sqrt(1 - r̂_x²)``, so that
    pair capacities ``b_ij = μ N_ij w_ij / K`` give a plane the shear strength ``μ N`` per column
    (see :func:`pairwise_friction`).
    """
    reach = int(math.ceil(re))
    axes = [range(-reach, reach + 1)] * dim
    import itertools

    total = 0.0
    for offset in itertools.product(*axes):
        r = math.sqrt(sum(o * o for o in offset))
        if r == 0 or r >= re or offset[-1] >= 0:
            continue
        w = re / r - 1.0
        total += w * abs(offset[-1]) * math.sqrt(max(0.0, 1.0 - (offset[0] / r) ** 2))
    return total


def pairwise_friction(velocity, solid, static, geometry: PairGeometry, w_contact, capacity, sweeps: int,
                      relaxation: float = 1.0, accelerated: bool = True) -> jax.Array:
    """Static Coulomb friction between contact pairs, solved implicitly: the velocity change ``[rows, dim]``.

    Each contact pair ``(i, j)`` (solid-solid, or solid against a wall) exchanges an equal and
    opposite tangential impulse ``λ_ij = -λ_ji`` (per unit particle mass) that makes the pair's
    tangential relative velocity vanish (sticking), unless that needs more than the pair can carry,
    ``|λ_ij| ≤ capacity_ij``; then the pair slides with the largest impulse against its sliding.
    Unlike the paper's neighbour-mean condition (:func:`implicit_friction`), a sliding particle
    drags a neighbour only through their shared contact, so a thin sliding surface layer cannot
    drag the heavily loaded bulk along with it. Normal relative motion (approach, separation) is
    left to the pressure: friction gives no cohesion.

    Projected Jacobi over the pairs (``sweeps`` static iterations), with
    ``v = u + Σ_j λ_ij`` and the tangential relative velocity ``s_ij = P_t (v_i - v_j)``:

        λ_ij ← Proj_{|·| ≤ capacity_ij}(λ_ij - ω w_ij s_ij / (S_i + S_j)),   S_i = Σ_j w_ij.

    Both copies of a pair update with opposite ``s`` and equal weights, so ``λ_ij = -λ_ji`` holds
    throughout; a wall neighbour (``static``) has zero velocity and takes no impulse.

    Args:
        velocity: ``[n, dim]`` velocities after the pressure projection (walls and dummies 0).
        solid: ``[n]`` bool, particles that feel friction.
        static: ``[n]`` bool, walls and dummies (contacts at rest).
        geometry: pair geometry (rows = particles with an equation).
        w_contact: ``[rows, k]`` contact weights (zero for pairs without friction).
        capacity: ``[rows, k]`` largest impulse per unit mass each pair carries this step (m/s),
            symmetric in ``(i, j)``.
        sweeps: number of Jacobi iterations (static).
        relaxation: ω in (0, 1].
    """
    note_traced("friction")
    rows = geometry.idx.shape[0]
    n = velocity.shape[0]
    s_own = slot_sum(w_contact, read_by_neighbours=True)
    s_all = jnp.concatenate([s_own, jnp.zeros((n - rows,), s_own.dtype)])
    s_j = gather(s_all, geometry)
    step_weight = relaxation * w_contact / jnp.where(s_own[:, None] + s_j > 0, s_own[:, None] + s_j, 1.0)
    # Pair vectors are kept one coordinate at a time, as tuples of [rows, k] arrays: XLA:CPU
    # vectorises these far better than [rows, k, dim] arrays with a trailing dimension of 2 or 3.
    dim = velocity.shape[-1]
    safe_distance = jnp.where(geometry.distance > 0, geometry.distance, 1.0)
    unit = tuple(geometry.displacement[..., d] / safe_distance for d in range(dim))
    moves_j = ~gather(static, geometry)
    u_rows = own(velocity, geometry)
    radius = jnp.where(w_contact > 0, capacity, 0.0)
    padding = jnp.zeros((n - rows,), velocity.dtype)

    def projected_step(impulse):
        slip = []
        for d in range(dim):
            delta = slot_sum(impulse[d], read_by_neighbours=True)  # gathered just below, for every pair
            v_j = jnp.where(moves_j, gather(velocity[:, d] + jnp.concatenate([delta, padding]), geometry), 0.0)
            slip.append((u_rows[:, d] + delta)[:, None] - v_j)
        normal_part = sum(slip[d] * unit[d] for d in range(dim))
        trial = tuple(impulse[d] - step_weight * (slip[d] - normal_part * unit[d]) for d in range(dim))
        scale = _ball_scale(sum(t * t for t in trial), radius)  # onto the ball |λ_ij| <= capacity_ij
        return tuple(t * scale for t in trial)

    def sweep(k, carry):
        # Nesterov-accelerated projected gradient (the Jacobi step is a diagonally scaled gradient step of
        # the pairs' dual quadratic program under ball constraints)
        impulse, previous = carry
        beta = (k - 1.0) / (k + 2.0) if accelerated else 0.0
        beta = jnp.maximum(beta, 0.0)
        extrapolated = tuple(a + beta * (a - b) for a, b in zip(impulse, previous))
        return projected_step(extrapolated), impulse

    zero = tuple(jnp.zeros(geometry.distance.shape, velocity.dtype) for _ in range(dim))
    impulse, _ = jax.lax.fori_loop(0, sweeps, sweep, (zero, zero))
    total = jnp.stack([slot_sum(impulse[d]) for d in range(dim)], axis=-1)
    return jnp.where(own(solid, geometry)[:, None], total, 0.0)


def strain_rate(velocity, geometry: PairGeometry, w_gradient, n0_gradient) -> jax.Array:
    """Magnitude of the deviatoric strain rate ``|D'| = sqrt(2 D':D')`` → ``[rows]`` (1/s).

    ``G_i = d/n0 Σ_j (u_j - u_i) ⊗ r_ij w_ij / |r_ij|²`` is the MPS velocity gradient (the gradient
    model applied to each component), ``D = (G + Gᵀ)/2`` and ``D' = D - tr(D) I / d``; a simple
    shear ``u_x = γ̇ y`` gives ``γ̇``. A small floor keeps ``sqrt`` off zero for differentiation.
    """
    dim = geometry.displacement.shape[-1]
    u_rows = own(velocity, geometry)
    coef = _inverse_square(geometry, w_gradient)
    du = [(gather(velocity[:, a], geometry) - u_rows[:, a, None]) * coef for a in range(dim)]
    grad = (dim / n0_gradient) * jnp.stack([jnp.stack([slot_sum(du[a] * geometry.displacement[..., b])
                                                        for b in range(dim)], axis=-1) for a in range(dim)], axis=-2)
    sym = 0.5 * (grad + jnp.swapaxes(grad, -1, -2))
    trace = jnp.trace(sym, axis1=-2, axis2=-1)
    dev = sym - trace[:, None, None] * jnp.eye(dim, dtype=sym.dtype) / dim
    return jnp.sqrt(2.0 * jnp.sum(dev * dev, axis=(-2, -1)) + 1e-12)


def viscoplastic_friction(velocity, solid, moving_j, geometry: PairGeometry, w_laplacian, w_gradient, normal_stress,
                          mu, rho, dt, n0_laplacian, lam, n0_gradient, nu_max, tol, max_iter):
    """Coulomb friction as a regularised plastic viscosity, solved implicitly: the velocity change ``[rows, dim]``.

    Beyond the paper. A granular continuum that yields by Coulomb's law carries a shear stress
    ``μ σ`` (``σ`` the normal stress) in the direction of its deviatoric strain rate, i.e. a
    viscosity ``ν_i = μ σ_i / (ρ |D'_i|)`` (the constant-μ limit of the μ(I) rheology, Jop et al.
    2006; Lagrée et al. 2011 for column collapse), capped at ``nu_max`` where the material barely
    deforms. With ``ν_i`` frozen at this step's strain rate, the backward-Euler viscous update

        v_i - dt 2d/(λ n0) Σ_j ν_ij (v_j - v_i) w_ij = u_i,   ν_ij = 2 ν_i ν_j / (ν_i + ν_j)

    (the MPS Laplacian with a pair viscosity; walls at rest enter with ``ν_ij = ν_i``, no slip) is
    symmetric positive definite and solved by Jacobi-preconditioned CG, differentiated implicitly.
    Unlike the neighbour-mean condition, a variable ``ν`` resists uniform shear: in a layer sheared
    one way, ``∇·(ν∇u) = μ ∂σ/∂y``, the Coulomb drag of the layer's weight.

    Args:
        velocity: ``[n, dim]`` velocities after the pressure projection (walls and dummies 0).
        solid: ``[n]`` bool, particles that feel friction (the unknowns).
        moving_j: ``[rows, k]`` bool, neighbour moves (its velocity is taken as given when not solid).
        geometry: pair geometry (rows = particles with an equation).
        w_laplacian: ``[rows, k]`` Laplacian weights over the neighbours that take part.
        w_gradient: ``[rows, k]`` gradient weights (the strain rate).
        normal_stress: ``[rows]`` normal stress ``σ_i`` (Pa).
        mu: friction coefficient (traced).
        rho, dt: density and time step (traced).
        n0_laplacian, lam, n0_gradient: lattice constants.
        nu_max: cap of the plastic viscosity (m²/s), static.
        tol, max_iter: CG tolerance and iteration cap, static.
    """
    note_traced("friction")
    dim = velocity.shape[-1]
    rows = geometry.idx.shape[0]
    n = velocity.shape[0]
    is_solid = own(solid, geometry)
    u_rows = own(velocity, geometry)
    rate = strain_rate(velocity, geometry, w_gradient, n0_gradient)
    sigma = jnp.maximum(normal_stress, 0.0)
    nu = jnp.where(is_solid, jnp.minimum(mu * sigma / (rho * rate), nu_max), 0.0)
    nu_all = jnp.concatenate([nu, jnp.zeros((n - rows,), nu.dtype)])
    nu_j = gather(nu_all, geometry)
    solid_j = gather(solid, geometry)
    pair_nu = jnp.where(solid_j, 2.0 * nu[:, None] * nu_j / jnp.maximum(nu[:, None] + nu_j, 1e-30), nu[:, None])
    coupling = dt * (2.0 * dim / (lam * n0_laplacian)) * pair_nu * w_laplacian  # [rows, k]
    coupling = jnp.where(is_solid[:, None], coupling, 0.0)
    diagonal = 1.0 + slot_sum(coupling)
    off = jnp.where(solid_j, coupling, 0.0)  # solid neighbours are unknowns (solids are never trailing dummies)
    # known neighbours (walls at rest, other moving kinds at their velocity) go to the right-hand side
    given = weighted_neighbor_sum(velocity, geometry, jnp.where(~solid_j & moving_j, coupling, 0.0))
    rhs = jnp.where(is_solid[:, None], u_rows + given, 0.0)

    def operator(v):
        full = jnp.concatenate([v, jnp.zeros((n - rows, dim), v.dtype)])
        return diagonal[:, None] * v - weighted_neighbor_sum(full, geometry, off)

    def preconditioner(r):
        return r / diagonal[:, None]

    x0 = jnp.where(is_solid[:, None], u_rows, 0.0)
    v, _ = jax.scipy.sparse.linalg.cg(operator, rhs, x0=x0, tol=tol, maxiter=max_iter, M=preconditioner)
    return jnp.where(is_solid[:, None], v - u_rows, 0.0)

