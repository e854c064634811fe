"""Input checks at construction time: errors that name the value, the reason and the fix."""

from __future__ import annotations

import numpy as np

COURANT_INPUT_LIMIT = 0.4  # u dt / l0 at the scene's speed scale
OVERLAP_RATIO = 0.5  # particles closer than this times l0 overlap


def validate_state_arrays(position, velocity, spec):
    pos = np.asarray(position)
    if pos.ndim != 2 or pos.shape[1] != spec.dim:
        raise ValueError(f"position has shape {pos.shape}; expected [n, {spec.dim}]")
    bad = ~np.all(np.isfinite(pos), axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"particle {i} has a non-finite position {pos[i].tolist()}; give finite coordinates")
    vel = np.asarray(velocity)
    bad = ~np.all(np.isfinite(vel), axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"particle {i} has a non-finite velocity {vel[i].tolist()}; give finite velocities")
    lo, hi = np.asarray(spec.domain_lo), np.asarray(spec.domain_hi)
    outside = np.any((pos < lo) | (pos > hi), axis=1)
    if outside.any():
        i = int(np.argmax(outside))
        raise ValueError(
            f"{int(outside.sum())} particle(s) lie outside the domain {spec.domain_lo}..{spec.domain_hi}, "
            f"e.g. particle {i} at {pos[i].tolist()}; enlarge domain_lo/domain_hi or move the particles inside")


def validate_spacing(state, spec):
    """Raises if two particles are closer than ``OVERLAP_RATIO · l0``.

    A k-d tree query on the host (scipy's ``cKDTree``): no JAX operation, so checking a scene of a
    new particle count compiles nothing. (The neighbour list that made this check before compiled
    about fifty small programs for every new count: 3-7 s of a small scene's set-up.)
    """
    from scipy.spatial import cKDTree

    pos = np.asarray(state.position)
    exact = pos.astype(np.float64)
    limit = OVERLAP_RATIO * spec.l0
    pairs = cKDTree(exact).query_pairs(limit, output_type="ndarray")  # i < j, |r_ij| <= limit
    if len(pairs) == 0:
        return
    distance = np.linalg.norm(exact[pairs[:, 1]] - exact[pairs[:, 0]], axis=1)
    close = distance < limit
    if not close.any():
        return
    pairs, distance = pairs[close], distance[close]
    first = np.lexsort((pairs[:, 1], pairs[:, 0]))[0]  # the lowest-numbered pair, for a reproducible message
    (i, j), d = pairs[first], float(distance[first])
    raise ValueError(
        f"particles {int(i)} and {int(j)} overlap: {d:.3g} m apart at {pos[i].tolist()} and {pos[j].tolist()}, "
        f"less than {OVERLAP_RATIO} l0 = {limit:.3g} m; place particles on a lattice of "
        f"spacing l0 without duplicates")


def validate_time_step(dt, l0, speed_scale, nu=0.0, viscous=False):
    dt = float(dt)
    courant = speed_scale * dt / l0
    if courant > COURANT_INPUT_LIMIT:
        raise ValueError(
            f"dt={dt:g} s gives a Courant number u dt / l0 = {courant:.2f} at the scene's speed scale "
            f"u = {speed_scale:.3g} m/s, above the limit {COURANT_INPUT_LIMIT}; use dt <= "
            f"{COURANT_INPUT_LIMIT * l0 / speed_scale:.3g} s (0.2 l0/u = {0.2 * l0 / speed_scale:.3g} s is the default)")
    if viscous and nu > 0 and dt > 0.25 * l0**2 / nu:
        raise ValueError(
            f"dt={dt:g} s exceeds the explicit viscous limit 0.25 l0^2/nu = {0.25 * l0**2 / nu:.3g} s for nu={nu:g} "
            f"m^2/s; reduce dt")


def validate_kinds(kind, spec):
    from .state import DUMMY, FLUID, SOLID, WALL

    kind = np.asarray(kind)
    unknown = ~np.isin(kind, [FLUID, SOLID, WALL, DUMMY])
    if unknown.any():
        i = int(np.argmax(unknown))
        raise ValueError(f"particle {i} has kind {int(kind[i])}; kinds are FLUID=0, SOLID=1, WALL=2, DUMMY=3")
    n_dummy = int((kind == DUMMY).sum())
    if n_dummy != spec.n_dummy or (n_dummy and not np.all(kind[len(kind) - n_dummy:] == DUMMY)):
        raise ValueError(f"the {n_dummy} dummy particles must be stored last and spec.n_dummy must equal their "
                         f"count (got n_dummy={spec.n_dummy}); order particles as moving, walls, dummies")
    if spec.has_solid != bool((kind == SOLID).any()) or spec.has_fluid != bool((kind == FLUID).any()):
        raise ValueError(f"spec.has_fluid={spec.has_fluid} / has_solid={spec.has_solid} disagree with the particle "
                         f"kinds present; derive them from the scene")


def validate_scene(scene):
    """All construction-time checks of a scene (arrays, kinds, spacing, time step)."""
    state, spec, params = scene.state, scene.spec, scene.params
    validate_kinds(state.kind, spec)
    validate_state_arrays(state.position, state.velocity, spec)
    validate_spacing(state, spec)
    validate_time_step(params.dt, spec.l0, scene.info.get("speed_scale", 1.0), float(params.nu), spec.viscosity)
