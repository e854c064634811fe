import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from jaxmps.neighbors import brute_force_pairs, make_neighbor_search, slot_min, slot_sum
from jaxmps.spec import SolverSpec


def _pairs_from_list(idx):
    idx = np.asarray(idx)
    n = idx.shape[0]
    return {(i, int(j)) for i in range(n) for j in idx[i] if j < n}


@pytest.mark.parametrize("dim,n", [(2, 300), (3, 300)])
def test_neighbor_list_equals_brute_force(dim, n):
    rng = np.random.default_rng(dim)
    l0 = 0.01
    spec = SolverSpec(dim=dim, l0=l0, domain_lo=(0.0,) * dim, domain_hi=(0.1,) * dim)
    pos = rng.uniform(0.0, 0.1, (n, dim)).astype(np.float32)
    search = make_neighbor_search(spec)
    nbrs = search.allocate(pos)
    found = _pairs_from_list(nbrs.idx)
    truth = brute_force_pairs(pos, spec.cutoff)
    # Every true pair is in the list (the list may hold more, up to the skin).
    assert truth <= found
    within_skin = brute_force_pairs(pos, spec.cutoff + spec.neighbor_skin * l0 * 1.001)
    assert found <= within_skin


def test_particles_outside_the_box_keep_their_neighbours():
    # Two clusters: one inside, one that splashed above the domain: pairs among the
    # escaped particles must still be found (positions are projected, never wrapped).
    l0 = 0.01
    spec = SolverSpec(dim=2, l0=l0, domain_lo=(0.0, 0.0), domain_hi=(0.2, 0.2))
    rng = np.random.default_rng(1)
    inside = rng.uniform(0.02, 0.18, (100, 2))
    outside = rng.uniform(0.0, 0.05, (40, 2)) + np.array([0.05, 0.25])
    pos = np.concatenate([inside, outside]).astype(np.float32)
    nbrs = make_neighbor_search(spec).allocate(pos)
    assert brute_force_pairs(pos, spec.cutoff) <= _pairs_from_list(nbrs.idx)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000), moves=st.floats(0.0, 0.25))
def test_update_after_moves_within_skin_still_covers(seed, moves):
    rng = np.random.default_rng(seed)
    l0 = 0.01
    spec = SolverSpec(dim=2, l0=l0, domain_lo=(0.0, 0.0), domain_hi=(0.15, 0.15))
    pos = rng.uniform(0.0, 0.15, (150, 2)).astype(np.float32)
    search = make_neighbor_search(spec)
    nbrs = search.allocate(pos)
    step = rng.normal(size=pos.shape) * moves * l0
    new = np.clip(pos + step, 0, 0.15).astype(np.float32)
    nbrs = search.update(new, nbrs)
    assert brute_force_pairs(new, spec.cutoff) <= _pairs_from_list(nbrs.idx)


def _cloud_spec(dim, n_dummy=0):
    # A box of at least three cells a side, so jax-md keeps a cell list (smaller boxes search all pairs).
    side = {2: 0.3, 3: 0.2}[dim]
    return SolverSpec(dim=dim, l0=0.01, domain_lo=(0.0,) * dim, domain_hi=(side,) * dim, n_dummy=n_dummy), side


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("n_dummy", [0, 150])
@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 10_000), moves=st.sampled_from([0.1, 0.5, 3.0]))
def test_coordinatewise_rebuild_equals_jax_md(dim, n_dummy, seed, moves):
    # The rebuild written one coordinate at a time must give jax-md's own list: the same slots in the
    # same order and the same overflow bits, whether nothing moved past half the skin (0.1 l0), the
    # list is rebuilt (0.5 l0), or the moves overflow it (3 l0 packs particles into corners). The
    # rows of trailing dummies (no equation reads them) are left empty by a rebuild.
    import jax

    spec, side = _cloud_spec(dim, n_dummy)
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0.0, side, ({2: 600, 3: 1500}[dim], dim)).astype(np.float32)
    rows = len(pos) - n_dummy
    ours, theirs = make_neighbor_search(spec), make_neighbor_search(spec, coordinatewise_rebuild=False)
    nbrs = ours.allocate(pos)
    assert nbrs.cell_list_fn is not None
    new = np.clip(pos + rng.normal(size=pos.shape) * moves * spec.l0, 0, side).astype(np.float32)
    if moves == 3.0:
        new = np.where(new > 0.5 * side, side, 0.0).astype(np.float32) * 0.9 + new * 0.1
    a = jax.jit(ours.update)(new, nbrs)
    b = jax.jit(theirs.update)(new, nbrs)
    np.testing.assert_array_equal(np.asarray(a.idx[:rows]), np.asarray(b.idx[:rows]))
    rebuilt = not np.array_equal(np.asarray(a.reference_position), np.asarray(nbrs.reference_position))
    if rebuilt and n_dummy:
        assert (np.asarray(a.idx[rows:]) == len(pos)).all()
    else:
        np.testing.assert_array_equal(np.asarray(a.idx[rows:]), np.asarray(b.idx[rows:]))
    assert int(a.error.code) == int(b.error.code)
    assert bool(a.did_buffer_overflow) == (moves == 3.0)
    if moves != 3.0:
        truth = {(i, j) for i, j in brute_force_pairs(new, spec.cutoff) if i < rows}
        assert truth <= _pairs_from_list(a.idx)


def test_coordinatewise_rebuild_under_vmap_rebuilds_each_member_as_alone():
    import jax

    spec, side = _cloud_spec(2)
    rng = np.random.default_rng(3)
    pos = rng.uniform(0.0, side, (600, 2)).astype(np.float32)
    search = make_neighbor_search(spec)
    nbrs = search.allocate(pos)
    moved = np.stack([pos, np.clip(pos + rng.normal(size=pos.shape) * 0.5 * spec.l0, 0, side)]).astype(np.float32)
    batched = jax.tree.map(lambda x: np.stack([x, x]) if hasattr(x, "shape") else x, nbrs)
    out = jax.jit(jax.vmap(lambda p, nb: search.update(p, nb, axis_name="b"), axis_name="b"))(moved, batched)
    for m in range(2):
        alone = jax.jit(search.update)(moved[m], nbrs)
        np.testing.assert_array_equal(np.asarray(out.idx[m]), np.asarray(alone.idx))


@settings(max_examples=25, deadline=None)
@given(k=st.integers(1, 70), seed=st.integers(0, 10_000))
def test_slot_sum_and_min_equal_numpy_with_both_derivatives(k, seed):
    """The column-blocked slot sum is the row sum for every slot count (blocks, remainder), its forward and
    reverse derivatives are the row sum's, and the slot minimum is the row minimum."""
    import jax
    import jax.numpy as jnp

    rng = np.random.default_rng(seed)
    x = jnp.asarray(rng.normal(size=(7, k)), jnp.float32)
    t = jnp.asarray(rng.normal(size=(7, k)), jnp.float32)
    np.testing.assert_allclose(slot_sum(x), np.asarray(x, np.float64).sum(1), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(slot_sum(x, read_by_neighbours=True), np.asarray(x, np.float64).sum(1), rtol=1e-5,
                               atol=1e-5)
    np.testing.assert_array_equal(slot_min(x), np.asarray(x).min(1))
    np.testing.assert_array_equal(slot_min(x, read_by_neighbours=True), np.asarray(x).min(1))
    counts = jnp.asarray(rng.integers(0, 2, (7, k)), jnp.int32)
    np.testing.assert_array_equal(slot_sum(counts), np.asarray(counts).sum(1))
    _, tangent = jax.jvp(slot_sum, (x,), (t,))
    np.testing.assert_allclose(tangent, np.asarray(t, np.float64).sum(1), rtol=1e-5, atol=1e-5)
    weights = jnp.asarray(rng.normal(size=7), jnp.float32)
    cotangent = jax.grad(lambda y: jnp.sum(weights * slot_sum(y)))(x)
    np.testing.assert_allclose(cotangent, np.broadcast_to(np.asarray(weights)[:, None], (7, k)), rtol=1e-6)
