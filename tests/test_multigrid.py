"""The aggregation-multigrid preconditioner of the pressure equation (jaxmps.multigrid)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmps
from jaxmps import multigrid as M
from jaxmps import pressure as P
from jaxmps.neighbors import make_neighbor_search, pair_geometry
from jaxmps.operators import pair_weights
from jaxmps.rollout import simulate
from jaxmps.spec import SolverSpec


def _system(preconditioner, dtype=jnp.float64, n_side=40, seed=0):
    """A disordered square of water whose top three rows are Dirichlet (free surface)."""
    l0 = 0.01
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(*[np.arange(n_side) * l0] * 2, indexing="ij"), -1).reshape(-1, 2)
    pos = g + rng.normal(scale=0.1 * l0, size=g.shape) + 2 * l0
    spec = SolverSpec(dim=2, l0=l0, domain_lo=(0.0, 0.0), domain_hi=((n_side + 4) * l0,) * 2,
                      cg_preconditioner=preconditioner)
    pos = jnp.asarray(pos, dtype)
    nbrs = make_neighbor_search(spec).allocate(pos)
    geom = pair_geometry(pos, nbrs.idx, far=1.0)
    w = pair_weights(geom, spec.re_laplacian * l0)
    unknown = jnp.asarray(g[:, 1] < (n_side - 3) * l0)
    system = P.build_system(spec, geom, w, unknown, jnp.asarray(1000.0, dtype), jnp.asarray(1e-3, dtype),
                            position=pos)
    return spec, system, unknown, pos


def _dense(fn, n, dtype, block=64):
    """The ``[n, n]`` matrix of the linear map ``fn`` (``[n] -> [n]``), ``block`` columns at a time through
    one compiled, vmapped program (eager calls, one per column, took minutes)."""
    columns = jax.jit(jax.vmap(fn))
    eye = np.eye(-(-n // block) * block, n, dtype=dtype)
    return np.concatenate([np.asarray(columns(jnp.asarray(eye[i:i + block]))) for i in range(0, len(eye), block)])[:n].T


def test_coarse_operators_are_galerkin_products(x64):
    spec, system, unknown, pos = _system("multigrid")
    hierarchy = P.pressure_hierarchy(spec)
    assert len(hierarchy.shapes) >= 2, hierarchy
    n = pos.shape[0]
    a = _dense(lambda v: P.apply(system, v), n, jnp.float64)
    known = np.asarray(unknown)
    a = a[np.ix_(known, known)]
    # P: particle -> its cell of 4 l0 (row-major flat index), unknown rows only
    cell = np.floor(np.asarray(pos)[known] / hierarchy.cell).astype(int)
    flat = np.ravel_multi_index(tuple(cell.T), hierarchy.shapes[0])
    p1 = np.zeros((known.sum(), np.prod(hierarchy.shapes[0])))
    p1[np.arange(known.sum()), flat] = 1.0
    a1 = p1.T @ a @ p1
    mg = system.multigrid
    np.testing.assert_allclose(np.asarray(M._dense(mg.stencils[0], hierarchy.reaches[0])), a1,
                               rtol=0, atol=1e-9 * np.abs(a1).max())
    # the next level pairs cells: (i, j) -> (i // 2, j // 2)
    shape0, shape1 = hierarchy.shapes[0], hierarchy.shapes[1]
    ij = np.stack(np.unravel_index(np.arange(np.prod(shape0)), shape0), -1)
    p2 = np.zeros((np.prod(shape0), np.prod(shape1)))
    p2[np.arange(np.prod(shape0)), np.ravel_multi_index(tuple((ij // 2).T), shape1)] = 1.0
    a2 = p2.T @ a1 @ p2
    if len(hierarchy.shapes) == 2:
        dense2 = np.linalg.inv(np.asarray(mg.coarsest_inverse))
        filled = np.diag(a2) > 0
        a2 = np.where(np.outer(filled, filled), a2, np.eye(len(a2)))
        np.testing.assert_allclose(dense2, a2, rtol=0, atol=1e-8 * np.abs(a2).max())
    else:
        np.testing.assert_allclose(np.asarray(M._dense(mg.stencils[1], hierarchy.reaches[1])), a2,
                                   rtol=0, atol=1e-9 * np.abs(a2).max())


def test_preconditioner_is_symmetric_positive_definite(x64):
    spec, system, unknown, pos = _system("multigrid", n_side=24)
    known = np.asarray(unknown)
    m = _dense(P.preconditioner(spec, system), pos.shape[0], jnp.float64)[np.ix_(known, known)]
    np.testing.assert_allclose(m, m.T, rtol=0, atol=1e-10 * np.abs(m).max())
    assert np.linalg.eigvalsh(m).min() > 0


def _iterations(preconditioner, n_side, tol=1e-5):
    spec, system, unknown, pos = _system(preconditioner, jnp.float32, n_side=n_side)
    b = jnp.where(unknown, 1.0, 0.0)
    return int(P.solve(spec, tol, 4000, system, b, jnp.zeros_like(b))[1])


def test_multigrid_iterations_stay_flat_as_the_resolution_doubles():
    """Jacobi's iterations grow like the particles across the domain; the multigrid's must not."""
    sides = (20, 40, 80)
    jacobi = [_iterations("jacobi", n) for n in sides]
    multigrid = [_iterations("multigrid", n) for n in sides]
    # measured: Jacobi 37, 75, 152 (doubles with the side); multigrid 23, 28, 35
    assert jacobi[2] > 3 * jacobi[0], jacobi
    assert multigrid[2] < 1.8 * multigrid[0], multigrid
    assert multigrid[2] < jacobi[2] / 3, (multigrid, jacobi)


@pytest.mark.parametrize("dtype,tol", [(jnp.float32, 1e-5), (jnp.float64, 1e-10)])
def test_multigrid_cg_reaches_the_jacobi_solution_in_fewer_iterations(dtype, tol):
    with jax.enable_x64(dtype == jnp.float64):
        results = {}
        for pre in ("jacobi", "multigrid"):
            spec, system, unknown, pos = _system(pre, dtype)
            # a smooth source, as the pressure equation sees (the hardest case for Jacobi)
            b = jnp.where(unknown, jnp.ones(unknown.shape, dtype), 0.0)
            x, iterations, rel = P.solve(spec, tol, 2000, system, b, jnp.zeros_like(b))
            assert x.dtype == dtype
            results[pre] = (np.asarray(x, np.float64), int(iterations), float(rel))
        x_j, it_j, _ = results["jacobi"]
        x_m, it_m, rel_m = results["multigrid"]
        assert rel_m <= 2 * tol
        np.testing.assert_allclose(x_m, x_j, rtol=0, atol=20 * tol * np.abs(x_j).max())
        assert it_m < 0.75 * it_j, (it_m, it_j)


def test_dam_break_with_multigrid_follows_the_jacobi_run(x64):
    """The preconditioner changes how fast CG converges, not the flow (to the CG tolerance).

    Over the first 0.05 s (61 steps), before the flow amplifies differences: measured, the two runs are
    2.5e-13 m apart at step 60; from step 70 on any difference grows ~10x per 10 steps (1e-12 m at 80,
    1e-9 m at 100, 1.5e-8 to 4e-7 m at 120 depending on round-off elsewhere in the step), so a
    comparison at 0.1 s measured that growth rather than the solve.
    """
    finals = {}
    for pre in ("jacobi", "multigrid"):
        scene = jaxmps.build_scene("dam-break", l0=0.01, dtype=jnp.float64, cg_preconditioner=pre, cg_tol=1e-10)
        result = simulate(scene, t_end=0.05, progress=False)
        finals[pre] = (np.asarray(result.state.position), result)
    l0 = 0.01
    np.testing.assert_allclose(finals["multigrid"][0], finals["jacobi"][0], rtol=0, atol=1e-8 * l0)
    it_j = np.mean(finals["jacobi"][1].diagnostics["cg_iterations_mean"])
    it_m = np.mean(finals["multigrid"][1].diagnostics["cg_iterations_mean"])
    assert it_m < 0.75 * it_j, (it_m, it_j)


def test_an_unknown_preconditioner_is_refused_with_the_choices():
    with pytest.raises(ValueError, match="cg_preconditioner.*jacobi.*multigrid"):
        SolverSpec(dim=2, l0=0.01, domain_lo=(0.0, 0.0), domain_hi=(1.0, 1.0), cg_preconditioner="ilu")


def test_multigrid_in_three_dimensions_is_spd_and_converges(x64):
    l0 = 0.01
    n_side = 12
    rng = np.random.default_rng(1)
    g = np.stack(np.meshgrid(*[np.arange(n_side) * l0] * 3, indexing="ij"), -1).reshape(-1, 3)
    pos = jnp.asarray(g + rng.normal(scale=0.1 * l0, size=g.shape) + 2 * l0)
    unknown = jnp.asarray(g[:, 2] < (n_side - 2) * l0)
    iterations = {}
    for pre in ("jacobi", "multigrid"):
        spec = SolverSpec(dim=3, l0=l0, domain_lo=(0.0,) * 3, domain_hi=((n_side + 4) * l0,) * 3,
                          cg_preconditioner=pre)
        geom = pair_geometry(pos, make_neighbor_search(spec).allocate(pos).idx, far=1.0)
        w = pair_weights(geom, spec.re_laplacian * l0)
        system = P.build_system(spec, geom, w, unknown, jnp.asarray(1000.0), jnp.asarray(1e-3), position=pos)
        b = jnp.where(unknown, 1.0, 0.0)
        x, iterations[pre], rel = P.solve(spec, 1e-10, 1000, system, b, jnp.zeros_like(b))
        assert float(rel) <= 1e-10
    probe = jnp.where(unknown, jnp.asarray(rng.normal(size=unknown.shape)), 0.0)
    other = jnp.where(unknown, jnp.asarray(rng.normal(size=unknown.shape)), 0.0)
    m = P.preconditioner(spec, system)
    # symmetric (u·Mv = v·Mu) and positive on random probes
    np.testing.assert_allclose(float(jnp.vdot(other, m(probe))), float(jnp.vdot(probe, m(other))), rtol=1e-10)
    assert float(jnp.vdot(probe, m(probe))) > 0
    assert int(iterations["multigrid"]) < int(iterations["jacobi"]), iterations


def test_auto_preconditioner_uses_multigrid_only_for_large_systems():
    small = _system("auto", jnp.float32, n_side=20)[1]  # 400 rows
    large = _system("auto", jnp.float32, n_side=50)[1]  # 2,500 rows
    assert small.multigrid is None and large.multigrid is not None
    assert P.MULTIGRID_MIN_ROWS == 2000


def test_multigrid_without_positions_says_what_to_pass():
    spec, geom_system, unknown, pos = _system("jacobi", jnp.float32, n_side=10)
    spec = spec.replace(cg_preconditioner="multigrid")
    nbrs = make_neighbor_search(spec).allocate(pos)
    geom = pair_geometry(pos, nbrs.idx, far=1.0)
    w = pair_weights(geom, spec.re_laplacian * spec.l0)
    with pytest.raises(ValueError, match="position=.*cg_preconditioner='jacobi'"):
        P.build_system(spec, geom, w, unknown, jnp.asarray(1000.0), jnp.asarray(1e-3))


def test_multigrid_solve_vmaps_over_sources_and_systems():
    """A sweep batches whole systems (one per member): the hierarchy must batch with them."""
    spec, system, unknown, pos = _system("multigrid", jnp.float32, n_side=40)
    b = jnp.where(unknown, 1.0, 0.0)
    scales = jnp.asarray([0.5, 1.0, 2.0])
    systems = jax.tree_util.tree_map(lambda a: jnp.stack([a] * 3), system)
    systems = P.PressureSystem(idx=systems.idx, off=systems.off * scales[:, None, None],
                               diagonal=systems.diagonal * scales[:, None], multigrid=systems.multigrid)
    solve = lambda s, rhs: P.solve(spec, 1e-5, 500, s, rhs, jnp.zeros_like(rhs))
    batched, iterations, rel = jax.vmap(solve)(systems, jnp.stack([b] * 3))
    for m in range(3):
        # the coarse levels were stacked unscaled: a different, still SPD preconditioner per member,
        # and each member converges to its own solution, A_m = scale_m A
        one = jax.tree_util.tree_map(lambda a: a[m], systems)
        x, _, _ = solve(one, b)
        assert float(rel[m]) <= 1.5e-5
        np.testing.assert_allclose(np.asarray(batched[m]), np.asarray(x), rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(np.asarray(batched[m]) * float(scales[m]), np.asarray(batched[1]),
                                   rtol=1e-3, atol=1e-6)
