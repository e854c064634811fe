"""Run a scene and record it: trajectory, summary and pictures in one output folder.

This is what ``jaxmps run`` does, available from Python for notebooks:

>>> scene = jaxmps.build_scene("dam-break", l0=0.01)
>>> summary = jaxmps.run_and_record(scene, "out/dam", t_end=0.5)
"""

from __future__ import annotations

import dataclasses
import math
import os
import platform
import time
from pathlib import Path

import jax
import numpy as np

from . import observables as obs
from .rollout import SimulationError, simulate
from .state import KIND_NAMES, SOLID


def scene_observables(scene, times, frames) -> dict:
    """Scene-specific observables of a finished run (JSON-serialisable)."""
    kind = np.asarray(scene.state.kind)
    l0 = scene.spec.l0
    g = float(np.linalg.norm(np.asarray(scene.params.gravity)))
    out: dict = {}
    if len(times) == 0:
        return out
    pos, vel = frames["position"], frames["velocity"]
    moving = obs.moving_mask(kind)
    speed = np.linalg.norm(vel[:, moving], axis=-1)
    out["max_speed_final"] = float(speed[-1].max())
    if scene.spec.has_solid:
        out.update(granular_observables(scene, times, frames))
    if scene.name == "dam-break" and not scene.spec.has_solid:
        # Koshizuka & Oka's surge-front curve is the fluid's; a solid column's front is its run-out
        width = scene.info["column_width"]
        rep = obs.dam_break_report(times, pos, kind, l0, width, g, tank_width=scene.info["tank_size"][0])
        out["surge_front"] = rep
    if scene.name == "dam-break":
        out["surge_front_final_m"] = float(obs.surge_front(pos[-1], kind, l0))
        out["column_height_final_m"] = float(obs.column_height(pos[-1], kind, l0))
    if scene.name == "hydrostatic":
        depth = scene.info["water_depth"]
        ratio = obs.bottom_pressure(pos, frames["pressure"], kind, l0, depth, float(scene.params.rho), g)
        settle = times >= min(1.0, times[-1] / 2)
        ref_speed = math.sqrt(g * depth)
        out["bottom_pressure_ratio"] = dict(
            mean=float(ratio[settle].mean()), std=float(ratio[settle].std()),
            min=float(ratio[settle].min()), max=float(ratio[settle].max()), settled_from_s=float(times[settle][0]))
        out["spurious_speed"] = dict(max_m_s=float(speed[settle].max()),
                                     rms_m_s=float(np.sqrt((speed[settle] ** 2).mean())),
                                     max_over_sqrt_gH=float(speed[settle].max() / ref_speed))
    tank = scene.info.get("tank_size")
    if tank is not None:
        p = pos[-1][moving]
        inside = np.all(p[:, :-1] >= 0, axis=1) & np.all(p[:, :-1] <= np.asarray(tank[:-1]), axis=1) & (p[:, -1] >= 0)
        out["particles_outside_tank_final"] = int((~inside).sum())
    return out


SETTLE_SPEED = 1e-3
"""RMS speed (m/s) below which a granular run counts as settled in ``summary.json`` (``settle_time_s``)."""
SETTLE_WINDOW = 0.1
"""How long (s) it must stay below it."""


def granular_observables(scene, times, frames) -> dict:
    """The granular observables of a run with solids, named as in :mod:`jaxmps.calibrate` and sweeps.

    ``repose_angle_deg`` (the robust fit, :func:`jaxmps.observables.repose_angle_deg`; ``None`` where
    no flank has three surface bins in the band) with the fitted ``repose_flanks``, ``runout_m``,
    ``final_height_m`` (at the back wall) of the last frame, and ``settle_time_s``: the first frame
    time from which the solids' kinetic energy stays below that of every solid moving at
    :data:`SETTLE_SPEED` for :data:`SETTLE_WINDOW` (``None`` if the run never settled).
    """
    kind = np.asarray(scene.state.kind)
    l0 = scene.spec.l0
    final = np.asarray(frames["position"][-1])
    fits = obs.repose_fit(final, kind, l0)
    deposit = obs.deposit_observables(final, kind, l0)
    angle = deposit["repose_angle_deg"]
    solid = kind == SOLID
    mass = float(scene.params.rho) * l0**scene.spec.dim
    kinetic = 0.5 * mass * np.sum(np.asarray(frames["velocity"])[:, solid] ** 2, axis=(1, 2))
    settled = obs.settle_time_s(times, kinetic, 0.5 * mass * int(solid.sum()) * SETTLE_SPEED**2, SETTLE_WINDOW)
    return dict(
        repose_angle_deg=angle if math.isfinite(angle) else None,
        repose_flanks=[dict(side=f["side"], angle_deg=f["angle_deg"], x_range=list(f["x_range"])) for f in fits],
        runout_m=deposit["runout_m"],
        final_height_m=deposit["final_height_m"],
        settle_time_s=settled if math.isfinite(settled) else None,
        settle_rule=f"solid kinetic energy below all solids at {SETTLE_SPEED:g} m/s for {SETTLE_WINDOW:g} s",
    )


def pile_figure(path, scene, position, time_s: float):
    """The final deposit of a run with solids with its fitted flanks drawn on it → PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .plot import pile

    fig, ax = plt.subplots(figsize=(7, 3.5))
    fits = pile(ax, np.asarray(position), np.asarray(scene.state.kind), scene.spec.l0)
    angles = ", ".join(f"{f['side']} {f['angle_deg']:.1f}°" for f in fits) or "no flank to fit"
    ax.set_title(f"{scene.name} at t = {time_s:.2f} s: angle of repose {angles}")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def front_figure(path, report: dict):
    """Surge front Z(T) of a run against Koshizuka & Oka (MPS, experiment) and Martin & Moyce → PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .plot import front_plot

    ko, mm = obs.load_reference("koshizuka_oka"), obs.load_reference("martin_moyce")
    fig, ax = plt.subplots(figsize=(6, 4))
    front_plot(ax, np.asarray(report["T"]), np.asarray(report["Z"]),
               {"Koshizuka & Oka 1996 (MPS)": ko["mps"], "Koshizuka & Oka 1996 (experiment)": ko["experiment"],
                "Martin & Moyce 1952": mm["front"]})
    ax.set_xlim(0, min(4.0, max(report["T"]) if report["T"] else 4.0))
    ax.set_ylim(0.9, 4.3)
    err = report["vs_koshizuka_oka_mps"]["mean_abs"]
    ax.set_title(f"Surge front; mean |dZ| vs K&O MPS over T in [0.4, 2.9] = {err:.3f} L")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def machine_info() -> dict:
    return dict(platform=platform.platform(), processor=platform.processor() or platform.machine(),
                cpu_count=os.cpu_count(), jax=jax.__version__, backend=jax.default_backend(),
                devices=[str(d) for d in jax.devices()])


def run_and_record(scene, out_dir, t_end: float | None = None, frame_dt: float | None = None, *,
                   progress: bool = True, pictures: bool = True, frames_per_chunk: int = 10,
                   resume: bool = False, checkpoints: bool = True, max_dt_halvings: int = 0,
                   adaptive_courant: float | None = None, settle_speed: float | None = None) -> dict:
    """Runs ``scene`` and writes ``trajectory.h5``, ``trajectory.xdmf``, ``summary.json`` and PNGs into ``out_dir``.

    A run that fails halfway keeps every good frame on disk and writes a summary whose
    ``status`` is ``"failed"`` with the error message; the error is then re-raised.
    With ``checkpoints``, ``checkpoint.npz`` is rewritten after every chunk; ``resume``
    continues a killed run in ``out_dir`` from it (same scene and settings; a larger
    ``t_end`` extends the run), producing the same trajectory as an uninterrupted run
    (with ``max_dt_halvings``, only where the run was at the scene's time step when it
    stopped: a resume starts at that step; an ``adaptive_courant`` step, chosen from the
    state at each frame, resumes as it ran). ``max_dt_halvings``, ``adaptive_courant``:
    see :func:`jaxmps.rollout.simulate`. ``settle_speed`` (m/s): stop once every moving
    particle has been slower than this for 0.1 s (:func:`jaxmps.observables.settled_stop`,
    checked after each chunk of frames) instead of running to ``t_end``; the summary then
    says ``stopped_settled`` and the time.

    Returns:
        The summary dict (also in ``summary.json``).
    """
    from . import checkpoint
    from .io import TrajectoryWriter, prepare_output_folder, read_trajectory, write_json_atomic
    from .neighbors import make_neighbor_search

    if settle_speed is not None and not (math.isfinite(settle_speed) and settle_speed > 0):
        raise ValueError(f"settle_speed={settle_speed!r} m/s: give a positive speed below which the run counts as "
                         f"settled, e.g. 1e-3")
    out = prepare_output_folder(out_dir)
    t_end = float(scene.info.get("default_t_end", 1.0) if t_end is None else t_end)
    frame_dt = t_end / 50 if frame_dt is None else frame_dt
    print_ = checkpoint.fingerprint(scene, frame_dt=frame_dt, dtype=str(scene.state.position.dtype),
                                    max_dt_halvings=max_dt_halvings, adaptive_courant=adaptive_courant)
    ckpt_path = out / checkpoint.CHECKPOINT_NAME
    start_carry, start_frame = None, 0
    if resume:
        start_carry, start_frame = checkpoint.load(ckpt_path, scene, make_neighbor_search(scene.spec), print_)

    crash_after = int(os.environ.get("JAXMPS_TEST_CRASH_AFTER_CHUNKS", "0"))  # tests: die like kill -9
    chunks_done = [0]

    def on_chunk(carry, frame_index):
        if checkpoints:
            checkpoint.save(ckpt_path, carry, frame_index, print_)
        chunks_done[0] += 1
        if crash_after and chunks_done[0] >= crash_after:
            os._exit(9)
    kind = np.asarray(scene.state.kind)
    summary = dict(
        scene=scene.name, status="running", t_end=t_end, dt=float(scene.params.dt),
        max_dt_halvings=max_dt_halvings, adaptive_courant=adaptive_courant,
        particles={name: int((kind == code).sum()) for code, name in KIND_NAMES.items()} | {"total": int(len(kind))},
        spec=dataclasses.asdict(scene.spec), params=scene.params.as_dict(), info=scene.info, machine=machine_info(),
        # the settings whose spec default is 'auto' or None, as this scene resolves them
        spec_resolved=dict(cg_tol=scene.spec.cg_tol_model, source_time=scene.spec.source_time_model,
                           virtual_pressure=scene.spec.virtual_pressure_model),
    )
    write_json_atomic(out / "summary.json", summary)
    t0 = time.perf_counter()
    error = None
    with TrajectoryWriter(out, scene, resume_frames=start_frame if resume else None) as writer:
        try:
            result = simulate(scene, t_end, frame_dt, writer=writer, progress=progress,
                              frames_per_chunk=frames_per_chunk, start_carry=start_carry, start_frame=start_frame,
                              on_chunk=on_chunk, max_dt_halvings=max_dt_halvings,
                              adaptive_courant=adaptive_courant,
                              stop_when=None if settle_speed is None else obs.settled_stop(settle_speed, 0.1))
        except SimulationError as e:
            error, result = e, e.result
    if resume and result is not None:
        # Observables over the whole run: the frames before the resume are on disk.
        traj = read_trajectory(out)
        result.times = np.asarray(traj["time"])
        result.frames = {k: np.asarray(traj[k]) for k in ("position", "velocity", "pressure")}
    summary["wall_time_total_s"] = time.perf_counter() - t0
    if result is not None:
        d = result.diagnostics
        summary.update(
            steps=result.n_steps, frames=int(len(result.times)), wall_time_s=result.wall_time,
            compile_time_s=result.compile_time, neighbor_reallocations=result.reallocations,
            timed_steps=result.timed_steps, dt_halvings=result.dt_halvings,
            stopped_settled=bool(result.stopped_early), settle_speed=settle_speed,
            t_reached=float(result.times[-1]) if len(result.times) else None,
            wall_per_simulated_second=result.wall_time / result.timed_time if result.timed_time else None,
            diagnostics=dict(
                cg_iterations_mean=float(np.mean(d["cg_iterations_mean"])) if len(result.times) else None,
                cg_iterations_max=int(np.max(d["cg_iterations_max"])) if len(result.times) else None,
                cg_residual_max=float(np.max(d["cg_residual_max"])) if len(result.times) else None,
                courant_max=float(np.max(d["courant_max"])) if len(result.times) else None,
                max_pressure=float(np.max(d["max_pressure"])) if len(result.times) else None,
                # particles that left the domain box and were frozen outside it (see jaxmps.step)
                escaped_particles=int(d["n_escaped"][-1]) if len(result.times) else None,
            ),
            observables=scene_observables(scene, result.times, result.frames) if result.frames else {},
        )
    summary["status"] = "failed" if error else "finished"
    summary["resumed_from_frame"] = start_frame if resume else None
    if error:
        summary["error"] = str(error)
    write_json_atomic(out / "summary.json", summary)
    if pictures and result is not None and len(result.times):
        from . import plot

        plot.plot_run(out, animation=False)
        if scene.name == "dam-break" and "surge_front" in summary.get("observables", {}):
            front_figure(out / "front.png", summary["observables"]["surge_front"])
        if scene.spec.has_solid and scene.spec.dim == 2:
            pile_figure(out / "pile.png", scene, result.frames["position"][-1], float(result.times[-1]))
    if error:
        raise error
    return summary
