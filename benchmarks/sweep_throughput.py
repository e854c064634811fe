"""Sweep throughput: a vmapped batch of parameter sets against a serial loop over the same sets.

    python benchmarks/sweep_throughput.py [--sizes 1,2,4,8,16,32] [--l0 0.01] [--t-end 0.05] [--repeats 3]

Throughput = members × simulated seconds per wall second, after compilation
(each configuration is run once to compile, then timed ``--repeats`` times, the three ways
interleaved, so a slow minute of the machine falls on all three; the tables give the medians). The scene is the
paper's dam break at l0 = 1 cm with nu varied across members. Three ways to run
a batch: the whole batch vmapped in lockstep (``vmap_width=None``), members one
after another inside one compiled program (``lax.map``, ``vmap_width=1``, the
CPU default of :func:`jaxmps.sweep`, the plain rollout under ``lax.map``), and a Python loop over a
jitted rollout.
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
    ap.add_argument("--sizes", default="1,2,4,8,16,32")
    ap.add_argument("--l0", type=float, default=0.01)
    ap.add_argument("--t-end", type=float, default=0.05)
    ap.add_argument("--repeats", type=int, default=3, help="timed calls of each way, interleaved")
    args = ap.parse_args()
    import jax
    import jax.numpy as jnp

    import jaxmps
    from jaxmps.neighbors import make_neighbor_search
    from jaxmps.rollout import make_rollout
    from jaxmps.sweep import _batched_params, batch_runner

    scene = jaxmps.build_scene("dam-break", l0=args.l0)
    search = make_neighbor_search(scene.spec)
    nbrs = search.allocate(scene.state.position, extra_capacity=8)
    n_steps = int(round(args.t_end / float(scene.params.dt)))
    rollout = make_rollout(scene.spec, search, n_steps)
    batched_rollout = make_rollout(scene.spec, search, n_steps, axis_name="batch")
    single = jax.jit(lambda p: rollout(scene.state, nbrs, p))
    group = jax.vmap(lambda p: batched_rollout(scene.state, nbrs, p), axis_name="batch")
    batched = jax.jit(group)
    mapped = jax.jit(batch_runner(scene.spec, search, n_steps, scene.state, nbrs, 1))
    rows, results = [], []
    for size in [int(s) for s in args.sizes.split(",")]:
        members = [dict(nu=float(v)) for v in np.geomspace(1e-6, 1e-2, size)]
        params = _batched_params(scene.params, members)

        def run_vmap():
            return batched(params)

        def run_map():
            return mapped(params)

        def run_loop():
            for m in members:
                out = single(scene.params.replace(nu=jnp.asarray(m["nu"], scene.params.nu.dtype)))
            return out

        ways = dict(vmap=run_vmap, map=run_map, loop=run_loop)
        for run in ways.values():
            jax.block_until_ready(run())  # compile
        walls = {name: [] for name in ways}
        for _ in range(args.repeats):
            for name, run in ways.items():
                t0 = time.perf_counter()
                out = jax.block_until_ready(run())
                walls[name].append(time.perf_counter() - t0)
                if name == "vmap":
                    flags = out[1]
        t_batch, t_map, t_loop = (float(np.median(walls[name])) for name in ways)
        sim = size * n_steps * float(scene.params.dt)
        r = dict(batch=size, wall_batch_s=t_batch, wall_map_s=t_map, wall_loop_s=t_loop,
                 throughput_batch=sim / t_batch, throughput_map=sim / t_map, throughput_loop=sim / t_loop,
                 speedup=t_loop / t_batch, speedup_map=t_loop / t_map, overflow=bool(np.any(np.asarray(flags) & 1)),
                 walls_s=walls, speedup_map_range=[min(walls["loop"]) / max(walls["map"]),
                                                   max(walls["loop"]) / min(walls["map"])])
        results.append(r)
        rows.append([size, t_batch, t_map, t_loop, r["throughput_batch"], r["throughput_map"], r["throughput_loop"],
                     r["speedup"], r["speedup_map"], "{:.2f}-{:.2f}".format(*r["speedup_map_range"])])
        print(rows[-1], flush=True)
    notes = (f"Medians of {args.repeats} timed calls of each way, interleaved; 'loop/map range': the smallest "
             f"and largest ratio any two of those calls give. "
             f"Dam break at l0 = {args.l0} m ({scene.state.n_particles} particles), {n_steps} steps "
             f"({args.t_end} s) per member, nu varied 1e-6..1e-2. The neighbour rebuild is decided once per batch "
             f"(a collective over the vmapped axis keeps jax-md's branch a branch); the CG while-loop runs to the "
             f"slowest member's iteration count. 'map': the members one after another inside one compiled "
             f"program (lax.map over the plain rollout), the sweep's CPU default.")
    common.write("sweep_throughput", dict(sizes=results, particles=scene.state.n_particles, steps=n_steps),
                 ["batch", "wall vmap (s)", "wall map (s)", "wall loop (s)", "member-sim-s per s (vmap)",
                  "member-sim-s per s (map)", "member-sim-s per s (loop)", "loop/vmap", "loop/map",
                  "loop/map range"], rows, notes)


if __name__ == "__main__":
    main()
