import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmps
from jaxmps import physics
from jaxmps.neighbors import make_neighbor_search
from jaxmps.rollout import make_rollout


def _small_dam(dtype=None, **opts):
    return jaxmps.build_scene("dam-break", l0=0.02, width=0.1, height=0.2, tank_width=0.3, tank_height=0.3,
                              dtype=dtype, **opts)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_step_jits_and_keeps_dtype(dtype):
    with jax.enable_x64(dtype == jnp.float64):
        scene = _small_dam(dtype)
        search = make_neighbor_search(scene.spec)
        nbrs = search.allocate(scene.state.position)
        step = jax.jit(jaxmps.make_step(scene.spec, search))
        state, nbrs, diag = step(scene.state, nbrs, scene.params)
        assert state.position.dtype == dtype and state.pressure.dtype == dtype
        assert int(diag.flags) == 0 and int(diag.cg_iterations) > 0
        assert float(diag.cg_residual) <= scene.spec.cg_tol_model * 1.01 or dtype == jnp.float32
        assert np.all(np.isfinite(np.asarray(state.position)))
        # fixed particles do not move
        fixed = np.asarray(scene.state.kind) >= jaxmps.WALL
        np.testing.assert_array_equal(np.asarray(state.position)[fixed], np.asarray(scene.state.position)[fixed])


def test_rollout_vmaps_over_parameters():
    scene = _small_dam()
    search = make_neighbor_search(scene.spec)
    nbrs = search.allocate(scene.state.position, extra_capacity=8)
    rollout = make_rollout(scene.spec, search, n_steps=20)
    nus = jnp.asarray([1e-6, 1e-3, 1e-2])
    batched = jax.jit(jax.vmap(lambda nu: rollout(scene.state, nbrs, scene.params.replace(nu=nu))))
    final, flags = batched(nus)
    assert final.position.shape == (3,) + scene.state.position.shape
    assert np.all(np.asarray(flags) == 0)
    # each member equals its own unbatched run
    single, _ = jax.jit(rollout)(scene.state, nbrs, scene.params.replace(nu=nus[2]))
    np.testing.assert_allclose(np.asarray(final.position[2]), np.asarray(single.position), atol=1e-5)
    # a larger viscosity changes the result
    assert np.abs(np.asarray(final.position[0] - final.position[2])).max() > 1e-6


def test_grad_of_final_state_wrt_viscosity_is_finite_and_matches_fd(x64):
    scene = _small_dam(jnp.float64, cg_tol=1e-10)
    search = make_neighbor_search(scene.spec)
    nbrs = search.allocate(scene.state.position, extra_capacity=8)
    rollout = make_rollout(scene.spec, search, n_steps=10, checkpoint_every=5)
    moving = scene.state.kind == jaxmps.FLUID

    def kinetic(nu):
        final, _ = rollout(scene.state, nbrs, scene.params.replace(nu=nu))
        return jnp.sum(jnp.where(moving[:, None], final.velocity**2, 0.0))

    nu0 = 5e-3
    g = jax.jit(jax.grad(kinetic))(nu0)
    fwd = jax.jit(lambda nu: jax.jvp(kinetic, (nu,), (1.0,))[1])(nu0)
    h = 1e-4
    fd = (kinetic(nu0 + h) - kinetic(nu0 - h)) / (2 * h)
    assert np.isfinite(float(g)) and float(g) < 0  # viscosity dissipates kinetic energy
    assert float(g) == pytest.approx(float(fd), rel=0.02)
    assert float(fwd) == pytest.approx(float(g), rel=1e-6)


@pytest.mark.parametrize("material, model, names", [("fluid", "paper", ("nu", "dt")),
                                                    ("solid", "paper", ("mu", "c_w", "c_x", "dt")),
                                                    ("solid", "coulomb", ("mu", "c_w", "c_x"))])
def test_single_step_passes_check_grads(x64, material, model, names):
    """``jax.test_util.check_grads`` (forward and reverse, against finite differences) on one step
    of a moving dam break with respect to its traced parameters, float64, in both granular models. The
    step starts from the state after five steps, when the column has begun to fall and shed, so that the
    solid's friction is at its limit somewhere and its velocities depend on μ, C_w and C_x."""
    from jax.test_util import check_grads

    scene = jaxmps.build_scene("dam-break", material=material, l0=0.02, width=0.1, height=0.2,
                               tank_width=0.3, tank_height=0.3, dtype=jnp.float64, cg_tol=1e-12, granular_model=model,
                               **({"nu": 1e-3} if material == "fluid" else {}))
    search = make_neighbor_search(scene.spec)
    nbrs = search.allocate(scene.state.position, extra_capacity=8)
    step = jax.jit(jaxmps.make_step(scene.spec, search))
    state = scene.state
    for _ in range(5):
        state, nbrs, diag = step(state, nbrs, scene.params)
        assert int(diag.flags) == 0
    moving = np.asarray(state.kind) < jaxmps.WALL

    def velocity_after_step(*values):
        params = scene.params.replace(**dict(zip(names, values)))
        new, _, _ = step(state, nbrs, params)
        return new.velocity[moving]

    values = tuple(jnp.asarray(float(getattr(scene.params, n)), jnp.float64) for n in names)
    # the step does respond to every parameter checked: some velocity moves by > 1 mm/s per unit
    # (one JVP per parameter, each tangent one-hot: the same compiled JVP that check_grads runs below)
    def tangent(k):
        one_hot = tuple(jnp.asarray(float(i == k), jnp.float64) for i in range(len(names)))
        return jax.jvp(velocity_after_step, values, one_hot)[1]

    sizes = [float(jnp.abs(tangent(k)).max()) for k in range(len(names))]
    assert min(sizes) > 1e-3, dict(zip(names, sizes))
    check_grads(velocity_after_step, values, order=1, modes=("fwd", "rev"), eps=1e-6, atol=1e-6, rtol=1e-4)
    if model == "coulomb":
        # The contact solve (capacities ∝ dt, the static threshold 0.1 |g| dt, the hard core) curves so
        # strongly in dt that a central difference of 1e-6 s (0.1 % of dt) is off by 6e-4 of a derivative of
        # 5.3 (measured); at 1e-8 s it agrees with the forward derivative to 2e-8.
        dt = jnp.asarray(float(scene.params.dt), jnp.float64)

        def of_dt(value):
            new, _, _ = step(state, nbrs, scene.params.replace(dt=value))
            return new.velocity[moving]

        forward = jax.jvp(of_dt, (dt,), (jnp.ones_like(dt),))[1]
        central = (of_dt(dt + 1e-8) - of_dt(dt - 1e-8)) / 2e-8
        np.testing.assert_allclose(forward, central, rtol=1e-4, atol=1e-6)


def test_fluid_step_never_traces_friction_and_solid_never_traces_viscosity():
    for material, present, absent in [("fluid", "viscosity", ("friction", "stacking_weight")),
                                      ("solid", "friction", ("viscosity",))]:
        physics.traced_terms.clear()
        scene = _small_dam(material=material)
        search = make_neighbor_search(scene.spec)
        nbrs = search.allocate(scene.state.position)
        jax.make_jaxpr(jaxmps.make_step(scene.spec, search))(scene.state, nbrs, scene.params)
        assert physics.traced_terms[present] >= 1
        for term in absent:
            assert physics.traced_terms[term] == 0, (material, term)
