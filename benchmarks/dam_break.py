"""Dam break at the paper's resolution: surge front against Koshizuka & Oka, cost per simulated second.

    python benchmarks/dam_break.py [--l0 0.005] [--t-end 0.26] [--float64] [--stepping both|adaptive|fixed]
        [--courant 0.2] [--max-dt-halvings 0] [--set NAME=VALUE ...] [--name dam_break]

Writes results/dam_break.json and .md (+ dam_break_front.png, of the first run: the adaptive step that
``jaxmps run dam-break`` takes by default, unless ``--stepping fixed``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402


def run(l0: float, t_end: float, float64: bool = False, max_dt_halvings: int = 0, courant: float | None = None,
        adaptive_courant: float | None = None, **options):
    """One dam break; ``courant`` sets dt as a Courant number at the scene's speed scale sqrt(2 g H)
    (with ``adaptive_courant``, the cap of the adaptive step; without ``courant`` the cap is
    :func:`jaxmps.scenes.adaptive_stepping`'s, as ``jaxmps run`` sets it)."""
    import jax

    if float64:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import jaxmps
    from jaxmps import observables as obs

    if courant is not None:  # (1 - 1e-6): Courant 0.4 sits on the input limit
        options["dt"] = courant * l0 / jaxmps.build_scene("dam-break", l0=l0).info["speed_scale"] * (1 - 1e-6)
    scene = jaxmps.build_scene("dam-break", l0=l0, dtype=jnp.float64 if float64 else jnp.float32, **options)
    if adaptive_courant is not None and courant is None and "dt" not in options:
        from jaxmps.scenes import adaptive_stepping

        scene, _ = adaptive_stepping(scene, courant=adaptive_courant)  # the cap as `jaxmps run` sets it
    result, error = common.simulate_to_failure(scene, t_end, frame_dt=0.0025, progress=False,
                                               max_dt_halvings=max_dt_halvings, adaptive_courant=adaptive_courant)
    kind = np.asarray(scene.state.kind)
    report = obs.dam_break_report(result.times, result.frames["position"], kind, l0, scene.info["column_width"],
                                  tank_width=scene.info["tank_size"][0])
    # The chunk that compiled (the first; before 85af90b also a shorter last one) is timed apart: cost over the other steps
    # (NaN when every chunk compiled: too short a t_end has no cost to report).
    steps_timed = result.timed_steps
    timed_sim_s = result.timed_time
    return dict(
        l0=l0, float64=float64, options=options, max_dt_halvings=max_dt_halvings, dt_halvings=result.dt_halvings,
        adaptive_courant=adaptive_courant,
        dt_min=float(np.min(result.diagnostics["dt"])) if len(result.times) else None,
        particles=int(len(kind)), fluid=int((kind == 0).sum()),
        dt=float(scene.params.dt), steps=result.n_steps, simulated_s=float(result.times[-1]) if len(result.times) else 0,
        compile_s=result.compile_time, wall_s_after_compile=result.wall_time,
        steps_timed=steps_timed,
        wall_per_simulated_second=result.wall_time / timed_sim_s if steps_timed else float("nan"),
        ms_per_step=1e3 * result.wall_time / steps_timed if steps_timed else float("nan"),
        cg_iterations_mean=float(np.mean(result.diagnostics["cg_iterations_mean"])),
        cg_iterations_max=int(np.max(result.diagnostics["cg_iterations_max"])),
        front=report, error=error,
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--l0", type=float, default=0.005)
    ap.add_argument("--t-end", type=float, default=0.26)
    ap.add_argument("--float64", action="store_true")
    ap.add_argument("--courant", type=float, default=None,
                    help="time step as a Courant number at sqrt(2 g H) (default: the scene's, 0.2), for the fixed "
                         "step only")
    ap.add_argument("--max-dt-halvings", type=int, default=0, help="of the fixed step; see jaxmps.simulate "
                    "(default 0: fixed dt)")
    ap.add_argument("--stepping", default="both", choices=["both", "adaptive", "fixed"],
                    help="adaptive: as `jaxmps run dam-break` steps it by default (Courant 0.3 under the Courant-0.3 "
                         "cap, 4 halvings); fixed: the scene's dt (or --courant); both (default): one row each")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="a scene or spec setting, as `jaxmps run --set` takes it (e.g. projection=exact)")
    ap.add_argument("--name", default="dam_break", help="results file stem")
    args = ap.parse_args()
    from jaxmps.cli import parse_sets

    options = parse_sets("dam-break", args.set)
    from jaxmps.scenes import ADAPTIVE_COURANT, ADAPTIVE_MAX_DT_HALVINGS

    runs = []
    if args.stepping in ("both", "adaptive"):
        runs.append(("adaptive (`jaxmps run` default)",
                     run(args.l0, args.t_end, args.float64, max_dt_halvings=ADAPTIVE_MAX_DT_HALVINGS,
                         adaptive_courant=ADAPTIVE_COURANT, **options)))
    if args.stepping in ("both", "fixed"):
        runs.append(("fixed" + (f" C{args.courant:g}" if args.courant else " C0.2"),
                     run(args.l0, args.t_end, args.float64, max_dt_halvings=args.max_dt_halvings,
                         courant=args.courant, **options)))
    rows, notes = [], ("Front Z = x/L (L = 0.15 m) against T = t sqrt(2g/L); mean |dZ| against Koshizuka & Oka's MPS "
                       "curve over T in [0.4, 2.9]; RMS relative error against the experiments over T in [0.4, 3.0]. "
                       "dt: the fixed step, or the adaptive step's cap (its smallest step in the notes). "
                       + (f"Settings: {', '.join(f'{k}={v}' for k, v in options.items())}. " if options else ""))
    for label, r in runs:
        ko = r["front"]["vs_koshizuka_oka_mps"]
        rows.append([label, r["l0"], r["particles"], r["dt"], r["steps"], r["ms_per_step"],
                     r["wall_per_simulated_second"], r["compile_s"], r["cg_iterations_mean"], ko["mean_abs"],
                     r["front"]["vs_martin_moyce"]["rms_relative"],
                     r["front"]["vs_koshizuka_oka_experiment"]["rms_relative"]])
        notes += (f"{label}: " + (f"{r['dt_halvings']} halvings (max {r['max_dt_halvings']}), " if r["max_dt_halvings"]
                                  else "") + f"smallest dt {r['dt_min']:.4g} s"
                  + (f"; run error: {r['error']}" if r["error"] else "") + ". ")
    common.write(args.name, dict(runs=[dict(r, stepping=label) for label, r in runs]),
                 ["stepping", "l0 (m)", "particles", "dt (s)", "steps", "ms/step", "wall s per sim s",
                  "compiling chunks (s)", "CG it/step", "mean abs dZ vs K&O MPS", "RMS rel vs Martin-Moyce",
                  "RMS rel vs K&O exp"], rows, notes.strip())
    import matplotlib

    matplotlib.use("Agg")
    from jaxmps.record import front_figure

    front_figure(common.RESULTS / f"{args.name}_front.png", runs[0][1]["front"])


if __name__ == "__main__":
    main()
