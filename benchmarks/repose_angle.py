"""Angle of repose against μ, both normal-force options, spread over perturbed initial conditions.

    python benchmarks/repose_angle.py --quick     # repose heap at l0 = 1 cm (about 10 min on 2 cores)
    python benchmarks/repose_angle.py             # the paper's dam break geometry at l0 = 5 mm, solid

For each μ and each normal force (``stacking``: the paper's C_w W_i; ``pressure``: Coulomb with the
solved pressure) an ensemble of ``--members`` initial conditions (moving particles displaced by up to
±0.05 l0) runs as one compiled batch (its members one after another on the CPU); the table gives the
mean and spread of the robust angle (:func:`jaxmps.observables.repose_angle_deg`), against tan θ = μ
(Glover 1995) and the per-particle force balance (docs/model.md, *Force balance*): the surface row
holds ``sin θ = μ C_w`` with the stacking weight (``μ / 2`` with the pressure), the row below it
``sin θ = μ C_w (2 C_x + 1)`` under the implicit condition and ``sin θ = 2 C_x C_w μ`` with pairwise
contacts.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

import jaxmps
from jaxmps import observables as ob
from jaxmps.calibrate import perturbed_positions
from jaxmps.cli import parse_sets
from jaxmps.neighbors import make_neighbor_search
from jaxmps.rollout import default_vmap_width, make_batch_runner, make_rollout

import common
from common import write


def run(scene_name, options, mus, frictions, members, t_end, stage="implicit", on_row=None, done=()):
    """One row per (normal force, μ); ``on_row(rows)`` is called after each so a long run keeps its rows.

    ``done``: rows of an earlier run of the same configuration; they are kept and not re-run.
    """
    import jax

    rows = list(done)
    for mu in mus:  # both normal forces per μ, so a partial run still compares them
        for friction in frictions:
            if any(r["friction"] == friction and r["mu"] == mu for r in rows):
                continue
            scene = jaxmps.build_scene(scene_name, mu=mu, friction=friction, friction_stage=stage,
                                       **{"granular_model": "paper", **options})
            search = make_neighbor_search(scene.spec)
            nbrs = search.allocate(scene.state.position, extra_capacity=16)
            n_steps = int(round(t_end / float(scene.params.dt)))
            positions = perturbed_positions(scene, members, 0.05, seed=0)

            def make_member(axis_name, scene=scene, nbrs=nbrs, n_steps=n_steps):
                rollout = make_rollout(scene.spec, search, n_steps, axis_name=axis_name)
                return lambda p: rollout(scene.state.replace(position=p), nbrs, scene.params)

            # the members one after another on the CPU (a vmapped batch is slower than a loop there)
            batched = jax.jit(make_batch_runner(make_member, default_vmap_width(1), "ensemble"))
            t0 = time.perf_counter()
            final, flags = batched(positions)
            final.position.block_until_ready()
            wall = time.perf_counter() - t0
            kind = np.asarray(scene.state.kind)
            angles = [ob.repose_angle_deg(np.asarray(final.position[i]), kind, scene.spec.l0) for i in range(members)]
            speeds = [float(np.abs(np.asarray(final.velocity[i])[ob.moving_mask(kind)]).max()) for i in range(members)]
            runouts = [ob.runout_m(np.asarray(final.position[i]), kind, scene.spec.l0) for i in range(members)]
            balance = bulk_limit_deg(friction, mu, options, stage)
            rows.append(dict(friction=friction, mu=mu, angle_mean=float(np.nanmean(angles)),
                             angle_std=float(np.nanstd(angles)), angles=angles, glover_deg=math.degrees(math.atan(mu)),
                             force_balance_deg=balance, max_speed_final=max(speeds), runout_m=float(np.mean(runouts)),
                             flags=np.asarray(flags).tolist(), wall_s=wall))
            print(rows[-1], flush=True)
            if on_row is not None:
                on_row(rows)
    return rows


def _friction_options(options):
    """``options`` with the values its ``granular_model`` sets filled in (the script's default: the paper's)."""
    return {**jaxmps.scenes.GRANULAR_MODELS[options.get("granular_model", "paper")], **options}


def bulk_limit_deg(friction, mu, options, stage):
    """The slope the rows below the surface hold (docs/model.md, *Force balance*) → degrees.

    Stacking weight: under the paper's neighbour-mean condition the row below the surface,
    ``sin θ = μ C_w (2 C_x + 1)``; with pairwise contacts every depth, ``sin θ = 2 C_x C_w μ`` (the
    contacts carry μ times the whole column load). Pressure: the continuum's ``tan θ = μ``.
    """
    if friction != "stacking":
        return math.degrees(math.atan(mu))
    options = _friction_options(options)
    c_w, c_x = float(options.get("c_w", 0.65)), float(options.get("c_x", 1.0))
    load = 2 * c_x * c_w if stage == "pairwise" else c_w * (2 * c_x + 1)
    return math.degrees(math.asin(min(1.0, mu * load)))


def surface_row_deg(friction, mu, options):
    """Steepest slope the surface row holds on its own (docs/model.md, *Force balance*) → degrees.

    A surface particle's normal force is its own weight times ``C_w`` with the stacking weight
    (``sin θ = μ C_w``), and the half particle below its centre, ``m g / 2``, with the pressure
    (``sin θ = μ / 2``); deeper rows hold steeper slopes.
    """
    if options.get("stacking_includes_self", True) is False:
        return 0.0
    load = float(_friction_options(options).get("c_w", 0.65)) if friction == "stacking" else 0.5
    return math.degrees(math.asin(min(1.0, mu * load)))


def report(name_out, config, rows, frictions, expected, machine_info=None):
    """Writes the table of ``rows`` (``expected``: the row count of the complete run)."""
    complete = len(rows) == expected
    rows = sorted(rows, key=lambda r: (frictions.index(r["friction"]), r["mu"]))
    options = config["options"]
    table = [[r["friction"], r["mu"], f"{r['angle_mean']:.2f} ± {r['angle_std']:.2f}",
              f"{int(np.sum(np.isfinite(r['angles'])))} of {len(r['angles'])}", r["glover_deg"],
              surface_row_deg(r["friction"], r["mu"], options), bulk_limit_deg(r["friction"], r["mu"], options,
                                                                               config["stage"]),
              r["max_speed_final"], r["runout_m"], r["wall_s"]] for r in rows]
    write(name_out, dict(config, rows=rows, complete=complete),
          ["normal force", "μ", "θ (deg, mean ± std)", "members with a flank", "tan θ = μ (deg)",
           "surface row (deg)", "bulk (deg)",
           "max speed end (m/s)", "run-out (m)", "wall (s)"], table,
          notes=f"Scene {config['scene']} {options}, t = {config['t_end']} s, friction_stage = {config['stage']}, "
                f"{config['members']} perturbed initial conditions per row. A member without a flank (no 3 surface "
                f"bins between 20 % and 80 % of the crest height: a flat layer) has no angle; mean and spread are over "
                f"the others. 'surface row': the steepest slope a surface particle holds on its own load "
                f"(stacking: sin θ = μ C_w; pressure: sin θ = μ/2, the half particle below its centre); 'bulk': with "
                f"the stacking weight under the implicit condition the next row down (sin θ = μ C_w (2 C_x + 1)), "
                f"with pairwise contacts every depth (sin θ = 2 C_x C_w μ: they carry μ times the whole column "
                f"load), with the pressure the continuum's tan θ = μ (docs/model.md, *Force balance*)."
                + ("" if complete else f" Incomplete: {len(rows)} of {expected} rows so far."),
          machine_info=machine_info)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--members", type=int, default=3)
    ap.add_argument("--stage", default="implicit", help="friction_stage (implicit, pairwise, viscoplastic, ...)")
    ap.add_argument("--frictions", default="stacking,pressure", help="comma-separated normal-force options")
    ap.add_argument("--report-only", action="store_true", help="rewrite the table from the rows of an earlier run")
    ap.add_argument("--resume", action="store_true", help="keep the rows of an earlier run of the same configuration")
    ap.add_argument("--mus", default="0.1,0.2,0.3,0.4,0.6,0.8", help="comma-separated friction coefficients")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="scene or solver option for every row (repeatable), e.g. hard_core_ratio=0.9")
    ap.add_argument("--name", help="result file name (default repose_angle[_quick][_STAGE])")
    args = ap.parse_args()
    mus = [float(m) for m in args.mus.split(",")]
    if args.quick:
        name, options, t_end = "repose", dict(l0=0.01, width=0.12, height=0.12, floor_length=0.8), 1.5
    else:
        name, options, t_end = "dam-break", dict(material="solid", l0=0.005), 2.0
    options.update(parse_sets(name, args.set))
    frictions = args.frictions.split(",")
    name_out = args.name or ("repose_angle" + ("_quick" if args.quick else "")
                             + ("" if args.stage == "implicit" else "_" + args.stage))
    config = dict(scene=name, options=options, t_end=t_end, members=args.members, stage=args.stage)
    done, ran_on = [], None
    if (args.resume or args.report_only) and (common.RESULTS / f"{name_out}.json").exists():
        old = json.loads((common.RESULTS / f"{name_out}.json").read_text())
        if all(old.get(k) == v for k, v in config.items()):
            done = [r for r in old["rows"] if r["mu"] in mus and r["friction"] in frictions]
            ran_on = old.get("machine") if args.report_only else None
            print(f"resuming: {len(done)} rows kept", flush=True)

    expected = len(mus) * len(frictions)
    if args.report_only:
        report(name_out, config, done, frictions, expected, machine_info=ran_on)
        return

    run(name, options, mus, frictions, args.members, t_end, args.stage,
        on_row=lambda rows: report(name_out, config, rows, frictions, expected), done=done)


if __name__ == "__main__":
    main()
