"""Validation of whole flows at coarse resolution (the paper-resolution versions are benchmarks)."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

import jaxmps
from jaxmps import observables as obs
from jaxmps.rollout import SimulationError, simulate


def test_small_3d_dam_break_keeps_every_particle_in_the_tank():
    scene = jaxmps.build_scene("dam-break", dim=3, l0=0.025, width=0.1, height=0.2, depth=0.1, tank_width=0.3,
                               tank_height=0.25)
    kind = np.asarray(scene.state.kind)
    assert 2500 < len(kind) < 4000
    result = simulate(scene, t_end=0.35, frame_dt=0.05, progress=False)
    pos = result.frames["position"][:, kind == jaxmps.FLUID]
    assert np.all(np.isfinite(pos))
    W, D, _ = scene.info["tank_size"]
    # A particle has left the tank when its centre crosses the centre line of the first wall layer
    # (half a spacing behind the inner face); within that half spacing it overlaps the wall's extent.
    half = 0.5 * scene.spec.l0
    assert pos[..., 0].min() > -half and pos[..., 0].max() < W + half
    assert pos[..., 1].min() > -half and pos[..., 1].max() < D + half
    assert pos[..., 2].min() > -half
    # the column collapsed and the front reached the far half of the tank
    assert obs.surge_front(result.frames["position"][-1], kind, scene.spec.l0) > 0.6 * W


STILL_WATER_DT_SCALES = (1.0, 1.0 + 1e-5, 1.0 - 1e-5)


@pytest.fixture(scope="module")
def still_water():
    """Still water, 20 x 20 particles at l0 = 1 cm, 5 s after a 1 s settling period, three runs.

    The runs differ only by dt x (1, 1 + 1e-5, 1 - 1e-5): the column's statistics over 5 s are
    chaotic. Without particle shifting (``shifting=0``, ``virtual_pressure="zero"``), runs that differ by
    round-off gave a bottom-pressure std over time of 0.5 % or 3-8 % and a mean of 0.90-1.06. One
    trajectory would pass or fail a target by luck; the targets are checked on every run.
    """
    import dataclasses

    base = jaxmps.build_scene("hydrostatic", l0=0.01, width=0.2, height=0.2)
    kind = np.asarray(base.state.kind)
    H, g, rho = 0.2, 9.81, float(base.params.rho)
    runs = []
    for scale in STILL_WATER_DT_SCALES:
        scene = dataclasses.replace(base, params=base.params.replace(dt=base.params.dt * scale))
        result = simulate(scene, t_end=6.0, frame_dt=0.05, progress=False)
        settled = result.times >= 1.0
        assert settled.sum() >= 100  # at least 5 s of frames after settling
        ratio = obs.bottom_pressure(result.frames["position"][settled], result.frames["pressure"][settled], kind,
                                    base.spec.l0, H, rho, g)
        speed = np.linalg.norm(result.frames["velocity"][settled][:, kind == jaxmps.FLUID], axis=-1)
        pos = result.frames["position"][settled][:, kind == jaxmps.FLUID]
        runs.append(dict(ratio=ratio, speed=speed, position=pos))
    return dict(runs=runs, sqrt_gH=np.sqrt(g * H))


def test_still_water_stays_near_hydrostatic(still_water):
    """A guard against breakage, looser than the issue's targets (the tests below; the speed target is a strict
    xfail): in every run
    the bottom pressure stays within 15 % of rho g (H - y) on average and its std over time below 10 %
    (the C++ MPS-Basic peer fluctuates by 6.3 %), and the RMS spurious speed below 2 % of sqrt(gH)."""
    for run in still_water["runs"]:
        ratio, speed = run["ratio"], run["speed"]
        assert abs(ratio.mean() - 1.0) < 0.15 and ratio.std() < 0.10, (ratio.mean(), ratio.std())
        assert np.sqrt(np.mean(speed**2)) < 0.02 * still_water["sqrt_gH"]


def test_still_water_bottom_pressure_is_steady(still_water):
    """Measured: std 0.11, 0.17 and 0.12 % at the fluid CG tolerance 3e-4 (0.15, 0.15 and 0.14 % at 1e-5,
    benchmarks/results/cg_tolerance.md; 0.17, 0.13 and 0.10 % with the per-step γ = 0.01 before
    ``source_time``; 0.20-0.28 % with ghost pressures but no shifting; 4.0-7.3 % with
    zero virtual pressure and no shifting, the defaults before)."""
    stds = [run["ratio"].std() for run in still_water["runs"]]
    assert max(stds) < 0.02, f"bottom pressure std over time {np.round(stds, 4)} rho g (H - y)"


def test_still_water_keeps_every_particle_in_the_tank(still_water):
    half = 0.005  # half a spacing: the centre line of the first wall layer
    for run in still_water["runs"]:
        pos = run["position"]
        assert pos[..., 0].min() > -half and pos[..., 0].max() < 0.2 + half and pos[..., 1].min() > -half


def test_still_water_mean_bottom_pressure_within_3_percent(still_water):
    """Measured: 0.976, 0.975 and 0.976 at CG 3e-4 (0.976, 0.977 and 0.976 at 1e-5; 0.975-0.977 with the
    per-step γ; 0.90-1.03 with
    ``virtual_pressure="zero"`` and no shifting)."""
    means = [run["ratio"].mean() for run in still_water["runs"]]
    assert max(abs(m - 1.0) for m in means) < 0.03, f"mean bottom pressure {np.round(means, 4)} rho g (H - y)"


@pytest.mark.xfail(strict=True, reason="measured max spurious speed 4.3, 5.1 and 4.2 % of sqrt(gH) in the three runs "
                                       "at l0 = 1 cm with shifting and CG at 3e-4 (5.1, 6.0 and 5.4 % at 1e-5; 5.3-5.7 % "
                                       "with the per-step source_gamma before source_time, whose tau is the same here; "
                                       "10.0-13.2 % with ghost pressures alone, "
                                       "5.7-9.8 % with the earlier zero-pressure defaults; target 1 %), RMS 0.55-0.65 %: "
                                       "the fastest particle sits in the surface row in every run, and interior rows "
                                       "reach 2-3 %; see docs/model.md")
def test_still_water_spurious_speed_below_1_percent(still_water):
    top = max(run["speed"].max() for run in still_water["runs"])
    assert top < 0.01 * still_water["sqrt_gH"], f"max spurious speed {top:.4f} m/s"


def test_fluid_hard_core_quiets_still_water(still_water):
    """``fluid_hard_core_ratio=0.97`` (off by default) over the same window: measured RMS 0.35, 0.38 and 0.41 %
    of sqrt(gH) and max 3.1, 3.3 and 3.3 % in the three runs (dt x (1, 1 + 1e-5, 1 - 1e-5)), against RMS
    0.55-0.65 % and max 4.2-5.1 % at the defaults; mean bottom pressure 0.978-0.980 rho g (H - y). Its cost
    is a slower dam-break front at coarse spacings (docs/model.md, *What sets the spurious speed*)."""
    scene = jaxmps.build_scene("hydrostatic", l0=0.01, width=0.2, height=0.2, fluid_hard_core_ratio=0.97)
    kind = np.asarray(scene.state.kind)
    result = simulate(scene, t_end=6.0, frame_dt=0.05, progress=False)
    settled = result.times >= 1.0
    speed = np.linalg.norm(result.frames["velocity"][settled][:, kind == jaxmps.FLUID], axis=-1)
    rms_cored = np.sqrt(np.mean(speed**2))
    rms_default = min(np.sqrt(np.mean(run["speed"] ** 2)) for run in still_water["runs"])
    max_default = min(run["speed"].max() for run in still_water["runs"])
    scale = still_water["sqrt_gH"]
    assert rms_cored < 0.8 * rms_default, (rms_cored / scale, rms_default / scale)
    assert speed.max() < max_default, (speed.max() / scale, max_default / scale)
    ratio = obs.bottom_pressure(result.frames["position"][settled], result.frames["pressure"][settled], kind,
                                scene.spec.l0, 0.2, float(scene.params.rho), 9.81)
    assert abs(ratio.mean() - 1.0) < 0.03, ratio.mean()


def test_close_packed_still_water_is_quieter(still_water):
    """The same column laid out on the close-packed lattice (``lattice="hexagonal"``, 19 x 21 particles,
    0.1954 m deep) over the same window: measured max 2.4 % and RMS 0.30 % of sqrt(gH), against 4.2-5.1 %
    and 0.55-0.62 % on the square lattice; the three runs dt x (1, 1 + 1e-5, 1 - 1e-5) agree to 0.01 %
    (``benchmarks/results/still_water_seconds_hexagonal.md``). Still above the 1 % target."""
    scene = jaxmps.build_scene("hydrostatic", l0=0.01, width=0.2, height=0.2, lattice="hexagonal")
    kind = np.asarray(scene.state.kind)
    depth = scene.info["water_depth"]
    assert abs(depth - 0.2) < 0.01 and depth != 0.2  # whole rows of the lattice
    result = simulate(scene, t_end=6.0, frame_dt=0.05, progress=False)
    settled = result.times >= 1.0
    speed = np.linalg.norm(result.frames["velocity"][settled][:, kind == jaxmps.FLUID], axis=-1)
    scale = np.sqrt(9.81 * depth)
    square_scale = still_water["sqrt_gH"]
    rms_square = min(np.sqrt(np.mean(run["speed"] ** 2)) for run in still_water["runs"]) / square_scale
    max_square = min(run["speed"].max() for run in still_water["runs"]) / square_scale
    assert np.sqrt(np.mean(speed**2)) / scale < 0.7 * rms_square, (np.sqrt(np.mean(speed**2)) / scale, rms_square)
    assert speed.max() / scale < 0.7 * max_square, (speed.max() / scale, max_square)
    ratio = obs.bottom_pressure(result.frames["position"][settled], result.frames["pressure"][settled], kind,
                                scene.spec.l0, depth, float(scene.params.rho), 9.81)
    assert abs(ratio.mean() - 1.0) < 0.03, ratio.mean()
    assert ratio.std() < 0.02, ratio.std()


CLOSE_PACKED_DRY = dict(lattice="hexagonal", surface_beta=0.9, hide_dry_walls=True)
"""The setting that holds still water below 1 % of sqrt(gH): the close-packed start, the surface threshold
0.9 and the walls above the water hidden from the fluid (docs/model.md, *A close-packed start*)."""


def test_still_water_below_1_percent_close_packed_with_dry_walls_hidden():
    """The test column in the test's tank (walls 4 spacings above the water), at ``CLOSE_PACKED_DRY``:
    measured max 0.57 % and RMS 0.08 % of sqrt(gH) over [1, 6] s, flat to 11 s, bottom pressure 0.981 with a
    std below 0.01 %. Without hiding the dry walls the same setting gives 13 %, and in a tank whose walls
    end at the water's surface 0.57 % (``benchmarks/results/still_water_seconds_close_packed_dry.md``)."""
    scene = jaxmps.build_scene("hydrostatic", l0=0.01, width=0.2, height=0.2, **CLOSE_PACKED_DRY)
    kind = np.asarray(scene.state.kind)
    depth = scene.info["water_depth"]
    pos = np.asarray(scene.state.position)
    assert pos[kind == jaxmps.WALL, -1].max() > depth + 3 * scene.spec.l0  # the walls rise above the water
    result = simulate(scene, t_end=6.0, frame_dt=0.05, progress=False)
    settled = result.times >= 1.0
    speed = np.linalg.norm(result.frames["velocity"][settled][:, kind == jaxmps.FLUID], axis=-1)
    assert speed.max() < 0.01 * np.sqrt(9.81 * depth), speed.max() / np.sqrt(9.81 * depth)
    ratio = obs.bottom_pressure(result.frames["position"][settled], result.frames["pressure"][settled], kind,
                                scene.spec.l0, depth, float(scene.params.rho), 9.81)
    assert abs(ratio.mean() - 1.0) < 0.03, ratio.mean()
    assert ratio.std() < 0.02, ratio.std()
    fluid_pos = result.frames["position"][:, kind == jaxmps.FLUID]
    assert np.all((fluid_pos[..., 0] > 0) & (fluid_pos[..., 0] < 0.21) & (fluid_pos[..., 1] > 0))


def test_still_water_is_no_noisier_at_half_the_time_step(still_water):
    """The density term relaxes over ``source_time`` whatever dt is, so halving dt leaves the RMS spurious
    speed where it was. Measured: 0.60 % of sqrt(gH) at dt / 2 (max 4.8 %) against 0.62-0.68 % in the three
    runs at dt; with the per-step γ = 0.01 (``source_time=0``) the same run gives 0.97 % (max 8.4 %)."""
    base = jaxmps.build_scene("hydrostatic", l0=0.01, width=0.2, height=0.2)
    kind = np.asarray(base.state.kind)
    scene = dataclasses.replace(base, params=base.params.replace(dt=base.params.dt / 2))
    result = simulate(scene, t_end=6.0, frame_dt=0.05, progress=False)
    speed = np.linalg.norm(result.frames["velocity"][result.times >= 1.0][:, kind == jaxmps.FLUID], axis=-1)
    rms_half = np.sqrt(np.mean(speed**2))
    rms_full = max(np.sqrt(np.mean(run["speed"] ** 2)) for run in still_water["runs"])
    assert rms_half < 1.2 * rms_full, (rms_half / still_water["sqrt_gH"], rms_full / still_water["sqrt_gH"])


def test_cg_tol_default_is_loose_for_fluids_and_tight_with_solids():
    from jaxmps.spec import FLUID_CG_TOL, SOLID_CG_TOL

    fluid = jaxmps.build_scene("hydrostatic", l0=0.02, width=0.1, height=0.1).spec
    solid = jaxmps.build_scene("dam-break", l0=0.02, width=0.1, height=0.2, tank_width=0.3, material="solid").spec
    assert fluid.cg_tol is None and solid.cg_tol is None
    assert (fluid.cg_tol_model, solid.cg_tol_model) == (FLUID_CG_TOL, SOLID_CG_TOL) == (3e-4, 1e-5)
    assert fluid.replace(cg_tol=1e-6).cg_tol_model == solid.replace(cg_tol=1e-6).cg_tol_model == 1e-6


def test_virtual_pressure_auto_is_ghost_for_fluids_and_zero_with_solids():
    fluid = jaxmps.build_scene("hydrostatic", l0=0.02, width=0.1, height=0.1).spec
    solid = jaxmps.build_scene("dam-break", l0=0.02, width=0.1, height=0.2, tank_width=0.3, material="solid").spec
    assert fluid.virtual_pressure == solid.virtual_pressure == "auto"
    assert fluid.virtual_pressure_model == "ghost" and solid.virtual_pressure_model == "zero"
    assert fluid.replace(free_surface="dirichlet").virtual_pressure_model == "zero"
    assert solid.replace(virtual_pressure="ghost").virtual_pressure_model == "ghost"


def test_viscous_shear_layer_decays_like_its_analytic_modes():
    """A horizontal shear flow ``u_x(y)`` in a layer on a no-slip floor under a free surface is an exact
    Navier-Stokes solution (no advection, no pressure) whose modes ``sin(k_m y)``, ``k_m = (2m+1)π/(2H)``,
    decay independently as ``exp(-ν k_m² t)``. Two modes, mid-tank, before the end walls are felt (they act
    through long surface waves at ``sqrt(gH)`` ≈ 1.4 m/s, which need 0.35 s to reach the middle).

    Measured (l0 = 1 cm): RMS error 0.07-0.09 U at t = 0.1 and 0.2 s (0.05-0.06 U at l0 = 5 mm); with ν off
    by a factor 0.7 or 1.4 the error is 0.20-0.30 U.
    """
    depth, width, l0, nu, amplitude = 0.2, 1.0, 0.01, 1e-2, 0.1
    scene = jaxmps.build_scene("hydrostatic", l0=l0, width=width, height=depth, nu=nu, dt=5e-4)
    fluid = np.asarray(scene.state.kind) == jaxmps.FLUID
    k1 = np.pi / (2 * depth)

    def profile(y, t):
        decay = np.exp(-nu * k1**2 * t)
        return amplitude * (decay * np.sin(k1 * y) - 3 * decay**9 * np.sin(3 * k1 * y))

    position = np.asarray(scene.state.position)
    velocity = np.zeros_like(position)
    velocity[fluid, 0] = profile(position[fluid, 1], 0.0)  # zero net flux: 2H/π (1 - 3/3)
    scene = dataclasses.replace(scene, state=scene.state.replace(velocity=jnp.asarray(velocity)))
    result = simulate(scene, t_end=0.2, frame_dt=0.1, progress=False)
    for frame, t in enumerate(np.asarray(result.times)):
        x, u = result.frames["position"][frame], result.frames["velocity"][frame]
        middle = fluid & (np.abs(x[:, 0] - width / 2) < 0.25)
        want = profile(x[middle, 1], t)
        error = np.sqrt(np.mean((u[middle, 0] - want) ** 2)) / amplitude
        assert error < 0.12, f"t = {t:.2f} s: RMS error {error:.3f} U of the amplitude"


@pytest.mark.parametrize("setting", [{}, {"lattice": "hexagonal"}, CLOSE_PACKED_DRY],
                         ids=["defaults", "close-packed", "close-packed-dry"])
def test_coarse_dam_break_front_follows_koshizuka_oka(setting):
    """l0 = 1 cm (half the paper's resolution): front within 0.08 L of Koshizuka & Oka's MPS curve.
    Measured 0.026 L at the defaults, 0.056 L on the close-packed lattice, 0.072 L with the still-water
    setting ``CLOSE_PACKED_DRY``; at 5 mm 0.036 / 0.026 / 0.028 L (``benchmarks/results/dam_break*.md``)."""
    scene = jaxmps.build_scene("dam-break", l0=0.01, **setting)
    result = simulate(scene, t_end=0.26, frame_dt=0.005, progress=False)
    report = obs.dam_break_report(result.times, result.frames["position"], scene.state.kind, scene.spec.l0,
                                  scene.info["column_width"])
    err = report["vs_koshizuka_oka_mps"]
    assert err["n_points"] >= 12
    assert err["mean_abs"] < 0.08, f"mean |dZ| = {err['mean_abs']:.3f} L"


def test_coarse_dam_break_with_the_original_source_runs_and_follows_koshizuka_oka():
    """The original (density-deviation) source with its customary relaxation 0.2 runs the dam break
    through the front's whole range; the literal form (relaxation 1) stops on the Courant guard with
    zero-pressure virtual particles (the setting of solid scenes; measured at t = 0.15 s, 0.04 s without
    shifting). With the fluid default (ghost virtual pressure) it runs to 0.26 s: front 0.021 L from
    Koshizuka & Oka's curve with shifting, 0.045 L without."""
    scene = jaxmps.build_scene("dam-break", l0=0.01, pressure_source="original")
    result = simulate(scene, t_end=0.26, frame_dt=0.005, progress=False)
    report = obs.dam_break_report(result.times, result.frames["position"], scene.state.kind, scene.spec.l0,
                                  scene.info["column_width"])
    assert report["vs_koshizuka_oka_mps"]["mean_abs"] < 0.08, report["vs_koshizuka_oka_mps"]
    literal = jaxmps.build_scene("dam-break", l0=0.01, pressure_source="original", source_relaxation=1.0,
                                 virtual_pressure="zero")
    with pytest.raises(SimulationError, match="Courant"):
        simulate(literal, t_end=0.2, frame_dt=0.005, progress=False)


def test_exact_projection_dam_break_follows_the_experiments():
    """``projection="exact"`` at l0 = 1 cm: the front lies near the experiments, nearer than the fastest
    peer code's 0.091 RMS relative to Martin & Moyce (``benchmarks/results/peers.md``), and slower than
    Koshizuka & Oka's MPS curve (docs/model.md, *The exact projection in the solver*: 0.058 and 0.16 L,
    against the default projection's 0.150 and 0.026 L)."""
    scene = jaxmps.build_scene("dam-break", l0=0.01, projection="exact", free_surface="dirichlet")
    kind = np.asarray(scene.state.kind)
    result = simulate(scene, t_end=0.26, frame_dt=0.005, progress=False)
    pos = result.frames["position"][:, kind == jaxmps.FLUID]
    assert np.all(np.isfinite(pos))
    assert pos[..., 0].min() > -0.5 * scene.spec.l0 and pos[..., 1].min() > -0.5 * scene.spec.l0
    report = obs.dam_break_report(result.times, result.frames["position"], kind, scene.spec.l0,
                                  scene.info["column_width"])
    assert report["vs_martin_moyce"]["n_points"] >= 10
    assert report["vs_martin_moyce"]["rms_relative"] < 0.09, report["vs_martin_moyce"]
    assert report["vs_koshizuka_oka_mps"]["mean_relative"] < 0, report["vs_koshizuka_oka_mps"]


def test_exact_projection_holds_still_water_after_settling():
    """``projection="exact"`` with the fluid hard core 0.97 and τ × 1.5 on the test column (one run):
    after a 3 s settling period the fastest particle stays under 1.5 % of sqrt(gH) and the bottom pressure
    within 3 % of hydrostatic. In the three round-off runs of ``benchmarks/still_water_seconds.py`` it was
    at most 0.92-0.99 % from t = 3 s, against 2.1-4.5 % late for the defaults; the 1 % target itself is
    graded there, where the margin (1-8 %) is too thin for one chaotic trajectory. Guards the option
    against what made it noisy before (the surface rows shifted: 4.5-5.4 % late in one run of three)."""
    scene = jaxmps.build_scene("hydrostatic", l0=0.01, width=0.2, height=0.2, projection="exact",
                               free_surface="dirichlet", fluid_hard_core_ratio=0.97, source_time=0.015325)
    kind = np.asarray(scene.state.kind)
    H, g = 0.2, 9.81
    result = simulate(scene, t_end=6.0, frame_dt=0.05, progress=False)
    settled = result.times >= 3.0
    speed = np.linalg.norm(result.frames["velocity"][settled][:, kind == jaxmps.FLUID], axis=-1)
    assert speed.max() < 0.015 * np.sqrt(g * H), f"max {speed.max() / np.sqrt(g * H):.4f} sqrt(gH)"
    ratio = obs.bottom_pressure(result.frames["position"][settled], result.frames["pressure"][settled], kind,
                                scene.spec.l0, H, float(scene.params.rho), g)
    assert abs(ratio.mean() - 1.0) < 0.03, ratio.mean()
