"""One semi-implicit MPS step, composed from the physics terms a scene needs.

``make_step(spec, search)`` returns a pure ``step(state, nbrs, params)``. The
terms are chosen with plain Python ``if`` on the static spec while tracing, so
a fluid scene never traces friction and a solid scene never traces viscosity.

Order of operations (Koshizuka & Oka 1996, §3):

1. explicit: ``u* = u + dt (g + a_friction [solid, explicit stage])``, ``r* = r + dt u*``;
2. collision of too-close pairs at ``r*``;
3. viscosity [fluid]: ``u* += dt ν∇²u``, the Laplacian of the velocities at the start of the
   step taken over the neighbourhoods at ``r*`` (the pressure equation's own Laplacian weights,
   so a fluid step builds one set of Laplacian weights, not two; the viscous displacement
   ``dt² ν∇²u`` joins the projection's in step 4). Still explicit and still before the pressure
   solve, so the pressure removes the divergence viscosity adds;
4. number density ``n*`` at ``r*``, free surface, pressure equation, CG solve;
   projection: ``u = u* - dt/ρ ∇P``, ``r = r* + dt² ν∇²u - dt² /ρ ∇P``;
   then particle shifting [fluid, ``spec.shifting > 0``]: each fluid particle moves away from
   where its neighbours crowd at ``r*``, tangentially at the free surface
   (:mod:`jaxmps.physics.shifting`);
5. friction [solid, after the projection for every stage but ``"explicit"``];
   then the hard core [solid, ``spec.hard_core_ratio > 0``]: solid pairs (and solid-wall pairs)
   closer than ``hard_core_ratio · l0`` at the end-of-step positions stop approaching and are
   moved apart by part of the overlap (:func:`jaxmps.physics.collision.hard_core`); and the
   fluid's [fluid, ``spec.fluid_hard_core_ratio > 0``], the same for fluid-fluid and fluid-wall pairs;
6. escape: a moving particle that ends the step outside the domain box leaves the
   simulation. It is parked ``far`` (beyond every radius) outside the face it
   crossed and frozen there; a particle outside the box is never moved and never
   takes part in any equation, so fluid that splashes out of an open tank cannot
   fall for ever and trip the Courant guard, or pile into jax-md's boundary cells.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import jax
import jax.numpy as jnp

from . import pressure as pressure_lib
from .neighbors import NeighborSearch, compact_slots, gather, overflowed, own, pair_geometry, take_slots
from .kernels import flat_surface_ghost_table
from .operators import divergence, gradient, gradient_correction_matrix, symmetric_gradient, neighbor_count, neighborhood_min, number_density, pair_weights
from .physics.collision import collide, hard_core
from .physics.dry_walls import hide_dry_walls
from .physics.shifting import shifting_displacement
from .physics.friction import (contact_crossing_constant, friction_acceleration, implicit_friction,
                               pairwise_friction, stacking_weight, viscoplastic_friction)
from .physics.viscosity import viscous_acceleration
from .spec import SolverSpec
from .state import DUMMY, FLUID, SOLID, WALL, ParticleState

# Error bits carried as data and checked by the host once per chunk.
NEIGHBOR_OVERFLOW = 1
NONFINITE = 2
COURANT = 4

CONTACT_HEADROOM = 1.3
"""Width of the pairwise friction's contact sub-list over the list's share of the contact radius's volume."""

ERROR_MESSAGES = {
    NEIGHBOR_OVERFLOW: "the neighbour list ran out of capacity",
    NONFINITE: "the state became non-finite (NaN or inf)",
    COURANT: "the Courant number max|u| dt / l0 exceeded its limit",
}


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class StepDiagnostics:
    """Per-step diagnostics.

    Attributes:
        cg_iterations: ``[]`` int, CG iterations of the pressure solve.
        cg_residual: ``[]`` relative residual reached.
        max_speed: ``[]`` largest particle speed after the step (m/s).
        courant: ``[]`` ``max|u*| dt / l0`` of the explicit prediction.
        n_surface: ``[]`` int, moving particles on the free surface (flagged, or with a
            virtual-particle deficit under ``free_surface="virtual"``).
        max_pressure: ``[]`` largest pressure (Pa).
        flags: ``[]`` int error bits (NEIGHBOR_OVERFLOW | NONFINITE | COURANT).
        n_escaped: ``[]`` int, particles outside the domain box after the step (left the
            simulation; frozen where they were parked).
    """

    cg_iterations: jax.Array
    cg_residual: jax.Array
    max_speed: jax.Array
    courant: jax.Array
    n_surface: jax.Array
    max_pressure: jax.Array
    flags: jax.Array
    n_escaped: jax.Array


def outside_domain(position: jax.Array, spec: SolverSpec) -> jax.Array:
    """``[n]`` bool: the particle lies outside the domain box ``[domain_lo, domain_hi]``."""
    lo = jnp.asarray(spec.domain_lo, position.dtype)
    hi = jnp.asarray(spec.domain_hi, position.dtype)
    return jnp.any((position < lo) | (position > hi), axis=-1)


def park_outside(position: jax.Array, spec: SolverSpec, distance: float) -> jax.Array:
    """Moves every coordinate beyond the domain box a further ``distance`` past its face → ``[n, dim]``.

    A parked particle is further than ``distance`` from every particle inside the box, so
    with ``distance`` beyond the largest radius it has no neighbours in true coordinates;
    jax-md's clipped box coordinates keep it on the face it crossed (no pile-up in a corner).
    """
    lo = jnp.asarray(spec.domain_lo, position.dtype)
    hi = jnp.asarray(spec.domain_hi, position.dtype)
    return jnp.where(position < lo, lo - distance, jnp.where(position > hi, hi + distance, position))


def particle_mass(spec: SolverSpec, rho) -> jax.Array:
    """``m = ρ l0^d`` (kg)."""
    return rho * spec.l0**spec.dim


def _pad_rows(x: jax.Array, n: int) -> jax.Array:
    """Extends a ``[rows, ...]`` array with zeros to ``[n, ...]`` (the trailing dummies)."""
    rows = x.shape[0]
    if rows == n:
        return x
    return jnp.concatenate([x, jnp.zeros((n - rows,) + x.shape[1:], x.dtype)])


def make_step(spec: SolverSpec, search: NeighborSearch, axis_name: str | None = None) -> Callable:
    """Builds ``step(state, nbrs, params) -> (state, nbrs, StepDiagnostics)``.

    Args:
        spec: static spec; its term switches decide what is traced.
        search: the jax-md neighbour search built for ``spec``.
        axis_name: the ``vmap`` axis name when the step runs batched (see
            :func:`jaxmps.neighbors.make_neighbor_search`: one rebuild decision per batch).
    """
    l0 = spec.l0
    far = 2.0 * spec.cutoff + l0
    r_density = spec.re_density * l0
    r_gradient = spec.re_gradient * l0
    r_laplacian = spec.re_laplacian * l0
    n0_lap, lam = spec.n0_laplacian, spec.lambda_laplacian

    def normal_force(position, pressure_rows, solid, params, rows):
        """Normal force ``N_i`` of the solid rows → ``[rows]`` (N)."""
        mass = particle_mass(spec, params.rho)
        if spec.friction == "stacking":
            g_norm = jnp.linalg.norm(params.gravity)
            weight = stacking_weight(position, solid, mass, g_norm, params.c_x, l0,
                                     spec.domain_lo, spec.domain_hi)[:rows]
            if spec.stacking_includes_self:
                # the contacts below a particle carry its own weight too (a surface particle is not frictionless)
                weight = weight + mass * g_norm * solid[:rows]
            return params.c_w * weight
        # "pressure": Coulomb friction with the solved pressure on one particle face
        face = pressure_rows
        if spec.stacking_includes_self:
            # P sits at the particle's centre; its lower face also carries the half particle above that
            face = face + 0.5 * params.rho * jnp.linalg.norm(params.gravity) * l0
        return face * l0 ** (spec.dim - 1)

    def friction(velocity, position, pressure_rows, kind_all, geometry, w_lap, params, rows):
        """Friction acceleration of the solid rows (the paper's §4) → ``[rows, dim]``."""
        with jax.named_scope("friction"):
            solid = kind_all == SOLID
            mass = particle_mass(spec, params.rho)
            normal = normal_force(position, pressure_rows, solid, params, rows)
            return friction_acceleration(velocity, solid, geometry, w_lap, normal, mass, params.mu, params.dt,
                                         n0_lap, lam, l0)

    crossing = contact_crossing_constant(spec.dim, spec.re_density)
    # the contact radius's share of the volume the neighbour list covers (its radius plus the skin)
    contact_share = (spec.re_density / (spec.cutoff / l0 + spec.neighbor_skin)) ** spec.dim

    def contact_friction(velocity, position, pressure_rows, kind_all, geometry, params, rows, start_velocity):
        """``(velocity change [rows, dim], contacts overflowed [])`` of pairwise Coulomb friction
        (``friction_stage="pairwise"``).

        ``start_velocity``: ``[n, dim]`` velocities at the start of the step; with
        ``static_friction_ratio > 1`` a contact whose two sides moved apart by less than a tenth of
        one step's gravity, ``0.1 |g| dt``, sticks and carries that ratio times its capacity.
        """
        solid = kind_all == SOLID
        static = (kind_all == WALL) | (kind_all == DUMMY)
        solid_j = gather(solid, geometry)
        static_j = gather(static, geometry)
        pairs = own(solid, geometry)[:, None] & (solid_j | static_j)
        w_contact = jnp.where(pairs, pair_weights(geometry, r_density), 0.0)
        load = jnp.where(solid[:rows], normal_force(position, pressure_rows, solid, params, rows), 0.0)
        load_j = gather(_pad_rows(load, kind_all.shape[0]), geometry)
        if spec.friction == "stacking":
            # the load on the contacts between two particles is the upper one's (the smaller stacking weight)
            pair_load = jnp.where(static_j, load[:, None], jnp.minimum(load[:, None], load_j))
        else:
            pair_load = jnp.where(static_j, load[:, None], 0.5 * (load[:, None] + load_j))
        capacity = params.mu * params.dt / particle_mass(spec, params.rho) * pair_load * w_contact / crossing
        if spec.static_friction_ratio != 1.0:
            # static friction above kinetic: a contact at rest at the start of the step holds more
            relative_sq = sum((start_velocity[:rows, d, None]
                               - jnp.where(static_j, 0.0, gather(start_velocity[:, d], geometry))) ** 2
                              for d in range(spec.dim))  # [rows, k], one coordinate at a time
            at_rest = relative_sq < (0.1 * params.dt) ** 2 * jnp.sum(params.gravity ** 2)
            capacity = jnp.where(at_rest, spec.static_friction_ratio * capacity, capacity)
        # The sweeps run over the contacts alone (about a third of the list's slots): a sub-list as wide
        # as the list's share of the contact radius's volume, with 30 % head-room; a row with more
        # contacts reports a list overflow, and the longer list gets a wider sub-list.
        width = math.ceil(CONTACT_HEADROOM * geometry.idx.shape[1] * contact_share)
        contacts, order, overflow = compact_slots(geometry, w_contact > 0, width, far)
        du = pairwise_friction(velocity, solid, static, contacts, take_slots(w_contact, order),
                               take_slots(capacity, order), spec.friction_sweeps)
        return du, overflow

    def explicit_acceleration(state, kind_all, geometry, carries_pressure_j, params, rows):
        """Gravity plus the paper's explicit friction (``friction_stage="explicit"``) → ``[rows, dim]``."""
        acc = jnp.broadcast_to(params.gravity, (rows, spec.dim))
        if spec.friction != "none" and spec.friction_stage == "explicit":
            w_lap = pair_weights(geometry, r_laplacian, carries_pressure_j)
            acc = acc + friction(state.velocity, state.position, state.pressure[:rows], kind_all, geometry, w_lap,
                                 params, rows)
        return acc

    def step(state: ParticleState, nbrs, params):
        n = state.position.shape[0]
        rows = n - spec.n_dummy  # particles that own an equation; trailing dummies only count in n_i
        # Particles outside the box have left the simulation: inside the step they count as dummies,
        # which they cannot touch from where they are parked (never moved, in no equation, no load).
        gone_all = outside_domain(state.position, spec)
        kind_all = jnp.where(gone_all, DUMMY, state.kind)
        kind = kind_all[:rows]
        moving = kind <= SOLID
        carries_pressure = kind_all != DUMMY
        dt, rho = params.dt, params.rho
        position, velocity = state.position[:rows], state.velocity[:rows]

        # 1. explicit prediction
        with jax.named_scope("neighbor_list"):
            nbrs = search.update(state.position, nbrs, axis_name)
        error = jnp.where(overflowed(nbrs), NEIGHBOR_OVERFLOW, 0)
        with jax.named_scope("pair_geometry"):
            geometry0 = pair_geometry(state.position, nbrs.idx, far, rows)
        if spec.pressure_source == "mixed":
            # Density deviation at the start of the step (Tanaka & Masunaga 2010): n* would count the
            # divergence of u* a second time.
            n_start = number_density(pair_weights(geometry0, r_density))
        if spec.friction != "none" and spec.friction_stage == "explicit":
            carries_j0 = carries_pressure.at[geometry0.idx].get(mode="promise_in_bounds")
            acc = explicit_acceleration(state, kind_all, geometry0, carries_j0, params, rows)
        else:
            acc = jnp.broadcast_to(params.gravity, (rows, spec.dim))
        u_star = jnp.where(moving[:, None], velocity + dt * acc, 0.0)
        r_star = jnp.where(moving[:, None], position + dt * u_star, position)
        courant = jnp.max(jnp.linalg.norm(u_star, axis=-1)) * dt / l0
        full_r_star = jnp.concatenate([r_star, state.position[rows:]])

        # 2. collisions at the predicted positions
        with jax.named_scope("neighbor_list"):
            nbrs = search.update(full_r_star, nbrs, axis_name)
        error = error | jnp.where(overflowed(nbrs), NEIGHBOR_OVERFLOW, 0)
        with jax.named_scope("pair_geometry"):
            geometry = pair_geometry(full_r_star, nbrs.idx, far, rows)
        if spec.collision_ratio > 0:
            with jax.named_scope("collision"):
                u_col = collide(_pad_rows(u_star, n), _pad_rows(moving, n), geometry, spec.collision_ratio * l0,
                                spec.restitution)
                r_star = r_star + dt * (u_col - u_star)
                u_star = u_col
                full_r_star = jnp.concatenate([r_star, state.position[rows:]])
                with jax.named_scope("pair_geometry"):
                    geometry = pair_geometry(full_r_star, nbrs.idx, far, rows)

        if spec.hide_dry_walls and spec.has_fluid:
            # the walls above the local free surface are air to the fluid's pair terms (collisions and cores keep them)
            geometry = hide_dry_walls(geometry, full_r_star, (kind_all == WALL) | (kind_all == DUMMY),
                                      kind_all == FLUID, kind == FLUID, l0, far)

        # 3. pressure
        with jax.named_scope("pressure"):
            carries_j = carries_pressure.at[geometry.idx].get(mode="promise_in_bounds")
            w_density = pair_weights(geometry, r_density)
            n_star = number_density(w_density)
            surface = pressure_lib.free_surface(n_star, neighbor_count(w_density), spec) & carries_pressure[:rows]
            if spec.free_surface == "virtual":
                # Moving particles are always solved for; the empty part of their neighbourhood is completed
                # with virtual zero-pressure particles (space potential particles, Tsukamoto et al. 2016).
                surface = surface & ~moving
            unknown = carries_pressure[:rows] & ~surface
            w_gradient = pair_weights(geometry, r_gradient, carries_j)
            w_lap = pair_weights(geometry, r_laplacian, carries_j)
            if spec.viscosity:
                with jax.named_scope("viscosity"):
                    visc = viscous_acceleration(state.velocity, geometry, w_lap, params.nu, n0_lap, lam)
                    du_viscous = jnp.where((kind == FLUID)[:, None], dt * visc, 0.0)
                    u_star = u_star + du_viscous
            exact = spec.projection == "exact"
            if exact:
                # the sum-form gradient and its adjoint divergence, over every neighbour (dummies included)
                system = pressure_lib.build_projection_system(spec, geometry, pair_weights(geometry, r_gradient),
                                                              moving, unknown, rho, dt)
                div_u = system.divergence(u_star)
            elif spec.pressure_source == "mixed":
                div_u = divergence(_pad_rows(u_star, n), geometry, w_gradient, spec.n0_gradient)
            else:
                div_u = None
            n_source = n_start if spec.pressure_source == "mixed" else n_star
            missing = None
            if spec.free_surface == "virtual":
                # Deficit below the surface threshold: a continuous function of the neighbourhood, zero
                # for interior particles whose number density only dips by disorder.
                w_lap_all = pair_weights(geometry, r_laplacian)
                n_lap_all = number_density(w_lap_all)
                deficit = spec.surface_beta * spec.n0_laplacian - n_lap_all
                missing = jnp.where(moving, jnp.maximum(deficit, 0.0), 0.0)
                if spec.virtual_pressure_model == "ghost":
                    # virtual neighbours carry the pressure extrapolated to zero half a spacing out
                    deficits, kappas = flat_surface_ghost_table(spec.dim, spec.re_laplacian, spec.surface_beta,
                                                                 spec.lattice)
                    missing = missing * jnp.interp(missing, jnp.asarray(deficits, missing.dtype),
                                                   jnp.asarray(kappas, missing.dtype))
            if (spec.pressure_source == "mixed" and spec.free_surface == "virtual"
                    and spec.surface_density_scale != 1.0):
                # the surface rows' density deficit is partly the kernel's truncation: a weaker correction there
                n0 = spec.n0_density
                n_source = jnp.where(missing > 0, n0 + spec.surface_density_scale * (n_source - n0), n_source)
            b = jnp.where(unknown, pressure_lib.source_term(spec, rho, dt, n_source, div_u), 0.0)
            if not exact:
                system = pressure_lib.build_system(spec, geometry, w_lap, unknown, rho, dt, missing, r_star)
            x0 = jnp.where(unknown, state.pressure[:rows], 0.0)
            p, iterations, residual = pressure_lib.solve(spec, spec.cg_tol_model, spec.cg_max_iter, system, b, x0)
            if spec.clamp_negative_pressure and not exact:
                p = jnp.maximum(p, 0.0)
            p = jnp.where(unknown, p, 0.0)

        # 4. projection
        with jax.named_scope("projection"):
            p_full = _pad_rows(p, n)
            if exact:
                grad_p = system.gradient(p)  # the adjoint of the divergence the solve made equal to s
            else:
                p_min = neighborhood_min(p_full, geometry, w_gradient, read_by_neighbours=spec.gradient == "cmps")
                if spec.gradient == "cmps":
                    grad_p = symmetric_gradient(p_full, geometry, w_gradient, spec.n0_gradient, _pad_rows(p_min, n))
                else:
                    grad_p = gradient(p_full, geometry, w_gradient, spec.n0_gradient, reference=p_min)
                if spec.gradient_correction:
                    correction = gradient_correction_matrix(geometry, w_gradient, spec.n0_gradient)
                    grad_p = jnp.einsum("nde,ne->nd", correction, grad_p)
            u_corr = jnp.where(moving[:, None], -dt / rho * grad_p, 0.0)
            velocity = u_star + u_corr
            position = r_star + dt * (u_corr + du_viscous) if spec.viscosity else r_star + dt * u_corr

        if spec.shifting > 0 and spec.has_fluid:
            with jax.named_scope("shifting"):
                # the surface rows: a virtual-particle deficit, or the flag under "dirichlet"
                at_surface = (missing > 0) if spec.free_surface == "virtual" else surface
                w_all_lap = w_lap_all if spec.free_surface == "virtual" else pair_weights(geometry, r_laplacian)
                shift = shifting_displacement(geometry, w_density, w_all_lap, at_surface, spec.shifting,
                                              spec.n0_density, l0)
                # the exact projection leaves its flagged surface unshifted: the tangential shift there made
                # still water's surface row five times noisier (docs/model.md, *The exact projection in the solver*)
                shifted = (kind == FLUID) & ~surface if exact else kind == FLUID
                position = jnp.where(shifted[:, None], position + shift, position)

        if spec.friction != "none" and spec.friction_stage == "projected":
            # Static friction against this step's sliding: applied to the projected velocities, so it can
            # cancel what gravity and pressure did in the same step (and never more: the cap).
            # the pressure equation's Laplacian weights: same configuration, same neighbours
            a_f = friction(_pad_rows(velocity, n), full_r_star, p, kind_all, geometry, w_lap, params, rows)
            velocity = velocity + dt * a_f
            position = position + dt * dt * a_f
        elif spec.friction != "none" and spec.friction_stage == "implicit":
            with jax.named_scope("friction"):
                solid = kind_all == SOLID
                budget = params.mu * normal_force(full_r_star, p, solid, params, rows) * dt / particle_mass(spec, rho)
                # warm start: the change back to the velocity at the start of the step, exact where at rest
                du = implicit_friction(_pad_rows(velocity, n), solid, geometry, w_lap, budget,
                                       spec.friction_sweeps, initial=state.velocity[:rows] - velocity)
                velocity = velocity + du
                position = position + dt * du
        elif spec.friction != "none" and spec.friction_stage == "viscoplastic":
            with jax.named_scope("friction"):
                solid = kind_all == SOLID
                # normal stress: the stacking weight over a particle face, or the solved pressure itself
                stress = normal_force(full_r_star, p, solid, params, rows) / l0 ** (spec.dim - 1)
                moving_j = gather(kind_all <= SOLID, geometry)
                du = viscoplastic_friction(_pad_rows(velocity, n), solid, moving_j, geometry, w_lap, w_gradient,
                                           stress, params.mu, rho, dt, n0_lap, lam, spec.n0_gradient,
                                           spec.plastic_nu_max, spec.cg_tol_model, spec.plastic_max_iter)
                velocity = velocity + du
                position = position + dt * du
        elif spec.friction != "none" and spec.friction_stage == "pairwise":
            with jax.named_scope("friction"):
                du, contacts_overflow = contact_friction(_pad_rows(velocity, n), full_r_star, p, kind_all, geometry,
                                                         params, rows, state.velocity)
                error = error | jnp.where(contacts_overflow, NEIGHBOR_OVERFLOW, 0)
                velocity = velocity + du
                position = position + dt * du

        solid_core = spec.hard_core_ratio > 0 and spec.has_solid
        fluid_core = spec.fluid_hard_core_ratio > 0 and spec.has_fluid
        if solid_core or fluid_core:
            # at the end-of-step positions (the list built at r* covers them: they moved less than the skin);
            # the two cores share no pair, so one geometry serves both
            end_geometry = pair_geometry(jnp.concatenate([position, state.position[rows:]]), nbrs.idx, far, rows)
            static = (kind_all == WALL) | (kind_all == DUMMY)
        if solid_core:
            with jax.named_scope("hard_core"):
                dr, du = hard_core(_pad_rows(velocity, n), kind_all == SOLID, static, end_geometry,
                                   spec.hard_core_ratio * l0, spec.hard_core_sweeps)
                position, velocity = position + dr, velocity + du
        if fluid_core:
            with jax.named_scope("fluid_hard_core"):
                dr, du = hard_core(_pad_rows(velocity, n), kind_all == FLUID, static, end_geometry,
                                   spec.fluid_hard_core_ratio * l0)
                position, velocity = position + dr, velocity + du

        # 6. escape: park what left the box this step beyond every radius, at rest
        escaped = moving & outside_domain(position, spec)  # [rows]
        position = jnp.where(escaped[:, None], park_outside(position, spec, far), position)
        velocity = jnp.where(escaped[:, None], 0.0, velocity)
        p_full = _pad_rows(jnp.where(escaped, 0.0, p), n)

        finite = jnp.all(jnp.isfinite(position)) & jnp.all(jnp.isfinite(velocity)) & jnp.all(jnp.isfinite(p))
        error = error | jnp.where(finite, 0, NONFINITE) | jnp.where(courant > spec.courant_max, COURANT, 0)
        new_state = state.replace(
            position=jnp.concatenate([position, state.position[rows:]]),
            velocity=_pad_rows(velocity, n),
            pressure=p_full,
            time=state.time + dt,
        )
        speed = jnp.linalg.norm(velocity, axis=-1)
        diagnostics = StepDiagnostics(
            cg_iterations=iterations,
            cg_residual=residual,
            max_speed=jnp.max(speed),
            courant=courant,
            # moving particles on the free surface: flagged (dirichlet) or completed by virtual particles
            n_surface=jnp.sum((missing > 0) if spec.free_surface == "virtual" else (surface & moving)),
            max_pressure=jnp.max(p),
            flags=error.astype(jnp.int32),
            n_escaped=jnp.sum(gone_all[:rows] | escaped),
        )
        return new_state, nbrs, diagnostics

    return step
