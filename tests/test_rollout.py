import jax.numpy as jnp
import numpy as np
import pytest

import jaxmps
from jaxmps.rollout import SimulationError, simulate


def _small_dam(**opts):
    return jaxmps.build_scene("dam-break", l0=0.02, width=0.1, height=0.2, tank_width=0.3, tank_height=0.3, **opts)


class ListWriter:
    def __init__(self):
        self.frames = []

    def write(self, frames, diagnostics):
        self.frames.extend(np.asarray(frames["time"]).tolist())


def test_overflow_reallocates_and_reruns_the_chunk(x64):
    # float64 with a tight solve: different list capacities only reorder sums, so the runs agree to
    # round-off (in float32 that round-off grows chaotically in a dam break within 0.2 s).
    scene = _small_dam(dtype=jnp.float64, cg_tol=1e-12)
    tight = simulate(scene, t_end=0.1, frame_dt=0.01, progress=False, capacity_multiplier=1.0)
    roomy = simulate(scene, t_end=0.1, frame_dt=0.01, progress=False, capacity_multiplier=2.0)
    assert tight.reallocations >= 1
    assert roomy.reallocations == 0
    np.testing.assert_allclose(tight.frames["position"], roomy.frames["position"], atol=1e-9)
    np.testing.assert_array_equal(tight.times, roomy.times)


def test_courant_violation_stops_with_when_and_where_and_keeps_frames():
    scene = _small_dam()
    fast = scene.__class__(scene.name, scene.state, scene.spec, scene.params.replace(dt=jnp.asarray(6e-3)), scene.info)
    writer = ListWriter()
    with pytest.raises(SimulationError, match=r"run stopped at t = [0-9.]+ s \(step \d+\): the Courant number") as e:
        simulate(fast, t_end=1.0, frame_dt=0.012, frames_per_chunk=5, writer=writer, progress=False)
    kept = e.value.result
    assert e.value.frames_written == len(kept.times) == len(writer.frames) > 0
    assert np.all(np.isfinite(kept.frames["position"]))
    assert kept.times[-1] <= e.value.time + 1e-9


def test_time_step_halvings_carry_a_run_past_a_courant_violation():
    # The run that stops above: re-running the offending chunks at dt/2, dt/4, ... gets it to t_end,
    # with frames still frame_dt apart and every step under the Courant limit.
    scene = _small_dam()
    dt = 6e-3
    fast = scene.__class__(scene.name, scene.state, scene.spec, scene.params.replace(dt=jnp.asarray(dt)), scene.info)
    writer = ListWriter()
    from jaxmps import physics

    physics.traced_terms.clear()
    result = simulate(fast, t_end=1.0, frame_dt=0.012, frames_per_chunk=5, writer=writer, progress=False,
                      max_dt_halvings=4)
    assert result.dt_halvings >= 1
    assert physics.traced_terms["viscosity"] <= 1  # every step length ran one compiled chunk
    np.testing.assert_allclose(np.diff(result.times), 0.012, rtol=1e-3)
    assert len(result.times) == len(writer.frames) == round(1.0 / 0.012 + 0.5)
    assert result.times[-1] == pytest.approx(1.008, rel=1e-4)
    assert float(np.max(result.diagnostics["courant_max"])) <= scene.spec.courant_max
    steps_taken = result.diagnostics["dt"]
    assert np.min(steps_taken) < dt and steps_taken[0] == pytest.approx(dt)
    # a whole number of steps per frame, from the scene's 2 to 2 * 2**4
    steps_per_frame = 0.012 / steps_taken
    np.testing.assert_allclose(steps_per_frame, np.round(steps_per_frame), rtol=1e-6)
    assert np.all((steps_per_frame >= 2 - 1e-6) & (steps_per_frame <= 32 + 1e-6))
    # the step count is the frames' steps at their own time step
    assert result.n_steps == int(np.sum(np.round(0.012 / steps_taken)))


def test_adaptive_time_step_holds_the_courant_number_and_keeps_the_frames():
    # The scene's step as a cap 3x the Courant-0.2 one: fixed, it breaks the limit (the test above);
    # adaptive at 0.3, every step is chosen from the speed, so no chunk needs re-running.
    scene = _small_dam()
    cap = 3 * float(scene.params.dt)
    fast = scene.__class__(scene.name, scene.state, scene.spec, scene.params.replace(dt=jnp.asarray(cap)), scene.info)
    from jaxmps import physics

    physics.traced_terms.clear()
    frame_dt = 4 * cap
    result = simulate(fast, t_end=0.6, frame_dt=frame_dt, frames_per_chunk=5, progress=False, max_dt_halvings=4,
                      adaptive_courant=0.3)
    assert physics.traced_terms["viscosity"] <= 1
    assert result.dt_halvings == 0
    np.testing.assert_allclose(np.diff(result.times), frame_dt, rtol=1e-4)
    courant = result.diagnostics["courant_max"]
    assert float(np.max(courant)) <= 0.3 * 1.15, float(np.max(courant))
    # the step follows the flow: the cap while the column starts to fall, shorter once it runs
    dts = result.diagnostics["dt"]
    assert dts[0] == pytest.approx(cap, rel=1e-5) and np.min(dts) < 0.6 * cap
    assert result.n_steps == int(np.sum(result.diagnostics["steps"]))
    np.testing.assert_allclose(result.diagnostics["steps"] * dts, frame_dt, rtol=1e-4)
    # without re-runs the adaptive step still has its range (down to dt / 16)
    plain = simulate(fast, t_end=0.3, frame_dt=frame_dt, frames_per_chunk=5, progress=False, adaptive_courant=0.3)
    assert np.min(plain.diagnostics["dt"]) < 0.6 * cap and plain.dt_halvings == 0
    with pytest.raises(ValueError, match="adaptive_courant=0.6"):
        simulate(scene, t_end=0.1, progress=False, adaptive_courant=0.6)


def test_time_step_halvings_that_do_not_suffice_stop_with_the_step_they_reached():
    # NaN gravity: no time step helps; the error names the last one tried
    scene = _small_dam()
    bad = scene.__class__(scene.name, scene.state, scene.spec,
                          scene.params.replace(gravity=jnp.asarray([0.0, jnp.nan])), scene.info)
    dt = float(scene.params.dt)
    with pytest.raises(SimulationError, match=rf"non-finite.* at dt = {dt / 4:.4g} s, after 2 halving") as e:
        simulate(bad, t_end=0.05, progress=False, max_dt_halvings=2)
    assert e.value.result.dt_halvings == 2
    with pytest.raises(ValueError, match="max_dt_halvings=-1"):
        simulate(scene, t_end=1.0, progress=False, max_dt_halvings=-1)


def test_non_finite_state_is_reported():
    scene = _small_dam()
    bad = scene.__class__(scene.name, scene.state, scene.spec,
                          scene.params.replace(gravity=jnp.asarray([0.0, jnp.nan])), scene.info)
    with pytest.raises(SimulationError, match="non-finite"):
        simulate(bad, t_end=0.05, progress=False)


def test_bad_times_are_rejected():
    scene = _small_dam()
    with pytest.raises(ValueError, match="t_end"):
        simulate(scene, t_end=-1.0)
    with pytest.raises(ValueError, match="frame_dt"):
        simulate(scene, t_end=0.1, frame_dt=float("nan"))


def test_second_run_of_a_scene_does_not_recompile():
    scene = _small_dam()
    simulate(scene, t_end=0.04, frame_dt=0.01, progress=False)
    from jaxmps import physics

    physics.traced_terms.clear()
    again = simulate(scene, t_end=0.04, frame_dt=0.01, progress=False)
    assert physics.traced_terms["viscosity"] == 0  # nothing was traced again
    assert again.n_steps > 0


def test_chunks_that_compile_are_timed_apart_from_stepping():
    # 13 frames in chunks of 5 (5 + 5 + 3, the last one padded with frames of no steps): only the
    # first chunk compiles; the other two are timed as stepping. A second run compiles nothing.
    # a tank of its own, so that no earlier test compiled its shapes
    scene = jaxmps.build_scene("dam-break", l0=0.02, width=0.1, height=0.2, tank_width=0.34, tank_height=0.3)
    dt = float(scene.params.dt)
    first = simulate(scene, t_end=13 * 2 * dt, frame_dt=2 * dt, frames_per_chunk=5, progress=False)
    assert first.n_steps == 26
    assert first.timed_steps == 16
    assert first.compile_time > 0 and first.wall_time > 0
    again = simulate(scene, t_end=13 * 2 * dt, frame_dt=2 * dt, frames_per_chunk=5, progress=False)
    assert again.timed_steps == again.n_steps == 26
    assert again.compile_time == 0.0


def _with_extra_particle(scene, position):
    """``scene`` with one more fluid particle at ``position``, stored first (moving rows come first)."""
    from jaxmps.state import FLUID, make_state

    s = scene.state
    pos = np.concatenate([np.asarray([position], np.asarray(s.position).dtype), np.asarray(s.position)])
    kind = np.concatenate([[FLUID], np.asarray(s.kind)])
    state = make_state(pos, kind, dtype=s.position.dtype)
    new = scene.__class__(scene.name, state, scene.spec, scene.params, scene.info)
    jaxmps.validation.validate_scene(new)
    return new


def test_a_particle_that_leaves_the_domain_is_frozen_outside_and_touches_nothing(x64):
    # A drop released beside the tank, in the margin beyond its dummy layers, falls out through the bottom
    # of the domain after 0.24 s. Left to fall it would pass the Courant guard (0.5) at 0.5 s; instead it is
    # parked outside the box at rest, and the flow in the tank is the same as without it.
    scene = _small_dam(dtype=jnp.float64, cg_tol=1e-12)
    l0 = scene.spec.l0
    x_drop = scene.info["tank_size"][0] + 5 * l0  # 3.5 l0 from the outer wall row: out of every radius
    with_drop = simulate(_with_extra_particle(scene, (x_drop, 0.15)), t_end=0.6, frame_dt=0.05, progress=False)
    alone = simulate(scene, t_end=0.6, frame_dt=0.05, progress=False)
    escaped = with_drop.diagnostics["n_escaped"]
    times = with_drop.times
    assert np.all(escaped[times < 0.2] == 0) and np.all(escaped[times > 0.3] == 1)
    drop = with_drop.frames["position"][:, 0]
    lo = np.asarray(scene.spec.domain_lo)
    assert drop[-1, 1] < lo[1] - scene.spec.cutoff  # parked beyond every radius of the box
    np.testing.assert_array_equal(drop[times > 0.3], np.broadcast_to(drop[-1], drop[times > 0.3].shape))
    np.testing.assert_array_equal(with_drop.state.velocity[0], 0.0)
    assert float(np.max(with_drop.diagnostics["courant_max"])) < scene.spec.courant_max
    np.testing.assert_allclose(with_drop.frames["position"][:, 1:], alone.frames["position"], atol=1e-9)
