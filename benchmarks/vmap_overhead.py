"""What a lockstep (vmapped) batch costs on one CPU device, taken apart.

    python benchmarks/vmap_overhead.py [--sizes 4,16,32] [--l0 0.01] [--t-end 0.05] [--repeats 3]

A vmapped batch pays for two things that members run one after another (``lax.map``) do not:
lockstep (every CG iteration and neighbour rebuild that any member needs is done for all of
them) and the vmapped step itself (batched gathers and scatters over a working set ``size``
times larger). Running the same batch twice, once with members that differ (ν spread over
1e-6..1e-2, as ``sweep_throughput.py``) and once with identical members (every CG count and
rebuild shared, so lockstep costs nothing), separates the two: the identical batch's
``vmap / map`` ratio is the vmapped step's own overhead, and the spread batch's extra over it is
the lockstep's. One device, the paper's dam break at l0 = 1 cm, after compilation, the ways
interleaved; medians of ``--repeats`` calls. Writes results/vmap_overhead.json/.md.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", default="4,16,32")
    ap.add_argument("--l0", type=float, default=0.01)
    ap.add_argument("--t-end", type=float, default=0.05)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    import jax

    import jaxmps
    from jaxmps.neighbors import make_neighbor_search
    from jaxmps.rollout import make_rollout
    from jaxmps.sweep import _batched_params, batch_runner

    scene = jaxmps.build_scene("dam-break", l0=args.l0)
    search = make_neighbor_search(scene.spec)
    nbrs = search.allocate(scene.state.position, extra_capacity=8)
    n_steps = int(round(args.t_end / float(scene.params.dt)))
    batched_rollout = make_rollout(scene.spec, search, n_steps, axis_name="batch")
    vmapped = jax.jit(jax.vmap(lambda p: batched_rollout(scene.state, nbrs, p), axis_name="batch"))
    mapped = jax.jit(batch_runner(scene.spec, search, n_steps, scene.state, nbrs, 1))
    rows, results = [], []
    for size in [int(s) for s in args.sizes.split(",")]:
        batches = {"spread": [dict(nu=float(v)) for v in np.geomspace(1e-6, 1e-2, size)],
                   "identical": [dict(nu=1e-6)] * size}
        calls = {}
        for members_name, members in batches.items():
            params = _batched_params(scene.params, members)
            calls[(members_name, "vmap")] = (lambda p=params: vmapped(p))
            calls[(members_name, "map")] = (lambda p=params: mapped(p))
        for call in calls.values():
            jax.block_until_ready(call())  # compile (one program per way and size)
        walls = {key: [] for key in calls}
        for _ in range(args.repeats):
            for key, call in calls.items():
                t0 = time.perf_counter()
                jax.block_until_ready(call())
                walls[key].append(time.perf_counter() - t0)
        med = {key: float(np.median(w)) for key, w in walls.items()}
        own = med[("identical", "vmap")] / med[("identical", "map")]
        spread = med[("spread", "vmap")] / med[("spread", "map")]
        r = dict(size=size, wall_s={f"{a}/{b}": w for (a, b), w in walls.items()},
                 median_s={f"{a}/{b}": m for (a, b), m in med.items()},
                 vmap_over_map_identical=own, vmap_over_map_spread=spread)
        results.append(r)
        rows.append([size, med[("identical", "map")], med[("identical", "vmap")], own,
                     med[("spread", "map")], med[("spread", "vmap")], spread, spread / own])
        print(rows[-1], flush=True)
    notes = (f"Dam break at l0 = {args.l0} m ({scene.state.n_particles} particles), {n_steps} steps per member, one "
             f"CPU device, medians of {args.repeats} interleaved calls. 'identical': every member nu = 1e-6 (lockstep "
             "costs nothing: the members take the same CG iterations and rebuilds); 'spread': nu over 1e-6..1e-2. "
             "vmap/map (identical) is the vmapped step's own cost per member; 'lockstep share' = vmap/map (spread) "
             "over vmap/map (identical), what members that differ add.")
    common.write("vmap_overhead", dict(sizes=results, particles=scene.state.n_particles, steps=n_steps),
                 ["members", "map, identical (s)", "vmap, identical (s)", "vmap/map identical", "map, spread (s)",
                  "vmap, spread (s)", "vmap/map spread", "lockstep share"], rows, notes)


if __name__ == "__main__":
    main()
