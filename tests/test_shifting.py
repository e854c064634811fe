"""Particle shifting (jaxmps.physics.shifting): zero on a lattice, restoring off it, tangential at the surface."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmps
from jaxmps import geometry, physics
from jaxmps.neighbors import make_neighbor_search, pair_geometry
from jaxmps.operators import pair_weights
from jaxmps.physics.shifting import MAX_SHIFT, shifting_displacement
from jaxmps.spec import SolverSpec

L0 = 0.01


def _shift(pos, strength=0.01, at_surface=None):
    dim = pos.shape[1]
    spec = SolverSpec(dim=dim, l0=L0, domain_lo=tuple(pos.min(0) - 4 * L0), domain_hi=tuple(pos.max(0) + 4 * L0))
    x = jnp.asarray(pos, jnp.float32)
    nbrs = make_neighbor_search(spec).allocate(x)
    geom = pair_geometry(x, nbrs.idx, far=1.0)
    if at_surface is None:
        at_surface = np.zeros(len(pos), bool)
    w_density = pair_weights(geom, spec.re_density * L0)
    w_surface = pair_weights(geom, spec.re_laplacian * L0)
    shift = shifting_displacement(geom, w_density, w_surface, jnp.asarray(at_surface), strength, spec.n0_density, L0)
    return np.asarray(shift)


def _interior(pos, margin):
    lo, hi = pos.min(0), pos.max(0)
    return np.all((pos > lo + margin * L0) & (pos < hi - margin * L0), axis=1)


@pytest.mark.parametrize("dim", [2, 3])
def test_shift_vanishes_on_a_perfect_lattice(dim):
    cells = 14 if dim == 2 else 9
    pos = geometry.block((0.0,) * dim, (cells * L0,) * dim, L0)
    shift = _shift(pos)
    inside = _interior(pos, 2.5)
    assert inside.sum() > 10
    assert np.abs(shift[inside]).max() < 1e-5 * L0


@pytest.mark.parametrize("dim", [2, 3])
def test_shift_pushes_a_displaced_particle_back_towards_its_site(dim):
    cells = 14 if dim == 2 else 9
    pos = geometry.block((0.0,) * dim, (cells * L0,) * dim, L0)
    centre = np.argmin(np.linalg.norm(pos - pos.mean(0), axis=1))
    offset = np.zeros(dim)
    offset[0], offset[-1] = 0.2 * L0, 0.1 * L0
    pos = pos.copy()
    pos[centre] += offset
    shift = _shift(pos)[centre]
    cosine = shift @ -offset / (np.linalg.norm(shift) * np.linalg.norm(offset))
    assert cosine > 0.9, cosine
    # a restoring step, not an overshoot: a fraction of the offset
    assert 1e-3 < np.linalg.norm(shift) / np.linalg.norm(offset) < 0.5


def test_surface_rows_shift_only_along_the_surface():
    pos = geometry.block((0.0, 0.0), (20 * L0, 10 * L0), L0)
    top = pos[:, 1] > pos[:, 1].max() - 0.5 * L0
    centre = np.argmin(np.where(top, np.abs(pos[:, 0] - 10 * L0), np.inf))
    pos = pos.copy()
    pos[centre, 0] += 0.25 * L0
    pos[centre, 1] -= 0.1 * L0
    free = _shift(pos)
    surface = _shift(pos, at_surface=top)
    # without the surface treatment the one-sided neighbourhood pushes the particle out of the fluid
    assert free[centre, 1] > 1e-3 * L0
    # with it, the push out of the fluid is gone (the normal is the particle's own, tilted by its offset, so a
    # small inward part remains: measured -0.0007 l0 against +0.0051 l0) and the sideways part still points back
    assert abs(surface[centre, 1]) < 0.2 * free[centre, 1]
    assert surface[centre, 0] < -0.5 * abs(free[centre, 0])
    # an undisturbed top-row particle away from the disturbance does not move along the surface
    far_top = np.argmin(np.where(top, np.abs(pos[:, 0] - 4 * L0), np.inf))
    assert free[far_top, 1] > 1e-3 * L0  # the one-sided neighbourhood would lift it
    assert np.abs(surface[far_top]).max() < 1e-5 * L0


def test_shift_is_capped_for_overlapping_pairs():
    pos = geometry.block((0.0, 0.0), (12 * L0, 12 * L0), L0)
    centre = np.argmin(np.linalg.norm(pos - pos.mean(0), axis=1))
    pos = pos.copy()
    pos[centre, 0] += 0.95 * L0  # almost on top of its right neighbour
    shift = _shift(pos, strength=0.1)
    assert np.linalg.norm(shift, axis=1).max() <= MAX_SHIFT * L0 * (1 + 1e-5)
    assert np.linalg.norm(shift[centre]) > 0.5 * MAX_SHIFT * L0


def test_shifting_is_traced_only_for_fluid_scenes_that_ask_for_it():
    def traced(**options):
        physics.traced_terms.clear()
        scene = jaxmps.build_scene("dam-break", l0=0.02, width=0.1, height=0.2, tank_width=0.3, tank_height=0.3,
                                   **options)
        search = make_neighbor_search(scene.spec)
        nbrs = search.allocate(scene.state.position)
        jax.make_jaxpr(jaxmps.make_step(scene.spec, search))(scene.state, nbrs, scene.params)
        return physics.traced_terms["shifting"]

    assert traced() >= 1
    assert traced(shifting=0.0) == 0
    assert traced(material="solid") == 0


def test_bad_shifting_strength_is_rejected_with_its_range():
    for bad in (-0.01, 0.5, float("nan")):
        with pytest.raises(ValueError, match=r"SolverSpec.shifting=.*\[0, 0.1\]"):
            jaxmps.build_scene("hydrostatic", l0=0.02, width=0.1, height=0.1, shifting=bad)
