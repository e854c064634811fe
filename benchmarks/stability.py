"""Numerical stability stress tests, one row each: passed or not, with the figure.

    python benchmarks/stability.py            # paper resolution (~35 min on 2 cores)
    python benchmarks/stability.py --quick    # reduced sizes and times (~2.5 min)
    python benchmarks/stability.py --only 1,3 --set lattice=hexagonal --set surface_beta=0.9 \
        --set hide_dry_walls=True --name stability_still_water_close_packed_dry   # the still-water rows at a setting

1. Still water for 20 s at l0 = 5 mm (0.3 x 0.3 m): mean bottom pressure within 2 % of rho g (H - y),
   its standard deviation over time below 2 %, spurious speed below 1 % of sqrt(gH), no penetration.
2. Courant sweep up to failure (dam break to 0.5 s, through the far-wall impact) for both pressure
   sources: the largest Courant number that runs, and whether the failing one stops with a
   SimulationError and finite frames (never NaN frames). The input check refuses dt above Courant
   0.4 at the scene's speed scale; to find where the solver itself breaks the sweep sets dt on the
   parameters past that check.
3. Perturbed-lattice start: still water with every fluid particle moved by up to +-0.1 l0.
4. A settled granular pile held for 10 s: a pre-formed 20 deg heap at mu = 0.8 (which holds it), its
   creep speed over the last 5 s and the largest displacement, graded for the two granular models
   (``granular_model`` "paper", the default, and "coulomb"), and as figures for the plain pairwise
   solve, the coulomb model's friction without its hard core, column load and static friction.
5. High impact: the dam break hitting the far wall, continued to 3 s: the largest pressure and the
   particles that leave the tank, stepped as ``jaxmps run dam-break`` steps it (adaptively, Courant
   0.3 under the Courant-0.3 cap); the fixed Courant-0.2 step's run is a figure row.

Writes results/stability.json and .md (results/quick/ via run_all.py --quick).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
import still_water  # noqa: E402


def _run(scene, t_end, frame_dt, progress=True, **stepping):
    result, error = common.simulate_to_failure(scene, t_end, frame_dt=frame_dt, progress=progress, **stepping)
    return result, error and error.splitlines()[0]


def still(l0, size, t_end, settle, perturb=0.0, seed=0, options=None):
    import jax.numpy as jnp

    import jaxmps

    scene = jaxmps.build_scene("hydrostatic", l0=l0, width=size, height=size, **(options or {}))
    if perturb:
        kind = np.asarray(scene.state.kind)
        rng = np.random.default_rng(seed)
        pos = np.array(scene.state.position)
        fluid = kind == jaxmps.FLUID
        pos[fluid] += rng.uniform(-perturb * l0, perturb * l0, size=pos[fluid].shape)
        pos[fluid] = np.clip(pos[fluid], 0.5 * l0 * (1 - perturb), None)
        scene = dataclasses.replace(scene, state=dataclasses.replace(scene.state, position=jnp.asarray(pos, scene.state.position.dtype)))
    return still_water.measure(scene, t_end, settle)


def courant_sweep(l0, courants, sources, t_end, courant_max=None):
    """Ascending Courant numbers until the first failure, per source; ``courant_max`` relaxes the run-time guard."""
    import jax.numpy as jnp

    import jaxmps

    out = []
    guard = {} if courant_max is None else dict(courant_max=courant_max)
    for source in sources:
        for c in courants:
            scene = jaxmps.build_scene("dam-break", l0=l0, pressure_source=source, **guard)
            dt = c * l0 / scene.info["speed_scale"]
            scene = dataclasses.replace(scene, params=dataclasses.replace(scene.params,
                                                                          dt=jnp.asarray(dt, scene.params.dt.dtype)))
            result, error = _run(scene, t_end, frame_dt=max(0.01, dt), progress=False)
            finite = bool(np.isfinite(result.frames["position"]).all() and np.isfinite(result.frames["pressure"]).all())
            out.append(dict(source=source, courant=c, dt=dt, guard=courant_max or scene.spec.courant_max, reached_s=float(result.times[-1]) if len(result.times) else 0.0,
                            error=error, frames_finite=finite))
            print(f"  source={source} C={c} guard={out[-1]['guard']}: reached {out[-1]['reached_s']:.3f} s, "
                  f"{'ok' if error is None else error[:100]}", flush=True)
            if error is not None:
                break  # larger Courant numbers fail too; the first failure is the figure
    return out


# the pile's solves: scene options, and whether the rows are graded (the two granular models) or figures
# (plain pairwise friction: one part of the coulomb model, docs/model.md, *The hard core of grains*)
PILE_SOLVES = {
    "implicit": (dict(granular_model="paper"), True),
    "pairwise": (dict(friction_stage="pairwise", granular_model="paper"), False),
    "coulomb": (dict(granular_model="coulomb"), True),
}


def pile(l0, hold, solve):
    import jaxmps

    scene = jaxmps.build_scene("slope", l0=l0, slope_deg=20.0, height=0.08, mu=0.8, **PILE_SOLVES[solve][0])
    kind = np.asarray(scene.state.kind)
    result, error = _run(scene, hold, frame_dt=0.05)
    solid = kind == jaxmps.SOLID
    start = np.asarray(scene.state.position)[solid]
    late = result.times >= hold / 2
    speed = np.linalg.norm(result.frames["velocity"][late][:, solid], axis=-1)
    moved = np.linalg.norm(result.frames["position"][-1][solid] - start, axis=-1)
    return dict(solve=solve, l0=l0, hold_s=hold, particles=int(solid.sum()), error=error,
                reached_s=float(result.times[-1]), creep_speed_mean=float(speed.mean()), creep_speed_max=float(speed.max()),
                displacement_max_over_l0=float(moved.max() / l0), moved_over_half_l0=float(np.mean(moved > 0.5 * l0)))


def impact(l0, t_end, adaptive=True):
    """The dam break to ``t_end``: as ``jaxmps run dam-break`` steps it (``adaptive``), or at the fixed step."""
    import jaxmps
    from jaxmps.scenes import adaptive_stepping

    scene = jaxmps.build_scene("dam-break", l0=l0)
    stepping = {}
    if adaptive:
        scene, stepping = adaptive_stepping(scene)
    kind = np.asarray(scene.state.kind)
    result, error = _run(scene, t_end, frame_dt=0.01, **stepping)
    fluid = kind == jaxmps.FLUID
    width, height = scene.info["tank_size"]
    pos = result.frames["position"][:, fluid]
    # Outside the tank at the end: either over the wall tops (a splash; once out of the domain box the
    # solver parks it at rest, see jaxmps.step) or through a wall (a particle that never rose above the
    # wall tops, a boundary failure).
    outside = (pos[-1, :, 0] < -0.5 * l0) | (pos[-1, :, 0] > width + 0.5 * l0) | (pos[-1, :, 1] < -0.5 * l0)
    was_above = np.any(pos[..., 1] > height, axis=0)
    escaped_final = int((outside & ~was_above).sum())
    over_the_top = int((outside & was_above).sum())
    above = int((pos[-1][:, 1] > height).sum())
    p_fluid = result.frames["pressure"][:, fluid]
    rho, g, H = float(scene.params.rho), 9.81, scene.info["column_height"]
    return dict(l0=l0, t_end=t_end, reached_s=float(result.times[-1]), error=error, fluid=int(fluid.sum()),
                max_pressure_pa=float(p_fluid.max()), max_pressure_over_rho_g_H=float(p_fluid.max() / (rho * g * H)),
                max_frame_pressure_diag_pa=float(np.max(result.diagnostics["max_pressure"])),
                escaped_through_walls_final=escaped_final, above_wall_tops_final=above,
                left_over_wall_tops_final=over_the_top,
                left_domain_final=int(result.diagnostics["n_escaped"][-1]) if len(result.times) else 0,
                frames_finite=bool(np.isfinite(pos).all()), wall_s=result.wall_time, stepping=stepping,
                steps=result.n_steps, dt_halvings=result.dt_halvings,
                courant_max=float(np.max(result.diagnostics["courant_max"])) if len(result.times) else None)


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", default="1,2,3,4,5",
                    help="comma-separated test numbers; a subset writes results/stability_only_N[_M...].json/.md")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="a setting of the still-water rows (1 and 3), e.g. lattice=hexagonal; the results "
                         "file takes --name")
    ap.add_argument("--name", default=None, help="results file stem (default stability[_only_N...])")
    args = ap.parse_args()
    q = args.quick
    from jaxmps.cli import parse_sets

    options = parse_sets("hydrostatic", args.set)
    only = {int(k) for k in args.only.split(",")}
    if not only <= {1, 2, 3, 4, 5}:
        ap.error(f"--only {args.only}: the tests are numbered 1-5")
    l0_fluid = 0.01 if q else 0.005
    results, rows = {}, []

    if 1 in only:
        print("[1] still water", flush=True)
        sw = still(l0_fluid, 0.2 if q else 0.3, 5.0 if q else 20.0, 1.0, options=options)
        results["still_water"] = sw
        for name, value, target, ok in still_water.rows_of(sw):
            rows.append([f"1 still water {sw['t_end']:g} s: {name}", value, target, ok])

    if 2 in only:
        print("[2] Courant sweep", flush=True)
        courants = (0.05, 0.1, 0.2, 0.3, 0.4, 0.6, 0.8, 1.0)
        sweep_l0 = 0.01  # both modes: ~30 runs of 0.5 s; at 5 mm the small Courant numbers alone take minutes each
        # quick: the default and its neighbours under the guard, and where the solver breaks without it
        guarded = courant_sweep(sweep_l0, (0.1, 0.2, 0.3) if q else courants, ("mixed", "original"), 0.5)
        relaxed = courant_sweep(sweep_l0, (0.4, 0.6, 0.8) if q else courants, ("mixed", "original"), 0.5,
                                courant_max=5.0)
        results["courant_sweep"] = dict(guarded=guarded, guard_relaxed=relaxed)
        for source in ("mixed", "original"):
            runs = [r for r in guarded if r["source"] == source]
            good = [r["courant"] for r in runs if r["error"] is None]
            bad = [r for r in runs if r["error"] is not None]
            clean = all(r["frames_finite"] for r in bad) and all(r["error"].startswith("run stopped") for r in bad)
            rows.append([f"2 Courant sweep, {source} source: largest C that runs 0.5 s (guard 0.5)",
                         max(good) if good else "none", ">= 0.2 (default)", bool(good) and max(good) >= 0.2])
            rows.append([f"2 Courant sweep, {source} source: failure is a clear error, frames finite",
                         (f"C={bad[0]['courant']}: " + bad[0]["error"][:90]) if bad else f"no failure up to C={max(r['courant'] for r in runs)}",
                         "SimulationError, no NaN", clean])
            loose = [r for r in relaxed if r["source"] == source]
            survived = [r["courant"] for r in loose if r["error"] is None]
            broke = [r for r in loose if r["error"] is not None]
            rows.append([f"2 Courant sweep, {source} source, guard relaxed to 5: largest C that runs / first that breaks",
                         f"{max(survived) if survived else 'none'} / "
                         + (f"C={broke[0]['courant']}: {broke[0]['error'][:70]}" if broke else "none"), "(figure)", ""])

    if 3 in only:
        print("[3] perturbed lattice", flush=True)
        pl = still(0.01 if q else l0_fluid, 0.2 if q else 0.3, 2.0 if q else 5.0, 1.0, perturb=0.1, options=options)
        results["perturbed_lattice"] = pl
        rows.append([f"3 perturbed lattice (+-0.1 l0): runs {pl['t_end']:g} s, finite", pl["error"] or "ok", "no error",
                     pl["error"] is None and pl["all_finite"]])
        rows.append(["3 perturbed lattice: mean bottom pressure / rho g (H-y)", pl["bottom_pressure_mean"], "within 0.98-1.02",
                     abs(pl["bottom_pressure_mean"] - 1) < 0.02])
        rows.append(["3 perturbed lattice: max spurious speed / sqrt(gH)", pl["spurious_speed_max_over_sqrt_gH"], "< 0.01",
                     pl["spurious_speed_max_over_sqrt_gH"] < 0.01])

    if 4 in only:
        print("[4] settled pile", flush=True)
        hold = 2.0 if q else 10.0
        results["pile"] = []
        for solve, (_, graded_solve) in PILE_SOLVES.items():
            if q and not graded_solve:
                continue  # a figure, not graded: the full mode's
            p = pile(0.01, hold, solve)
            results["pile"].append(p)
            rows.append([f"4 pile 20 deg, mu 0.8, {solve}: creep speed over the last {hold / 2:g} s (m/s, mean / max)",
                         f"{p['creep_speed_mean']:.2e} / {p['creep_speed_max']:.2e}",
                         "mean < 1e-3" if graded_solve else "(figure)",
                         (p["error"] is None and p["creep_speed_mean"] < 1e-3) if graded_solve else ""])
            rows.append([f"4 pile {solve}: largest displacement / l0 after {hold:g} s", p["displacement_max_over_l0"],
                         "< 0.5" if graded_solve else "(figure)",
                         p["displacement_max_over_l0"] < 0.5 if graded_solve else ""])

    if 5 in only:
        print("[5] high impact", flush=True)
        im = impact(l0_fluid, 1.0 if q else 3.0)
        fixed = None if q else impact(l0_fluid, 3.0, adaptive=False)  # a figure, not graded: the full mode's
        results["impact"], results["impact_fixed_step"] = im, fixed
        rows.append([f"5 dam break to {im['t_end']:g} s as `jaxmps run` steps it (adaptive C0.3): runs, frames finite",
                     im["error"] or f"ok ({im['steps']} steps, max Courant {im['courant_max']:.2f})", "no error",
                     im["error"] is None and im["frames_finite"]])
        if fixed is not None:
            rows.append([f"5 dam break to {fixed['t_end']:g} s at the fixed Courant-0.2 step: runs, frames finite",
                         fixed["error"] or f"ok ({fixed['steps']} steps, max Courant {fixed['courant_max']:.2f})",
                         "(figure)", ""])
        rows.append(["5 max fluid pressure / rho g H (column)", im["max_pressure_over_rho_g_H"], "finite (figure)",
                     math.isfinite(im["max_pressure_over_rho_g_H"])])
        rows.append(["5 particles through a wall (final frame)", im["escaped_through_walls_final"], "0",
                     im["escaped_through_walls_final"] == 0])
        rows.append(["5 particles above the wall tops (final frame)", im["above_wall_tops_final"], "(figure)", ""])
        rows.append(["5 particles that splashed out over the wall tops / left the domain (final frame)",
                     f"{im['left_over_wall_tops_final']} / {im['left_domain_final']}", "(figure)", ""])

    passed = sum(1 for r in rows if r[3] is True)
    graded = sum(1 for r in rows if isinstance(r[3], bool))
    settings = f" Still-water settings: {', '.join(f'{k}={v}' for k, v in options.items())}." if options else ""
    notes = (f"{'Quick' if q else 'Full'} mode: fluid l0 = {l0_fluid} m.{settings} {passed} of {graded} graded rows pass. "
             "Creep and displacement are of the solid particles; 'above the wall tops' counts fluid that splashed over "
             "the 0.45 m walls (the tank is open), not a failure, including the particles parked at rest outside the "
             "domain where they left it (which they mostly do in the air, through its side faces).")
    name = args.name or ("stability" if only == {1, 2, 3, 4, 5} else "stability_only_" + "_".join(map(str, sorted(only))))
    common.write(name, dict(quick=q, only=sorted(only), options=options, results=results, passed=passed, graded=graded),
                 ["test", "figure", "target", "passed"], rows, notes)


if __name__ == "__main__":
    main()
