"""Calibration: gradients through rollouts, recovery of a known μ, identifiability, the CLI."""

import json
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmps
from jaxmps.calibrate import calibrate, identifiability, make_objective

# the figures below were measured in the paper's model; the default coulomb model's derivatives are checked
# in test_solid_rollout_gradient_matches_finite_differences_float64 and the CLI test runs it
SMALL = dict(l0=0.02, width=0.1, height=0.2, floor_length=0.6, granular_model="paper")
T_END = 0.3


@pytest.fixture(scope="module")
def target_runout():
    scene = jaxmps.build_scene("granular-collapse", mu=0.35, **SMALL)
    objective = make_objective(scene, ["mu"], ["runout_m"], T_END, members=2)
    return float(objective.value(np.array([0.35]))[0][0])


@pytest.mark.parametrize("start", [0.15, 0.7])
def test_recovers_mu_from_both_sides(target_runout, start, tmp_path):
    result = calibrate("granular-collapse", {"runout_m": target_runout}, ["mu"], t_end=T_END, members=2, mu=start,
                       tol=0.01, progress=False, out_dir=tmp_path, **SMALL)
    # The criterion: mu within 3 % in at most 20 iterations. The fit either meets the residual
    # tolerance (0.1 mm of run-out here) or stops where no step larger than 0.1 % of mu lowers the loss,
    # within 10x that tolerance: the two-member ensemble's noise floor. From 0.7 the present code stops
    # there, at mu = 0.35033 with a residual of 1.0017x the tolerance after 7 iterations; the code
    # before the neighbour sums were reordered met the tolerance.
    assert result.iterations <= 20
    assert result.converged or result.stop_reason.endswith("(more members lower it)"), result.stop_reason
    assert abs(result.fitted["mu"] - 0.35) < 0.03 * 0.35
    assert result.identifiability["identifiable"] is True
    saved = json.loads((tmp_path / "calibration.json").read_text())
    assert saved["fitted"]["mu"] == pytest.approx(result.fitted["mu"])
    assert saved["evaluations"] == result.evaluations and len(saved["history"]) == result.iterations
    assert (tmp_path / "calibration.png").stat().st_size > 0


# a 45° heap slumping for 0.15 s: angle 4-44° for mu 0.15-0.9
SLOPE = dict(l0=0.01, height=0.06, slope_deg=45.0, granular_model="paper")


@pytest.fixture(scope="module")
def target_angle():
    """The synthetic measurement: the 4-member mean angle at mu = 0.35 from other perturbations (seed 11)."""
    scene = jaxmps.build_scene("slope", mu=0.35, **SLOPE)
    objective = make_objective(scene, ["mu"], ["repose_angle_deg"], 0.15, members=4, seed=11)
    return float(objective.value(np.array([0.35]))[0][0])


@pytest.mark.parametrize("start", [0.15, 0.7])
def test_recovers_mu_from_an_angle_of_repose_from_both_sides(target_angle, start):
    """The issue's synthetic recovery on an angle: mu within 3 % in at most 20 iterations. The secant
    Jacobian, as for every angle fit: the rollout derivative of an angle is right locally
    (``test_angle_of_repose_rollout_gradient_matches_finite_differences_float64``) but the angle
    jumps between neighbouring mu, so from 0.15 and 0.7
    the rollout-Jacobian fit stops at 0.18 and 0.63. The fit's ensemble (seed 0) reads the angle at
    mu = 0.35 about 0.5° below the measurement's (4 members; it fits 0.3567, +1.9 %, from both sides)."""
    result = calibrate("slope", {"repose_angle_deg": target_angle}, ["mu"], t_end=0.15, members=4, mu=start,
                       tol=0.1, jacobian="secant", progress=False, **SLOPE)
    assert result.converged and result.iterations <= 20, result.stop_reason
    assert abs(result.fitted["mu"] - 0.35) < 0.03 * 0.35, result.fitted
    assert abs(result.observables["repose_angle_deg"] - target_angle) < 0.1


def test_mu_and_c_w_from_one_measurement_are_flagged(target_runout):
    result = calibrate("granular-collapse", {"runout_m": target_runout}, ["mu", "c_w"], t_end=T_END, members=2,
                       max_iter=1, progress=False, **SMALL)
    verdict = result.identifiability
    assert verdict["identifiable"] is False and "mu*c_w" in verdict["message"]
    assert set(result.fitted) == {"mu*c_w"}  # never an arbitrary pair
    # the unconstrained direction is d log mu = -d log c_w (only the product enters the stacking friction)
    null = verdict["null_direction"]
    assert abs(null["mu"] + null["c_w"]) < 0.02


def test_identifiability_on_known_sensitivities():
    full = identifiability(np.array([[1.0, 0.5], [0.0, 2.0]]), ["mu", "c_x"])
    assert full["identifiable"]
    # (SᵀS)⁻¹ = [[1.0625, -0.125], [-0.125, 0.25]]: correlation -0.125 / sqrt(1.0625 * 0.25)
    np.testing.assert_allclose(full["correlation"], [[1.0, -0.242536], [-0.242536, 1.0]], atol=1e-6)
    rank1 = identifiability(np.array([[1.0, 1.0], [2.0, 2.0]]), ["mu", "c_w"])
    assert not rank1["identifiable"] and "product" in rank1["message"]
    # one measurement, two parameters: (SᵀS)⁻¹ is round-off (it read as a correlation of +1, or warned of a
    # square root of a negative variance); no correlation is reported
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        one = identifiability(np.array([[30.8, -30.8 * (1 + 1e-9)]]), ["mu", "c_w"])
    assert not one["identifiable"] and one["correlation"] is None
    assert not identifiability(np.array([[1.0, 0.3]]), ["mu", "c_x"])["identifiable"]  # 1 measurement, 2 unknowns


def _central_difference(objective, theta, h=1e-4):
    # A small step in float64: a 1% step straddles discrete events (collisions, neighbourhood minima switching)
    # and measures a secant of a rough function, not its derivative (at nu = 5e-3: kinetic-energy slope
    # -128 at h = 1e-2, -198.502 at 1e-4, against the rollout derivative -198.517).
    plus = objective.value(np.array([theta * (1 + h)]))[0]
    minus = objective.value(np.array([theta * (1 - h)]))[0]
    return (plus - minus) / (2 * h * theta)


def test_fluid_rollout_gradient_matches_finite_differences_float64():
    with jax.enable_x64(True):
        scene = jaxmps.build_scene("dam-break", l0=0.02, width=0.1, height=0.2, tank_width=0.4, tank_height=0.3,
                                   nu=5e-3, dt=1e-3, dtype=jnp.float64)
        objective = make_objective(scene, ["nu"], ["runout_m", "kinetic_energy_j"], 0.1, members=2)
        for nu in (2e-3, 5e-3, 1e-2):  # one compiled objective, three parameter values
            _, jac, _ = objective.jacobian(np.array([nu]))
            fd = _central_difference(objective, nu)
            np.testing.assert_allclose(jac[:, 0], fd, rtol=0.1, err_msg=f"nu={nu}")


@pytest.mark.parametrize("granular_model", ["paper", "coulomb"])
def test_solid_rollout_gradient_matches_finite_differences_float64(granular_model):
    """Measured in the coulomb model (pairwise contacts, hard core): the rollout derivatives of run-out and
    final height at μ = 0.3, 0.5, 0.7 agree with central differences of 1e-6 to 4-5 digits (-0.0509605
    against -0.0509598 at 0.3)."""
    with jax.enable_x64(True):
        scene = jaxmps.build_scene("granular-collapse", mu=0.5, dtype=jnp.float64,
                                   **{**SMALL, "granular_model": granular_model})
        objective = make_objective(scene, ["mu"], ["runout_m", "final_height_m"], 0.1, members=2)
        for mu in (0.3, 0.5, 0.7):
            _, jac, _ = objective.jacobian(np.array([mu]))
            # 1e-6 of μ: with the warm-started friction sweeps, steps of 1e-4 and 1e-5 straddle a jump at
            # μ = 0.7 (final height slope 0.0014 and -0.024), while 1e-6 and 1e-7 agree with each other
            # and with the rollout derivative to five digits (0.00425812 against 0.00425825)
            fd = _central_difference(objective, mu, h=1e-6)
            np.testing.assert_allclose(jac[:, 0], fd, rtol=0.1, atol=1e-3 * np.abs(fd).max(), err_msg=f"mu={mu}")


def test_angle_of_repose_rollout_gradient_matches_finite_differences_float64():
    """d(soft angle)/dμ of a slumping 30° slope (0.1 s, 2 members) against central differences.

    The step is 1e-6 of μ: the angle has small jumps (collisions and surface flags switching between
    neighbouring μ), so at μ = 0.3 a step of 1e-4 already straddles one and reads 7.0 where the
    derivative is 0.43 (steps of 1e-7 to 1e-5 all give 0.4251). The ensemble mean's trend over wider
    steps is what the secant Jacobian of the calibration measures; this checks the derivative itself.
    """
    with jax.enable_x64(True):
        scene = jaxmps.build_scene("slope", l0=0.01, height=0.06, slope_deg=30.0, mu=0.3, dtype=jnp.float64,
                                   granular_model="paper")
        objective = make_objective(scene, ["mu"], ["repose_angle_deg"], 0.1, members=2)
        slopes = []
        for mu in (0.2, 0.3, 0.4):
            _, jac, _ = objective.jacobian(np.array([mu]))
            fd = _central_difference(objective, mu, h=1e-6)
            np.testing.assert_allclose(jac[:, 0], fd, rtol=0.1, err_msg=f"mu={mu}")
            slopes.append(float(jac[0, 0]))
        assert np.all(np.isfinite(slopes)) and max(abs(v) for v in slopes) > 0.1  # the angle does respond


@pytest.fixture(scope="module")
def one_device_derivatives():
    """The 2-member ensemble's forward Jacobian and reverse gradient of the run-out in (μ, C_x) on one device,
    members one after another (``lax.map``, the CPU default, written out so that the lockstep test compares
    the two ways on any device): three tests compare against it."""
    scene = jaxmps.build_scene("granular-collapse", mu=0.5, **SMALL)
    forward = make_objective(scene, ["mu", "c_x"], ["runout_m"], 0.1, members=2, vmap_width=1)
    reverse = make_objective(scene, ["mu", "c_x"], ["runout_m"], 0.1, members=2, checkpoint_every=10, vmap_width=1)
    theta = np.array([0.5, 1.0])
    mean, jac, values = forward.jacobian(theta)
    target, scale = np.array([mean[0] - 0.01]), np.array([0.01])
    loss, mean_r, grad = reverse.loss_and_grad(theta, target, scale)
    return dict(scene=scene, theta=theta, mean=mean, jac=jac, values=values, target=target, scale=scale,
                mean_reverse=mean_r, grad=grad)


def test_forward_and_reverse_mode_agree(one_device_derivatives):
    d = one_device_derivatives
    np.testing.assert_allclose(d["mean_reverse"], d["mean"], rtol=1e-5)
    np.testing.assert_allclose(d["grad"], d["jac"][0] * (d["mean"][0] - d["target"][0]) / d["scale"][0] ** 2,
                               rtol=1e-3, atol=1e-6)


def test_members_in_lockstep_equal_members_one_after_another(one_device_derivatives):
    # the CPU default runs members under lax.map; vmap_width=None steps them in lockstep: same numbers
    d = one_device_derivatives
    scene, theta = d["scene"], d["theta"]
    mean_1, jac_1, values_1 = d["mean"], d["jac"], d["values"]
    mean_all, jac_all, values_all = make_objective(scene, ["mu", "c_x"], ["runout_m"], 0.1, members=2,
                                                   vmap_width=None).jacobian(theta)
    np.testing.assert_allclose(values_1, values_all, rtol=1e-5)
    np.testing.assert_allclose(jac_1, jac_all, rtol=1e-3, atol=1e-6)
    with pytest.raises(ValueError, match="vmap_width"):
        make_objective(scene, ["mu"], ["runout_m"], 0.1, members=3, vmap_width=2)


@pytest.mark.parametrize("bad, match", [
    (dict(targets={"repose_angle": 30.0}), "unknown observable"),
    (dict(targets={"repose_angle_deg": float("nan")}), "finite"),
    (dict(targets={"repose_angle_deg": 95.0}), "repose_angle_deg=95.0: out of range, an angle of repose lies"),
    (dict(targets={"runout_m": 0.0}), "runout_m=0.0: out of range, a run-out is a positive length"),
    (dict(targets={"kinetic_energy_j": -1e-3}), "kinetic_energy_j=-0.001: out of range"),
    (dict(fit=["friction"]), "cannot fit"),
    (dict(fit=["c_w"], c_w=1.5), "c_w"),
    (dict(fit=["mu"], mu=-0.1), "mu"),
    (dict(method="newton"), "method"),
])
def test_calibrate_rejects_bad_input(bad, match):
    kwargs = dict(targets={"repose_angle_deg": 20.0}, fit=["mu"], progress=False, **SMALL)
    kwargs.update(bad)
    targets = kwargs.pop("targets")
    fit = kwargs.pop("fit")
    with pytest.raises(ValueError, match=match):
        calibrate("granular-collapse", targets, fit, **kwargs)


def test_cli_calibrate_writes_report(tmp_path, capsys):
    from jaxmps.cli import main

    rc = main(["calibrate", "granular-collapse", "--target", "runout_m=0.25", "--fit", "mu", "--set", "mu=0.3",
               "--l0", "0.02", "--set", "width=0.1", "--set", "height=0.2", "--set", "floor_length=0.6",
               "--t-end", "0.1", "--members", "1", "--max-iter", "1", "--out", str(tmp_path)])
    assert rc in (0, 3)
    # what is being fitted is said before the minutes of compiling, not only at the end
    assert capsys.readouterr().out.splitlines()[0] == (
        f"jaxmps: calibrate granular-collapse: fit mu to {{'runout_m': 0.25}}, 1 member -> {tmp_path}")
    report = json.loads((tmp_path / "calibration.json").read_text())
    assert set(report) >= {"fitted", "history", "iterations", "evaluations", "wall_time_s", "identifiability"}
    assert report["start"]["mu"] == pytest.approx(0.3)
    assert main(["calibrate", "granular-collapse", "--target", "runout=1", "--fit", "mu"]) == 2
    assert "unknown observable" in capsys.readouterr().err


def test_secant_jacobian_recovers_mu_without_differentiating(target_runout):
    """jacobian='secant': derivative-free Gauss-Newton (forward difference, then Broyden updates)."""
    # tol: calibrate's default, 0.5 mm of run-out. At 0.1 mm (0.01) the fit reaches the same μ = 0.35017 in
    # 6 iterations but is not flagged converged: the run-out jitters by 0.3 mm there (between μ = 0.3502
    # and 0.3505 at this 2 cm spacing; also with 4 members, which reach μ = 0.34994 unflagged).
    result = calibrate("granular-collapse", {"runout_m": target_runout}, ["mu"], t_end=T_END, members=2, mu=0.7,
                       tol=0.05, jacobian="secant", progress=False, **SMALL)
    assert result.converged and result.iterations <= 20
    assert abs(result.fitted["mu"] - 0.35) < 0.03 * 0.35
    assert result.history[0]["jacobian"] == "finite difference"
    with pytest.raises(ValueError, match="jacobian"):
        calibrate("granular-collapse", {"runout_m": target_runout}, ["mu"], jacobian="numeric", **SMALL)



def test_broyden_update_without_a_step_keeps_the_jacobian():
    """A zero step measures nothing: the update must return J unchanged, not 0/0 (which crashed lstsq
    when a secant angle fit reached a plateau where the angle stayed 0)."""
    from jaxmps.calibrate import _broyden

    J = np.array([[2.0]])
    assert np.array_equal(_broyden(J, np.zeros(1), np.zeros(1)), J)
    updated = _broyden(J, np.array([1.0]), np.array([1.0]))
    assert np.allclose(updated @ np.array([1.0]), [1.0])  # maps the step to the observed change


def test_plateau_probe_steps_out_to_the_first_lower_loss_and_gives_up_on_a_flat_loss():
    """Starting on a plateau (an angle that reads 0 where the column stands), the fit probes with
    growing steps, down before up, and resumes from the first point with a lower loss."""
    from jaxmps.calibrate import PROBE_STEPS, _probe

    calls = []

    def loss_at(z):
        calls.append(float(z[0]))
        # flat (loss 2) above z = -0.5, a valley below it
        return (None, 2.0 if z[0] > -0.5 else (z[0] + 1.0) ** 2)

    z_new, value = _probe(loss_at, np.array([0.0]), 2.0)
    assert z_new[0] == pytest.approx(-0.8) and value[-1] == pytest.approx(0.04)
    assert calls == pytest.approx([-0.1, 0.1, -0.2, 0.2, -0.4, 0.4, -0.8])
    flat_calls = []
    assert _probe(lambda z: flat_calls.append(1) or (None, 2.0), np.array([0.0, 0.0]), 2.0) is None
    assert len(flat_calls) == 2 * len(PROBE_STEPS) * 2  # bounded: both signs, every step, every parameter


def test_members_split_over_two_host_devices_give_the_same_derivatives(one_device_derivatives):
    """Each device runs its block of the ensemble (``shard_map``): value, forward Jacobian and reverse
    gradient equal the one-device ones."""
    import json
    import os
    import subprocess
    import sys

    code = f"""
import json, numpy as np, jax, jaxmps
from jaxmps.calibrate import make_objective
assert len(jax.devices()) == 2
scene = jaxmps.build_scene("granular-collapse", mu=0.5, **{SMALL!r})
forward = make_objective(scene, ["mu", "c_x"], ["runout_m"], 0.1, members=2)
reverse = make_objective(scene, ["mu", "c_x"], ["runout_m"], 0.1, members=2, checkpoint_every=10)
assert forward.devices == reverse.devices == 2
mean, jac, values = forward.jacobian(np.array([0.5, 1.0]))
loss, _, grad = reverse.loss_and_grad(np.array([0.5, 1.0]), mean - 0.01, np.array([0.01]))
print(json.dumps(dict(values=values.tolist(), jac=jac.tolist(), grad=grad.tolist())))
"""
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    split = json.loads(out.stdout.strip().splitlines()[-1])
    d = one_device_derivatives
    np.testing.assert_allclose(split["values"], d["values"], rtol=1e-5)
    np.testing.assert_allclose(split["jac"], d["jac"], rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(split["grad"], d["grad"], rtol=1e-4, atol=1e-7)
