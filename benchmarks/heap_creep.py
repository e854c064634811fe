"""Where a settled heap still moves: the repose heap run towards rest, then held, speeds per grain.

    python benchmarks/heap_creep.py                      # pairwise + hard core at 30 and 300 sweeps, ~5 min
    python benchmarks/heap_creep.py --configs default    # the default implicit solve, for comparison

The repose heap of the test suite (l0 = 1 cm, 0.12 m column, μ = 0.4) runs until
:func:`jaxmps.observables.settled_stop` says it is at rest (max speed < 1 mm/s for 0.1 s) or ``--settle-limit`` (4 s)
have passed, and is then held for 1 s more. For each configuration the table gives the speeds
over the hold (max, the 95th percentile of each frame's speeds at its worst frame, the median),
the largest displacement of a grain over the hold, and where the fastest grains sit: how many
grains are stacked above them within ±l0 (0 = the surface layer). The issue's target for a
settled pile is a max speed below 1 mm/s.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

import jaxmps
from jaxmps import observables as ob
from jaxmps.rollout import simulate

from common import write

HARD_CORE = dict(friction_stage="pairwise", hard_core_ratio=0.9, gradient_correction=False)
# the stacking weight as the load on one column's horizontal plane: a one-column strip, counted whole
COLUMN_LOAD = dict(HARD_CORE, friction_sweeps=60, c_w=1.0, c_x=0.5)
# ... with the hard-core contacts solved together (no overshoot where a grain has several)
CONTACTS = dict(COLUMN_LOAD, hard_core_sweeps=10)
CONFIGS = {
    "default": {},
    "pairwise-hard-core": HARD_CORE,
    "pairwise-hard-core-300-sweeps": dict(HARD_CORE, friction_sweeps=300),
    "pairwise-hard-core-column-load": COLUMN_LOAD,
    "pairwise-hard-core-column-load-contacts": CONTACTS,
    "pairwise-hard-core-column-load-contacts-120-sweeps": dict(CONTACTS, friction_sweeps=120),
    # ... with static friction above kinetic on contacts at rest
    **{f"pairwise-hard-core-column-load-contacts-static-{r}": dict(CONTACTS, static_friction_ratio=r)
       for r in (1.1, 1.2, 1.3)},
}


def run(name, options, l0=0.01, mu=0.4, settle_limit=4.0, hold=1.0, start=None):
    scene = jaxmps.build_scene("repose", l0=l0, width=0.12, height=0.12, floor_length=0.8, mu=mu,
                               **{"granular_model": "paper", **options})
    if start is not None:
        scene = dataclasses.replace(scene, state=scene.state.replace(position=start))
    solid = np.asarray(scene.state.kind) == jaxmps.SOLID
    t0 = time.perf_counter()
    settling = simulate(scene, t_end=settle_limit, frame_dt=0.05, progress=False,
                        stop_when=ob.settled_stop(1e-3, 0.1))
    held = simulate(dataclasses.replace(scene, state=settling.state), t_end=hold, frame_dt=0.05, progress=False,
                    keep_frames=True)
    wall = time.perf_counter() - t0
    position = held.frames["position"][:, solid]
    speed = np.linalg.norm(held.frames["velocity"][:, solid], axis=-1)  # [frames, grains]
    displacement = np.linalg.norm(position[-1] - position[0], axis=-1)
    # grains stacked above each of the five fastest grains of every frame
    above = []
    for f in range(speed.shape[0]):
        x = position[f]
        for i in np.argsort(speed[f])[-5:]:
            above.append(int(np.sum((np.abs(x[:, 0] - x[i, 0]) < l0) & (x[:, 1] > x[i, 1]))))
    row = dict(config=name, options=options, start="lattice" if start is None else "perturbed", settled=bool(settling.stopped_early),
               settle_or_limit_s=float(settling.times[-1]), hold_max_mm_s=float(speed.max() * 1e3),
               hold_p95_worst_frame_mm_s=float(np.percentile(speed, 95, axis=1).max() * 1e3),
               hold_median_mm_s=float(np.median(speed) * 1e3),
               hold_max_displacement_mm=float(displacement.max() * 1e3),
               fastest_grains_above_median=float(np.median(above)),
               fastest_in_surface_layers=float(np.mean(np.asarray(above) <= 1)),
               angle_deg=float(ob.repose_angle_deg(np.asarray(held.state.position), np.asarray(scene.state.kind), l0)),
               wall_s=wall)
    print(row, flush=True)
    return row


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--configs", default="pairwise-hard-core,pairwise-hard-core-300-sweeps",
                        help=f"comma-separated, from {sorted(CONFIGS)}")
    parser.add_argument("--perturbed", type=int, default=0,
                        help="run N starts perturbed by up to 0.05 l0 (seed 5) instead of the lattice start")
    parser.add_argument("--settle-limit", type=float, default=4.0,
                        help="longest settling run (s) before the hold starts")
    parser.add_argument("--lattice", action="store_true", help="with --perturbed, also run the lattice start")
    parser.add_argument("--name", default="heap_creep")
    args = parser.parse_args()
    rows = []
    for c in args.configs.split(","):
        if args.perturbed:
            from jaxmps.calibrate import perturbed_positions

            base = jaxmps.build_scene("repose", l0=0.01, width=0.12, height=0.12, floor_length=0.8, mu=0.4,
                                      **{"granular_model": "paper", **CONFIGS[c]})
            if args.lattice:
                rows.append(run(c, CONFIGS[c], settle_limit=args.settle_limit))
            rows += [run(c, CONFIGS[c], settle_limit=args.settle_limit, start=x)
                     for x in perturbed_positions(base, args.perturbed, 0.05, seed=5)]
        else:
            rows.append(run(c, CONFIGS[c], settle_limit=args.settle_limit))
    header = ["config", "start", "settled (s)", "hold max (mm/s)", "p95, worst frame (mm/s)", "median (mm/s)",
              "max displacement in 1 s (mm)", "fastest 5/frame: grains above (median)",
              "fastest 5/frame in the top 2 layers", "angle (°)", "wall (s)"]
    table = [[r["config"], r["start"], f"{r['settle_or_limit_s']:.2f}" if r["settled"] else f"not by {r['settle_or_limit_s']:.1f}",
              r["hold_max_mm_s"], r["hold_p95_worst_frame_mm_s"], r["hold_median_mm_s"],
              r["hold_max_displacement_mm"], r["fastest_grains_above_median"],
              f"{100 * r['fastest_in_surface_layers']:.0f} %", r["angle_deg"], r["wall_s"]] for r in rows]
    notes = ("Repose heap, l0 = 1 cm, 0.12 x 0.12 m column, mu = 0.4, lattice or perturbed start (column start), run until settled "
             f"(max speed < 1 mm/s for 0.1 s) or {args.settle_limit:g} s, then held 1 s (frames every 0.05 s). "
             "'pairwise-hard-core': friction_stage=pairwise, hard_core_ratio=0.9, gradient_correction=False "
             "(30 friction sweeps, the default count); '-column-load': c_w=1, c_x=0.5 (the strip one column wide, its load "
             "counted whole), 60 sweeps; '-contacts': hard_core_sweeps=10; '-static-1.1' / '-static-1.2' / '-static-1.3': static_friction_ratio=1.1 / 1.2 / 1.3. 'perturbed': moving particles displaced by up to 0.05 l0 (seed 5).")
    write(args.name, dict(rows=rows), header, table, notes)


if __name__ == "__main__":
    main()
