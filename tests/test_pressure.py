import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from jaxmps import pressure as P
from jaxmps.neighbors import make_neighbor_search, pair_geometry
from jaxmps.operators import pair_weights
from jaxmps.spec import SolverSpec


def _system(dtype=jnp.float32, n_side=10, seed=0, preconditioner="auto"):
    l0 = 0.01
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(*[np.arange(n_side) * l0] * 2, indexing="ij"), -1).reshape(-1, 2)
    pos = (g + rng.normal(scale=0.1 * l0, size=g.shape) + 2 * l0).astype(np.float64)
    spec = SolverSpec(dim=2, l0=l0, domain_lo=(0.0, 0.0), domain_hi=((n_side + 4) * l0,) * 2,
                      cg_preconditioner=preconditioner)
    pos = jnp.asarray(pos, dtype)
    nbrs = make_neighbor_search(spec).allocate(pos)
    geom = pair_geometry(pos, nbrs.idx, far=1.0)
    w = pair_weights(geom, spec.re_laplacian * l0)
    unknown = jnp.asarray(rng.uniform(size=len(pos)) > 0.2)
    system = P.build_system(spec, geom, w, unknown, jnp.asarray(1000.0, dtype), jnp.asarray(1e-3, dtype),
                            position=pos)
    return spec, geom, w, unknown, system


def _dense(system):
    n = system.diagonal.shape[0]
    return np.stack([np.asarray(P.apply(system, jnp.eye(n, dtype=system.diagonal.dtype)[i])) for i in range(n)], 1)


def test_matrix_free_operator_is_symmetric_positive_definite(x64):
    _, _, _, unknown, system = _system(jnp.float64)
    A = _dense(system)
    np.testing.assert_allclose(A, A.T, atol=1e-9 * np.abs(A).max())
    assert np.linalg.eigvalsh(A).min() > 0


@pytest.mark.parametrize("dtype,tol", [(jnp.float32, 1e-5), (jnp.float64, 1e-10)])
def test_cg_solves_to_tolerance(dtype, tol):
    with jax.enable_x64(dtype == jnp.float64):
        spec, _, _, unknown, system = _system(dtype)
        rng = np.random.default_rng(3)
        b = jnp.where(unknown, jnp.asarray(rng.normal(size=unknown.shape), dtype), 0.0)
        x, iters, rel = P.solve(spec, tol, 500, system, b, jnp.zeros_like(b))
        assert x.dtype == dtype
        x_ref = np.linalg.solve(_dense(system).astype(np.float64), np.asarray(b, np.float64))
        assert float(rel) <= tol * 1.0001 or dtype == jnp.float32  # float32 may stall just above
        np.testing.assert_allclose(np.asarray(x), x_ref, rtol=0, atol=50 * tol * np.abs(x_ref).max())
        assert 0 < int(iters) < 500


def test_warm_start_needs_fewer_iterations():
    spec, _, _, unknown, system = _system()
    b = jnp.where(unknown, 1.0, 0.0)
    x, it_cold, _ = P.solve(spec, 1e-5, 500, system, b, jnp.zeros_like(b))
    _, it_warm, _ = P.solve(spec, 1e-5, 500, system, b * 1.01, x)
    assert int(it_warm) < int(it_cold)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_cg_does_not_take_a_rising_residual_for_a_stall(dtype):
    """A cold start on 80 x 80 particles: CG's residual climbs for over 40 iterations before it
    falls. The stall test once stopped it there, at a relative residual of 1.96."""
    with jax.enable_x64(dtype == jnp.float64):
        spec, _, _, unknown, system = _system(dtype, n_side=80)
        b = jnp.where(unknown, 1.0, 0.0).astype(dtype)
        x, iterations, rel = P.solve(spec, 1e-5, 2000, system, b, jnp.zeros_like(b))
        assert float(rel) <= 1e-5, (int(iterations), float(rel))
        residual = np.asarray(b, np.float64) - np.asarray(P.apply(system, x), np.float64)
        assert np.linalg.norm(residual) <= 2e-5 * np.linalg.norm(np.asarray(b, np.float64))


@pytest.mark.parametrize("preconditioner", ["jacobi", "multigrid"])
def test_solve_derivatives_are_implicit_and_correct(x64, preconditioner):
    spec, geom, w, unknown, system = _system(jnp.float64, n_side=12, preconditioner=preconditioner)
    assert (system.multigrid is not None) == (preconditioner == "multigrid")
    b = jnp.where(unknown, 1.0, 0.0)

    def f(scale_w, scale_b):
        s = P.PressureSystem(idx=system.idx, off=system.off * scale_w, diagonal=system.diagonal * scale_w,
                             multigrid=system.multigrid)
        x, _, _ = P.solve(spec, 1e-12, 500, s, b * scale_b, jnp.zeros_like(b))
        return jnp.sum(x**2)

    check_grads(f, (1.3, 0.7), order=1, modes=("fwd", "rev"), atol=1e-6, rtol=1e-5)


def test_free_surface_needs_both_tests():
    spec = SolverSpec(dim=2, l0=0.01, domain_lo=(0.0, 0.0), domain_hi=(1.0, 1.0))
    n0, count0 = spec.n0_density, spec.count0_density
    n_star = jnp.asarray([0.9 * n0, 0.9 * n0, n0])
    count = jnp.asarray([6, count0, 6])
    np.testing.assert_array_equal(np.asarray(P.free_surface(n_star, count, spec)), [True, False, False])


def test_tangent_tolerance_changes_only_the_derivative_solve(x64):
    """``cg_tangent_tol`` loosens the derivative solve alone: the primal solution is the same bit for bit,
    the tangent differs, and stays close to the tight one; an out-of-range value is refused."""
    import dataclasses

    spec, geom, w, unknown, system = _system(jnp.float64, n_side=12, preconditioner="jacobi")
    b = jnp.where(unknown, 1.0, 0.0)

    def solution(spec_used, scale):
        s = P.PressureSystem(idx=system.idx, off=system.off * scale, diagonal=system.diagonal * scale,
                             multigrid=None)
        return P.solve(spec_used, 1e-12, 500, s, b, jnp.zeros_like(b))[0]

    tight = jax.jvp(lambda a: solution(spec, a), (1.3,), (1.0,))
    loose = jax.jvp(lambda a: solution(dataclasses.replace(spec, cg_tangent_tol=1e-2), a), (1.3,), (1.0,))
    np.testing.assert_array_equal(np.asarray(tight[0]), np.asarray(loose[0]))
    difference = np.linalg.norm(np.asarray(tight[1] - loose[1])) / np.linalg.norm(np.asarray(tight[1]))
    assert 1e-9 < difference < 0.05, difference
    with pytest.raises(ValueError, match="cg_tangent_tol"):
        dataclasses.replace(spec, cg_tangent_tol=1.5)


def test_density_term_relaxation_time_replaces_the_per_step_gamma():
    """``source_time`` τ makes the mixed source's density term ρ/τ² δn/n0 at any dt: the per-step
    ``source_gamma`` = (dt/τ)² gives the same right-hand side, and at another dt the per-step form
    drifts from it by (dt/dt')² while the relaxation-time form does not move."""
    base = SolverSpec(dim=2, l0=0.01, domain_lo=(0.0, 0.0), domain_hi=(1.0, 1.0))
    rng = np.random.default_rng(3)
    n = jnp.asarray(base.n0_density * (1 + 0.03 * rng.standard_normal(50)))
    div = jnp.asarray(rng.standard_normal(50))
    timed = base.replace(source_time=0.01)
    for dt in (1e-3, 4e-4):
        per_step = base.replace(source_time=0.0, source_gamma=(dt / 0.01) ** 2)
        np.testing.assert_allclose(P.source_term(timed, 1000.0, dt, n, div), P.source_term(per_step, 1000.0, dt, n, div),
                                   rtol=1e-5)
    fixed_gamma = base.replace(source_time=0.0)  # γ = 0.01 at every dt
    density_only = lambda spec, dt: P.source_term(spec, 1000.0, dt, n, jnp.zeros_like(div))  # noqa: E731
    np.testing.assert_allclose(density_only(fixed_gamma, 5e-4), 4 * density_only(fixed_gamma, 1e-3), rtol=1e-5)
    np.testing.assert_allclose(density_only(timed, 5e-4), density_only(timed, 1e-3), rtol=1e-5)


def test_source_time_defaults_to_a_spacing_scaled_time_for_fluids_and_per_step_gamma_with_solids():
    fluid = SolverSpec(dim=2, l0=0.01, domain_lo=(0.0, 0.0), domain_hi=(1.0, 1.0))
    # 0.32 sqrt(l0 / 9.81 m/s²): 10.2 ms at 1 cm, 7.2 ms at 5 mm
    assert fluid.source_time is None and fluid.source_time_model == pytest.approx(0.010217, rel=1e-4)
    assert fluid.replace(l0=0.005).source_time_model == pytest.approx(0.0072245, rel=1e-4)
    solid = fluid.replace(has_fluid=False, has_solid=True)
    assert solid.source_time_model is None  # the per-step source_gamma every granular table was measured with
    assert solid.replace(source_time=0.02).source_time_model == 0.02
    assert fluid.replace(source_time=0.0).source_time_model is None
    for bad in (-1e-3, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="source_time"):
            fluid.replace(source_time=bad)


def test_surface_density_scale_is_checked():
    fluid = SolverSpec(dim=2, l0=0.01, domain_lo=(0.0, 0.0), domain_hi=(1.0, 1.0))
    assert fluid.surface_density_scale == 1.0
    for bad in (-0.1, 2.5, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="surface_density_scale"):
            fluid.replace(surface_density_scale=bad)


def test_surface_density_scale_acts_on_the_surface_rows_only():
    # 0.2 s of still water from the lattice, full term against the halved one: the source differs in the rows
    # with a virtual-particle deficit and nowhere else, so the pressure moves most at the surface.
    import dataclasses

    import jaxmps
    from jaxmps.rollout import simulate

    base = jaxmps.build_scene("hydrostatic", l0=0.02, width=0.2, height=0.2)
    runs = {}
    for scale in (1.0, 0.5):
        scene = dataclasses.replace(base, spec=base.spec.replace(surface_density_scale=scale))
        r = simulate(scene, t_end=0.2, frame_dt=0.1, progress=False)
        runs[scale] = r.frames["pressure"][-1]
    fluid = np.asarray(base.state.kind) == jaxmps.FLUID
    y = np.asarray(base.state.position)[fluid, 1]
    diff = np.abs(runs[1.0] - runs[0.5])[fluid]
    top, deep = y > y.max() - 1.5 * base.spec.l0, y < y.max() - 4.5 * base.spec.l0
    assert diff[top].mean() > 0 and diff[top].mean() > diff[deep].mean(), (diff[top].mean(), diff[deep].mean())


def _projection_system(dtype=jnp.float64, n_side=10, seed=0, positions=None):
    """A disordered block with its bottom two rows as walls (not moving) and a fifth of the rest
    on the surface (pressure fixed): the exact projection's operator on it."""
    l0 = 0.01
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(*[np.arange(n_side) * l0] * 2, indexing="ij"), -1).reshape(-1, 2)
    pos = g + rng.normal(scale=0.1 * l0, size=g.shape) + 2 * l0 if positions is None else positions
    spec = SolverSpec(dim=2, l0=l0, domain_lo=(0.0, 0.0), domain_hi=((n_side + 4) * l0,) * 2,
                      projection="exact", free_surface="dirichlet")
    pos = jnp.asarray(pos, dtype)
    nbrs = make_neighbor_search(spec).allocate(pos)
    geom = pair_geometry(pos, nbrs.idx, far=1.0)
    moving = jnp.asarray(g[:, 1] > 1.5 * l0)
    unknown = jnp.asarray(rng.uniform(size=len(pos)) > 0.2)
    system = P.build_projection_system(spec, geom, pair_weights(geom, spec.re_gradient * l0), moving, unknown,
                                       jnp.asarray(1000.0, dtype), jnp.asarray(1e-3, dtype))
    return spec, system, rng, np.asarray(pos)


def test_exact_projection_divergence_is_the_negative_adjoint_of_its_gradient(x64):
    # <G p, v> = -<p, D v> for every p and every v at rest on the rows that do not move; so A = -D G is
    # symmetric positive definite, its Jacobi diagonal is A's, and it equals a dense G assembled column by column
    _, system, rng, _ = _projection_system()
    n = system.diagonal.shape[0]
    p = jnp.asarray(rng.normal(size=n))
    v = jnp.where(system.moving[:, None], jnp.asarray(rng.normal(size=(n, 2))), 0.0)
    lhs = float(jnp.vdot(system.gradient(p), v))
    rhs = -float(jnp.vdot(p, system.divergence(v)))
    assert abs(lhs - rhs) < 1e-10 * abs(lhs) and abs(lhs) > 0
    A = np.asarray(jax.vmap(lambda e: P.apply(system, e))(jnp.eye(n))).T  # column i: A e_i
    np.testing.assert_allclose(A, A.T, atol=1e-9 * np.abs(A).max())
    assert np.linalg.eigvalsh(A).min() > 0
    np.testing.assert_allclose(np.diag(A), np.asarray(system.diagonal), rtol=1e-12)
    G = np.asarray(jax.vmap(system.gradient)(jnp.eye(n))).reshape(n, -1).T
    unknown = np.asarray(system.unknown)
    shift = float(system.shift)
    expected = G.T @ G + shift * np.eye(n)
    np.testing.assert_allclose(A[np.ix_(unknown, unknown)], expected[np.ix_(unknown, unknown)],
                               atol=1e-9 * np.abs(A).max())


@pytest.mark.parametrize("dtype,tol", [(jnp.float32, 1e-5), (jnp.float64, 1e-10)])
def test_exact_projection_leaves_the_target_divergence(dtype, tol):
    # after u = u* - dt/rho G p with (G^T G + shift) p = rho/dt (s - D u*), D u = s up to CG's tolerance and the
    # compressibility term (dt/rho) shift p
    with jax.enable_x64(dtype == jnp.float64):
        spec, system, rng, _ = _projection_system(dtype)
        n = system.diagonal.shape[0]
        rho, dt = 1000.0, 1e-3
        u_star = jnp.where(system.moving[:, None], jnp.asarray(rng.normal(scale=0.1, size=(n, 2)), dtype), 0.0)
        s = jnp.asarray(rng.normal(scale=1.0, size=n), dtype)
        b = jnp.where(system.unknown, rho / dt * (s - system.divergence(u_star)), 0.0)
        p, _, _ = P.solve(spec, tol, 2000, system, b, jnp.zeros_like(b))
        u = u_star - dt / rho * system.gradient(p)
        left = system.divergence(u) + dt / rho * system.shift * p
        unknown = np.asarray(system.unknown)
        scale = np.abs(np.asarray(s - system.divergence(u_star))[unknown]).max()
        err = np.abs(np.asarray(left - s)[unknown]).max()
        assert err < (300 if dtype == jnp.float32 else 10) * tol * scale, (err, scale)
        # the projection takes kinetic energy out where s = 0
        b0 = jnp.where(system.unknown, -rho / dt * system.divergence(u_star), 0.0)
        p0, _, _ = P.solve(spec, tol, 2000, system, b0, jnp.zeros_like(b0))
        u0 = u_star - dt / rho * system.gradient(p0)
        assert float(jnp.sum(u0**2)) < float(jnp.sum(u_star**2))


def test_exact_projection_solve_derivatives_are_implicit_and_correct(x64):
    # through the pair geometry (positions) and the right-hand side: the tangent of A comes from forward mode
    spec, system0, _, pos0 = _projection_system(n_side=8)
    moving, unknown = system0.moving, system0.unknown
    nbrs = make_neighbor_search(spec).allocate(jnp.asarray(pos0))
    direction = np.random.default_rng(5).normal(scale=0.02 * spec.l0, size=pos0.shape)

    def f(t, scale_b):
        pos = jnp.asarray(pos0) + t * direction
        geom = pair_geometry(pos, nbrs.idx, far=1.0)
        system = P.build_projection_system(spec, geom, pair_weights(geom, spec.re_gradient * spec.l0), moving,
                                           unknown, 1000.0, 1e-3)
        b = jnp.where(unknown, scale_b * (1.0 + pos[:, 1]), 0.0)
        x, _, _ = P.solve(spec, 1e-13, 2000, system, b, jnp.zeros_like(b))
        return jnp.sum(x**2)

    check_grads(f, (0.3, 0.7), order=1, modes=("fwd", "rev"), atol=1e-6, rtol=1e-5)


def test_exact_projection_needs_the_mixed_source_the_flagged_surface_and_a_fluid_scene():
    box = dict(dim=2, l0=0.01, domain_lo=(0.0, 0.0), domain_hi=(1.0, 1.0))
    with pytest.raises(ValueError, match="free_surface='dirichlet'"):
        SolverSpec(**box, projection="exact")
    with pytest.raises(ValueError, match="pressure_source='mixed'"):
        SolverSpec(**box, projection="exact", free_surface="dirichlet", pressure_source="original")
    with pytest.raises(ValueError, match="choose one of"):
        SolverSpec(**box, projection="adjoint")
    with pytest.raises(ValueError, match="fluid scenes"):
        SolverSpec(**box, projection="exact", free_surface="dirichlet", has_solid=True)
    with pytest.raises(ValueError, match="cg_preconditioner='auto' or 'jacobi'"):
        SolverSpec(**box, projection="exact", free_surface="dirichlet", cg_preconditioner="multigrid")
    SolverSpec(**box, projection="exact", free_surface="dirichlet", cg_preconditioner="jacobi")
