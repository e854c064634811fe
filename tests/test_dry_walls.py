import jax
import jax.numpy as jnp
import numpy as np

import jaxmps
from jaxmps.neighbors import make_neighbor_search, pair_geometry
from jaxmps.physics.dry_walls import DRY_MARGIN, hide_dry_walls


def test_walls_above_the_water_are_hidden_from_the_fluid_only():
    """In still water, a fluid particle's wall neighbours more than half a spacing above the highest fluid
    particle it sees are hidden; the walls beside and below the water stay seen, and the walls' own
    neighbourhoods are unchanged."""
    scene = jaxmps.build_scene("hydrostatic", l0=0.02, width=0.2, height=0.2, lattice="hexagonal")
    l0, far = scene.spec.l0, 10.0
    pos = scene.state.position
    kind = np.asarray(scene.state.kind)
    search = make_neighbor_search(scene.spec)
    rows = len(kind) - scene.spec.n_dummy
    geom = pair_geometry(pos, search.allocate(pos).idx, far, rows)
    static = jnp.asarray((kind == jaxmps.WALL) | (kind == jaxmps.DUMMY))
    fluid = jnp.asarray(kind == jaxmps.FLUID)
    hidden_geom = hide_dry_walls(geom, pos, static, fluid, fluid[:rows], l0, far)
    valid, kept = np.asarray(geom.valid), np.asarray(hidden_geom.valid)
    idx = np.asarray(geom.idx)
    y = np.asarray(pos)[:, -1]
    top = y[kind == jaxmps.FLUID].max()
    hidden = valid & ~kept
    assert hidden.any()
    assert np.all(np.isin(kind[idx[hidden]], [jaxmps.WALL, jaxmps.DUMMY]))  # only static neighbours
    assert np.all(kind[:rows][hidden.any(axis=1)] == jaxmps.FLUID)  # only fluid rows lose any
    assert np.all(y[idx[hidden]] > top + DRY_MARGIN * l0 - 1e-6)  # only above the water
    # every static neighbour at or below the water line is still seen
    seen_static = valid & np.isin(kind[idx], [jaxmps.WALL, jaxmps.DUMMY]) & (y[idx] <= top + 1e-6)
    assert np.all(kept[seen_static])
    assert np.all(np.asarray(hidden_geom.distance)[hidden] == far)


def test_hide_dry_walls_is_traced_only_where_set():
    from jaxmps.physics import traced_terms
    from jaxmps.step import make_step

    for setting, expected in ((False, 0), (True, 1)):
        scene = jaxmps.build_scene("hydrostatic", l0=0.02, width=0.1, height=0.1, hide_dry_walls=setting)
        before = traced_terms["dry_walls"]
        search = make_neighbor_search(scene.spec)
        step = make_step(scene.spec, search)
        jax.eval_shape(step, scene.state, search.allocate(scene.state.position), scene.params)
        assert traced_terms["dry_walls"] - before == expected
