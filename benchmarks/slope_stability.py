"""Static slope stability: which pre-formed slopes each friction solve holds, against tan θ = μ.

    python benchmarks/slope_stability.py          # l0 = 1 cm, 0.5 s, about 15 min on 2 cores
    python benchmarks/slope_stability.py --stages pairwise --set granular_model=coulomb \
        --slopes 30,35,40,45,50,55 --mus 0.4,0.6,0.8 --name slope_stability_coulomb

A heap with flanks at ``slope_deg`` starts at rest (the ``slope`` scene). For each friction solve
(``implicit``: the paper's neighbour-mean static condition; ``pairwise``: Coulomb friction at
contact pairs) and each slope, one vmapped rollout runs the μ values side by side. A slope *holds*
when fewer than 5 % of the particles moved more than l0/2; otherwise the table gives the angle it
slumped to. Coulomb's law (Glover 1995) says a slope holds for tan θ < μ. The pairwise contacts
carry ``μ N`` per column with ``N = 2 C_x C_w`` times the column's weight (docs/model.md, *Force
balance*); that load is the whole weight, not its part normal to the slope, so the model's own limit
is ``sin θ = 2 C_x C_w μ`` (the table's 'pairwise limit').
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time

import numpy as np

import jaxmps
from jaxmps import observables as ob
from jaxmps.neighbors import make_neighbor_search
from jaxmps.cli import parse_sets
from jaxmps.rollout import make_rollout

from common import write


def run(stages, slopes, mus, l0, height, t_end, options=None):
    import jax
    import jax.numpy as jnp

    rows = []
    for stage in stages:
        for slope in slopes:
            scene = jaxmps.build_scene("slope", l0=l0, slope_deg=slope, height=height, friction_stage=stage,
                                       **{"granular_model": "paper", **(options or {})})
            search = make_neighbor_search(scene.spec)
            nbrs = search.allocate(scene.state.position, extra_capacity=16)
            n_steps = int(round(t_end / float(scene.params.dt)))
            rollout = make_rollout(scene.spec, search, n_steps, axis_name="ensemble")
            batched = jax.jit(jax.vmap(lambda mu: rollout(scene.state, nbrs, dataclasses.replace(scene.params, mu=mu)),
                                       axis_name="ensemble"))
            t0 = time.perf_counter()
            final, flags = batched(jnp.asarray(mus, scene.params.mu.dtype))
            final.position.block_until_ready()
            wall = time.perf_counter() - t0
            kind = np.asarray(scene.state.kind)
            moving = ob.moving_mask(kind)
            start = np.asarray(scene.state.position)[moving]
            for i, mu in enumerate(mus):
                pos = np.asarray(final.position[i])
                moved = float(np.mean(np.linalg.norm(pos[moving] - start, axis=1) > 0.5 * l0))
                rows.append(dict(stage=stage, slope_deg=slope, mu=mu, coulomb_holds=math.tan(math.radians(slope)) < mu,
                                 c_w=float(scene.params.c_w), c_x=float(scene.params.c_x),
                                 holds=moved < 0.05, moved_fraction=moved,
                                 final_angle_deg=ob.repose_angle_deg(pos, kind, l0),
                                 max_speed_final=float(np.abs(np.asarray(final.velocity[i])[moving]).max()),
                                 n_particles=int(moving.sum()), flags=int(np.asarray(flags)[i]), wall_s=wall))
                print(rows[-1], flush=True)
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--l0", type=float, default=0.01)
    ap.add_argument("--t-end", type=float, default=0.5)
    ap.add_argument("--stages", default="implicit,pairwise,viscoplastic",
                    help="comma-separated friction_stage values to compare")
    ap.add_argument("--height", type=float, default=0.08, help="crest height of the heap (m)")
    ap.add_argument("--slopes", default="10,20,30,40", help="comma-separated flank angles (degrees)")
    ap.add_argument("--mus", default="0.2,0.4,0.8", help="comma-separated friction coefficients")
    ap.add_argument("--name", default="slope_stability", help="results file name (without extension)")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="scene or solver option for every heap (repeatable), e.g. hard_core_ratio=0.9")
    args = ap.parse_args()
    options = parse_sets("slope", args.set)
    stages, height = args.stages.split(","), args.height
    slopes = [float(s) for s in args.slopes.split(",")]
    mus = [float(m) for m in args.mus.split(",")]
    rows = run(stages, slopes, mus, args.l0, height, args.t_end, options)
    c_w, c_x = rows[0]["c_w"], rows[0]["c_x"]
    header = ["friction solve", "μ", "tan⁻¹ μ (deg)", "pairwise limit sin⁻¹(2 C_x C_w μ) (deg)"] + [
        f"{s:g}° slope" for s in slopes]
    table = []
    for stage in stages:
        for mu in mus:
            cells = []
            for s in slopes:
                r = next(r for r in rows if r["stage"] == stage and r["mu"] == mu and r["slope_deg"] == s)
                cells.append("holds" if r["holds"] else f"slumps to {r['final_angle_deg']:.1f}°")
            limit = math.degrees(math.asin(min(1.0, 2 * c_x * c_w * mu)))
            table.append([stage, mu, f"{math.degrees(math.atan(mu)):.1f}", f"{limit:.1f}"] + cells)
    write(args.name, dict(l0=args.l0, t_end=args.t_end, height=height, options=options, rows=rows), header, table,
          notes=f"Scene slope, heap height {height} m, l0 = {args.l0} m, {args.t_end} s from rest; stacking-weight "
                f"normal force, C_w = {c_w:g}, C_x = {c_x:g}, own weight counted. 'holds': fewer than 5 % of the "
                f"particles moved more than l0/2. 'pairwise limit': the slope the pairwise contacts hold when each "
                f"column's contacts carry μ times 2 C_x C_w its weight (docs/model.md, *Force balance*)."
                + (f" Options: {options}." if options else ""))


if __name__ == "__main__":
    main()
