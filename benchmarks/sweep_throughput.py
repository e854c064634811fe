"""Sweep throughput: a vmapped batch of parameter sets against a serial loop over the same sets.

    python benchmarks/sweep_throughput.py [--sizes 1,2,4,8,16,32] [--l0 0.01] [--t-end 0.05] [--repeats 3]
        [--host-devices N] [--group 2]

Throughput = members × simulated seconds per wall second, after compilation
(each configuration is run once to compile, then timed ``--repeats`` times, the three ways
interleaved, so a slow minute of the machine falls on all three; the tables give the medians). The scene is the
paper's dam break at l0 = 1 cm with nu varied across members. Five ways to run
a batch: the whole batch vmapped in lockstep on one device (``vmap_width=None``), members one
after another inside one compiled program on one device (``lax.map``, the plain rollout under
``lax.map``), the batch split over the ``--host-devices`` CPU devices (default: one per usable
core) with each device running its block one member after another (``shard_map``, what
:func:`jaxmps.sweep` and ``jaxmps sweep`` do on a CPU), and a Python loop over a jitted rollout on
one device; and the same split with each device's whole block vmapped in lockstep (what a GPU
runs). Two more run the batch vmapped in lockstep groups of ``--group`` neighbouring members
(``vmap_width``; the members are in parameter order, as :func:`jaxmps.sweep` orders them), the groups
one after another: on one device, and on each device of the split. A batch smaller than the device
count runs on one device, as in :func:`jaxmps.sweep`.
"""

from __future__ import annotations

import argparse
import os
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
    ap.add_argument("--host-devices", type=int, default=None,
                    help="CPU devices of the sharded way (default: the usable cores)")
    ap.add_argument("--group", type=int, default=2, help="members of a lockstep group in the grouped ways")
    args = ap.parse_args()
    n_host = args.host_devices or len(os.sched_getaffinity(0))
    if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        # read when JAX starts: before the first import of jax
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                                   + f" --xla_force_host_platform_device_count={n_host}").strip()
    import jax
    import jax.numpy as jnp

    import jaxmps
    from jaxmps.neighbors import make_neighbor_search
    from jaxmps.rollout import make_rollout
    from jax.sharding import NamedSharding, PartitionSpec

    from jaxmps.rollout import batch_mesh
    from jaxmps.sweep import _batched_params, batch_runner, sharded_batch_runner

    scene = jaxmps.build_scene("dam-break", l0=args.l0)
    search = make_neighbor_search(scene.spec)
    nbrs = search.allocate(scene.state.position, extra_capacity=8)
    n_steps = int(round(args.t_end / float(scene.params.dt)))
    rollout = make_rollout(scene.spec, search, n_steps)
    batched_rollout = make_rollout(scene.spec, search, n_steps, axis_name="batch")
    single = jax.jit(lambda p: rollout(scene.state, nbrs, p))
    group = jax.vmap(lambda p: batched_rollout(scene.state, nbrs, p), axis_name="batch")
    batched = jax.jit(group)
    device0 = jax.devices()[0]
    mapped = jax.jit(batch_runner(scene.spec, search, n_steps, scene.state, nbrs, 1))
    mesh = batch_mesh()
    n_dev = mesh.size
    sharded = jax.jit(sharded_batch_runner(scene.spec, search, n_steps, scene.state, nbrs, n_dev, mesh))
    sharded_vmaps = {}  # by batch size: each device's whole block vmapped (what a GPU runs)
    grouped = jax.jit(batch_runner(scene.spec, search, n_steps, scene.state, nbrs, args.group))
    sharded_grouped = jax.jit(sharded_batch_runner(scene.spec, search, n_steps, scene.state, nbrs,
                                                   args.group * n_dev, mesh))
    rows, results = [], []
    for size in [int(s) for s in args.sizes.split(",")]:
        members = [dict(nu=float(v)) for v in np.geomspace(1e-6, 1e-2, size)]
        params = jax.device_put(_batched_params(scene.params, members), device0)
        padded = members + [members[-1]] * (-size % n_dev)
        params_sharded = jax.device_put(_batched_params(scene.params, padded),
                                        NamedSharding(mesh, PartitionSpec("batch")))

        def run_vmap():
            return batched(params)

        def run_map():
            return mapped(params)

        def run_sharded():  # as jaxmps.sweep: a batch smaller than the devices runs on one
            return sharded(params_sharded) if size >= n_dev else mapped(params)

        padded_size = len(padded)
        if padded_size not in sharded_vmaps:
            sharded_vmaps[padded_size] = jax.jit(sharded_batch_runner(scene.spec, search, n_steps, scene.state, nbrs,
                                                                      padded_size, mesh))

        def run_sharded_vmap():
            return sharded_vmaps[padded_size](params_sharded) if size >= n_dev else batched(params)

        def run_grouped():
            return grouped(params)

        def run_sharded_grouped():
            return sharded_grouped(params_sharded) if size >= n_dev else grouped(params)

        def run_loop():
            for m in members:
                out = single(scene.params.replace(nu=jnp.asarray(m["nu"], scene.params.nu.dtype)))
            return out

        ways = dict(vmap=run_vmap, map=run_map, sharded=run_sharded, sharded_vmap=run_sharded_vmap,
                    grouped=run_grouped, sharded_grouped=run_sharded_grouped, loop=run_loop)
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
        t_batch, t_map, t_sharded, t_sharded_vmap, t_grouped, t_sharded_grouped, t_loop = (
            float(np.median(walls[name])) for name in ways)
        sim = size * n_steps * float(scene.params.dt)
        r = dict(batch=size, wall_batch_s=t_batch, wall_map_s=t_map, wall_sharded_s=t_sharded, wall_loop_s=t_loop,
                 throughput_batch=sim / t_batch, throughput_map=sim / t_map, throughput_sharded=sim / t_sharded,
                 throughput_loop=sim / t_loop, speedup=t_loop / t_batch, speedup_map=t_loop / t_map,
                 speedup_sharded=t_loop / t_sharded, wall_sharded_vmap_s=t_sharded_vmap,
                 speedup_sharded_vmap=t_loop / t_sharded_vmap, overflow=bool(np.any(np.asarray(flags) & 1)),
                 wall_grouped_s=t_grouped, speedup_grouped=t_loop / t_grouped,
                 wall_sharded_grouped_s=t_sharded_grouped, speedup_sharded_grouped=t_loop / t_sharded_grouped,
                 walls_s=walls, speedup_sharded_range=[min(walls["loop"]) / max(walls["sharded"]),
                                                       max(walls["loop"]) / min(walls["sharded"])],
                 speedup_sharded_grouped_range=[min(walls["loop"]) / max(walls["sharded_grouped"]),
                                                max(walls["loop"]) / min(walls["sharded_grouped"])])
        results.append(r)
        rows.append([size, t_batch, t_map, t_sharded, t_loop, r["throughput_sharded"], r["throughput_loop"],
                     r["speedup"], r["speedup_map"], r["speedup_sharded"],
                     "{:.2f}-{:.2f}".format(*r["speedup_sharded_range"]), r["speedup_sharded_vmap"],
                     r["speedup_grouped"], r["speedup_sharded_grouped"],
                     "{:.2f}-{:.2f}".format(*r["speedup_sharded_grouped_range"])])
        print(rows[-1], flush=True)
    notes = (f"Medians of {args.repeats} timed calls of each way, interleaved; 'loop/sharded range': the smallest "
             f"and largest ratio any two of those calls give. "
             f"Dam break at l0 = {args.l0} m ({scene.state.n_particles} particles), {n_steps} steps "
             f"({args.t_end} s) per member, nu varied 1e-6..1e-2. 'vmap': the whole batch in lockstep on one "
             f"device (the neighbour rebuild decided once per batch, the CG while-loop running to the slowest "
             f"member's count). 'map': the members one after another inside one compiled program (lax.map over "
             f"the plain rollout) on one device. 'sharded': the batch split over {n_dev} CPU host devices "
             f"(shard_map, no communication between them), each device running its block as 'map' does: what "
             f"jaxmps.sweep and 'jaxmps sweep' run on this CPU. 'sharded vmap': the same split with "
             f"each device's whole block vmapped in lockstep (vmap_width=None, what a GPU runs). 'grouped': "
             f"the batch vmapped in lockstep groups of {args.group} neighbouring members (nu in increasing order), "
             f"the groups one after another, on one device; 'sharded grouped': the same on each of the {n_dev} "
             f"devices' blocks (vmap_width={args.group * n_dev}). 'loop': a Python loop over the jitted rollout "
             f"on one device. All ways share the process's {n_dev} host devices and the machine's cores.")
    common.write("sweep_throughput", dict(sizes=results, particles=scene.state.n_particles, steps=n_steps,
                                          host_devices=n_dev, group=args.group),
                 ["batch", "wall vmap (s)", "wall map (s)", "wall sharded (s)", "wall loop (s)",
                  "member-sim-s per s (sharded)", "member-sim-s per s (loop)", "loop/vmap", "loop/map",
                  "loop/sharded", "loop/sharded range", "loop/sharded vmap", "loop/grouped",
                  "loop/sharded grouped", "loop/sharded grouped range"], rows, notes)


if __name__ == "__main__":
    main()
