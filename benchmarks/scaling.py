"""Cost per step against particle count (dam break, 2D), with a log-log fit.

    python benchmarks/scaling.py [--quick] [--preconditioner jacobi|multigrid]

Each size is the paper's geometry scaled up (column L × 2L in a 4L tank at
l0 = 0.005 m): ~2k to ~50k particles. Timed after compilation over a fixed
number of steps from the start of the collapse.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402


def time_size(scale: float, steps: int = 40, preconditioner: str = "auto"):
    import jax

    import jaxmps
    from jaxmps.neighbors import make_neighbor_search
    from jaxmps.rollout import init_carry, make_chunk_runner

    scene = jaxmps.build_scene("dam-break", l0=0.005, width=0.15 * scale, height=0.30 * scale,
                               tank_width=0.60 * scale, tank_height=0.45 * scale, cg_preconditioner=preconditioner)
    search = make_neighbor_search(scene.spec)
    nbrs = search.allocate(scene.state.position, extra_capacity=8)
    run = make_chunk_runner(scene.spec, search, steps_per_frame=steps // 2, frames_per_chunk=2)
    carry = init_carry(scene.state, nbrs)
    t0 = time.perf_counter()
    carry, _, _ = run(carry, scene.params)
    jax.block_until_ready(carry)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    carry, _, diag = run(carry, scene.params)
    jax.block_until_ready(carry)
    elapsed = time.perf_counter() - t0
    return dict(particles=scene.state.n_particles, fluid=int((np.asarray(scene.state.kind) == 0).sum()),
                ms_per_step=1e3 * elapsed / steps, compile_s=compile_s,
                cg_iterations=float(np.mean(np.asarray(diag.cg_iterations_mean))),
                flags=int(carry.flags))


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="three sizes only")
    ap.add_argument("--preconditioner", default="auto", choices=["auto", "jacobi", "multigrid"],
                    help="CG preconditioner (default: the solver's; others write results/scaling_NAME.*)")
    args = ap.parse_args()
    scales = [1.0, 2.0, 3.0] if args.quick else [0.8, 1.0, 1.5, 2.0, 3.0, 4.0, 4.8]
    rows, results = [], []
    for s in scales:
        r = time_size(s, preconditioner=args.preconditioner)
        results.append(r)
        rows.append([r["particles"], r["fluid"], r["ms_per_step"], r["ms_per_step"] * 1e3 / r["particles"],
                     r["cg_iterations"], r["compile_s"]])
        print(rows[-1], flush=True)
    n = np.array([r["particles"] for r in results], float)
    t = np.array([r["ms_per_step"] for r in results])
    slope, _ = np.polyfit(np.log(n), np.log(t), 1)
    per_it = t / np.array([r["cg_iterations"] for r in results])
    slope_it, _ = np.polyfit(np.log(n), np.log(per_it), 1)
    notes = (f"CG preconditioner: {args.preconditioner}. log-log slope of ms/step against particles: {slope:.3f} (target <= 1.15); of ms per CG iteration "
             f"(cost at fixed iteration count): {slope_it:.3f}. With Jacobi alone the CG iterations grow with "
             f"resolution (the condition number grows like N), which is most of any excess; 'auto' uses multigrid "
             f"from 2,000 pressure rows.")
    name = "scaling" if args.preconditioner == "auto" else f"scaling_{args.preconditioner}"
    common.write(name, dict(sizes=results, slope=slope, slope_per_cg_iteration=slope_it),
                 ["particles", "fluid", "ms/step", "us/particle-step", "CG it/step", "compile (s)"], rows, notes)


if __name__ == "__main__":
    main()
