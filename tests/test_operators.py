import jax.numpy as jnp
import numpy as np
import pytest

from jaxmps import geometry
from jaxmps.kernels import lattice_constants
from jaxmps.neighbors import make_neighbor_search, pair_geometry
from jaxmps.operators import divergence, gradient, laplacian, neighborhood_min, pair_weights
from jaxmps.spec import SolverSpec


def _lattice(dim, l0=0.01, cells=12):
    pos = geometry.block((0.0,) * dim, (cells * l0,) * dim, l0)
    spec = SolverSpec(dim=dim, l0=l0, domain_lo=(-l0,) * dim, domain_hi=((cells + 1) * l0,) * dim)
    nbrs = make_neighbor_search(spec).allocate(jnp.asarray(pos, jnp.float32))
    geom = pair_geometry(jnp.asarray(pos, jnp.float32), nbrs.idx, far=1.0)
    centre = np.full(dim, cells * l0 / 2)
    interior = np.all(np.abs(pos - centre) < (cells / 2 - 4) * l0, axis=1)
    return spec, pos, geom, interior


@pytest.mark.parametrize("dim", [2, 3])
def test_gradient_of_linear_field_is_exact_in_interior(dim):
    spec, pos, geom, interior = _lattice(dim)
    a = np.arange(1, dim + 1, dtype=float)
    phi = jnp.asarray(pos @ a + 3.0, jnp.float32)
    w = pair_weights(geom, spec.re_gradient * spec.l0)
    g = np.asarray(gradient(phi, geom, w, spec.n0_gradient))
    np.testing.assert_allclose(g[interior], np.broadcast_to(a, g[interior].shape), rtol=1e-3)


@pytest.mark.parametrize("dim", [2, 3])
def test_laplacian_of_quadratic_field_is_exact_in_interior(dim):
    spec, pos, geom, interior = _lattice(dim)
    phi = jnp.asarray(np.sum(pos**2, axis=1), jnp.float32)
    w = pair_weights(geom, spec.re_laplacian * spec.l0)
    lap = np.asarray(laplacian(phi, geom, w, spec.n0_laplacian, spec.lambda_laplacian))
    np.testing.assert_allclose(lap[interior], 2.0 * dim, rtol=2e-3)


@pytest.mark.parametrize("dim", [2, 3])
def test_divergence_of_linear_field_is_exact_in_interior(dim):
    spec, pos, geom, interior = _lattice(dim)
    u = jnp.asarray(pos * np.arange(1, dim + 1), jnp.float32)  # div = 1 + 2 (+ 3)
    w = pair_weights(geom, spec.re_gradient * spec.l0)
    div = np.asarray(divergence(u, geom, w, spec.n0_gradient))
    np.testing.assert_allclose(div[interior], dim * (dim + 1) / 2, rtol=1e-3)


def test_neighborhood_min_and_repulsive_gradient():
    spec, pos, geom, interior = _lattice(2)
    rng = np.random.default_rng(0)
    p = jnp.asarray(rng.uniform(0, 1, len(pos)), jnp.float32)
    w = pair_weights(geom, spec.re_gradient * spec.l0)
    pmin = np.asarray(neighborhood_min(p, geom, w))
    idx, ww = np.asarray(geom.idx), np.asarray(w)
    for i in np.nonzero(interior)[0][:20]:
        expected = min(float(p[i]), float(np.min(np.asarray(p)[idx[i][ww[i] > 0]])))
        assert pmin[i] == pytest.approx(expected)
    # With the minimum subtracted, every pair term pushes i away from j.
    assert np.all(pmin <= np.asarray(p))


@pytest.mark.parametrize("dim", [2, 3])
def test_corrected_gradient_is_exact_for_linear_fields_everywhere(dim):
    """The corrective matrix (closed-form inverse) equals numpy's inverse of the moment matrix, and
    makes the gradient of a linear field exact on a jittered cloud, faces and edges of the block
    included (its corners fall below the determinant floor and keep the identity)."""
    from jaxmps.operators import gradient_correction_matrix

    spec, pos, _, _ = _lattice(dim, cells=8)
    rng = np.random.default_rng(dim)
    jittered = jnp.asarray(pos + rng.uniform(-0.15, 0.15, pos.shape) * spec.l0, jnp.float32)
    nbrs = make_neighbor_search(spec).allocate(jittered)
    geom = pair_geometry(jittered, nbrs.idx, far=1.0)
    w = pair_weights(geom, spec.re_gradient * spec.l0)
    correction = np.asarray(gradient_correction_matrix(geom, w, spec.n0_gradient))
    disp, ww, dist = (np.asarray(a, np.float64) for a in (geom.displacement, w, geom.distance))
    coef = np.where(ww > 0, ww / np.maximum(dist, 1e-30) ** 2, 0.0) * dim / spec.n0_gradient
    moment = np.einsum("nk,nkd,nke->nde", coef, disp, disp)
    ok = np.linalg.det(moment) > 0.2  # below, the identity (corners of the block, next test)
    assert ok.mean() > 0.8
    np.testing.assert_allclose(correction[ok], np.linalg.inv(moment[ok]), rtol=2e-3, atol=2e-3)
    np.testing.assert_array_equal(correction[~ok], np.broadcast_to(np.eye(dim), correction[~ok].shape))
    a = np.arange(1, dim + 1, dtype=float)
    phi = jnp.asarray(np.asarray(jittered) @ a - 1.0, jnp.float32)
    g = np.einsum("nde,ne->nd", correction, np.asarray(gradient(phi, geom, w, spec.n0_gradient)))[ok]
    np.testing.assert_allclose(g, np.broadcast_to(a, g.shape), rtol=2e-3, atol=2e-3 * dim)


def test_correction_matrix_is_the_identity_where_the_moment_matrix_is_singular():
    """An isolated pair (a one-dimensional neighbourhood) gets the identity, never inf or NaN."""
    from jaxmps.operators import gradient_correction_matrix

    l0 = 0.01
    spec = SolverSpec(dim=2, l0=l0, domain_lo=(-l0, -l0), domain_hi=(0.2, 0.2))
    pos = jnp.asarray([[0.05, 0.05], [0.05 + l0, 0.05], [0.15, 0.15]], jnp.float32)
    nbrs = make_neighbor_search(spec).allocate(pos)
    geom = pair_geometry(pos, nbrs.idx, far=1.0)
    c = np.asarray(gradient_correction_matrix(geom, pair_weights(geom, spec.re_gradient * l0), spec.n0_gradient))
    np.testing.assert_array_equal(c, np.broadcast_to(np.eye(2), c.shape))
