"""Share of the stacking weight (and of each friction solve) in the solid step, at ~2k and ~50k particles.

    python benchmarks/stacking_cost.py
    python benchmarks/stacking_cost.py --scales 1        # the quick suite's size

The solid dam break (the paper's geometry at l0 = 5 mm, scaled up for the large size). Times, after
compilation, the O(n log n) stacking weight alone and the whole step with the implicit, the
pairwise and the viscoplastic friction solves, over the same steps from the start of the collapse.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402


def timed(fn, *args, repeat):
    import jax

    jax.block_until_ready(fn(*args))
    t0 = time.perf_counter()
    for _ in range(repeat):
        out = fn(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / repeat


def measure(scale, repeat):
    import jax
    import jax.numpy as jnp

    import jaxmps
    from jaxmps.neighbors import make_neighbor_search
    from jaxmps.physics.friction import stacking_weight
    from jaxmps.step import make_step

    rows = {}
    for stage in ("implicit", "pairwise", "viscoplastic"):
        scene = jaxmps.build_scene("dam-break", material="solid", l0=0.005, width=0.15 * scale, height=0.30 * scale,
                                   tank_width=0.60 * scale, tank_height=0.45 * scale, friction_stage=stage,
                                   granular_model="paper")
        spec, params, state = scene.spec, scene.params, scene.state
        search = make_neighbor_search(spec)
        nbrs = search.allocate(state.position, extra_capacity=8)
        step = jax.jit(make_step(spec, search))
        rows[f"step_{stage}_ms"] = 1e3 * timed(lambda s: step(s, nbrs, params)[0].position, state, repeat=repeat)
    solid = state.kind == jaxmps.SOLID
    weight = jax.jit(lambda p: stacking_weight(p, solid, 1.0, 9.81, params.c_x, spec.l0, spec.domain_lo,
                                               spec.domain_hi))
    rows["stacking_ms"] = 1e3 * timed(weight, state.position, repeat=repeat)
    rows["n_particles"] = int(state.position.shape[0])
    rows["n_solid"] = int(jnp.sum(solid))
    rows["stacking_share_implicit"] = rows["stacking_ms"] / rows["step_implicit_ms"]
    rows["stacking_share_pairwise"] = rows["stacking_ms"] / rows["step_pairwise_ms"]
    print(rows, flush=True)
    return rows


def main():
    import argparse

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scales", default="1,5",
                    help="comma-separated scale factors of the paper geometry (1: 3,032 particles, 5: 51,032)")
    args = ap.parse_args()
    scales = [float(s) for s in args.scales.split(",")]
    # fewer repeats where a step takes a second or more
    results = [measure(scale, 20 if scale <= 1.5 else 5 if scale <= 3 else 3) for scale in scales]
    sizes = ", ".join(f"{s:g}×" for s in scales)
    table = [[r["n_particles"], r["n_solid"], f"{r['stacking_ms']:.2f}", f"{r['step_implicit_ms']:.1f}",
              f"{r['stacking_share_implicit']:.1%}", f"{r['step_pairwise_ms']:.1f}", f"{r['step_viscoplastic_ms']:.1f}"]
             for r in results]
    common.write("stacking_cost", dict(rows=results),
                 ["particles", "solid", "stacking weight (ms)", "step, implicit friction (ms)", "stacking share",
                  "step, pairwise friction (ms)", "step, viscoplastic friction (ms)"], table,
                 notes=f"Solid dam break at l0 = 5 mm (the paper geometry scaled {sizes} in each direction), one "
                       "step from rest, timed after compilation; the step includes the CG pressure solve.")


if __name__ == "__main__":
    main()
