"""The GPU checks of issue 6 in one prepared script: dam-break cost per step at 10^5-10^6 particles and
the throughput of a vmapped parameter sweep, on whatever device JAX starts on.

    python benchmarks/device_checks.py [--budget-s 420] [--scales 7.5,11,16,24] [--members 1,4,16,64,256]
    python benchmarks/device_checks.py --scales 0.5,0.8 --members 1,2 --name /tmp/device_checks_smoke  # CPU smoke run

Part 1 is ``scaling.py``'s measurement (the paper's dam break scaled up by a factor ``s`` at l0 = 5 mm:
1,800 s² fluid and about 1,200 s wall and dummy particles, so 7.5 / 11 / 16 / 24 give about 1.1e5 / 2.3e5 /
4.8e5 / 1.07e6 particles; scale 6 measured 72,032 on this CPU, 452 ms a step), 40 steps after
the compiling call, with the particle-steps per second and the log-log slope. Part 2 runs the dam break
at l0 = 1 cm to ``--t-end`` for batches of members (ν spread over 1e-6-1e-2) vmapped in lockstep on one
device, against one member jitted alone: members × simulated seconds per wall second, after compilation,
median of ``--repeats`` calls.

A lent device is short (minutes): the results are written after every row, so a run stopped by its time
limit keeps what it measured, and a row whose expected time (from the rows before it) would pass
``--budget-s`` is skipped and listed as such. The device's name is in the machine line.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
import scaling  # noqa: E402


def device_name() -> str:
    import jax

    device = jax.devices()[0]
    return f"{device.platform}: {getattr(device, 'device_kind', str(device))} × {jax.device_count()}"


def sweep_runner(l0: float, t_end: float):
    """``(batched, single, params_for, timed, scene, n_steps)``: the vmapped rollout of a batch of parameters,
    the rollout of one member, ``params_for(size)`` (the batch's parameters), ``timed(fn, arg)`` (seconds of
    one call), the scene and the steps of one call."""
    import jax

    import jaxmps
    from jaxmps.neighbors import make_neighbor_search
    from jaxmps.rollout import make_rollout
    from jaxmps.sweep import _batched_params

    scene = jaxmps.build_scene("dam-break", l0=l0)
    search = make_neighbor_search(scene.spec)
    nbrs = search.allocate(scene.state.position, extra_capacity=8)
    n_steps = int(round(t_end / float(scene.params.dt)))
    batched_rollout = make_rollout(scene.spec, search, n_steps, axis_name="batch")
    batched = jax.jit(jax.vmap(lambda p: batched_rollout(scene.state, nbrs, p), axis_name="batch"))
    rollout = make_rollout(scene.spec, search, n_steps)
    single = jax.jit(lambda p: rollout(scene.state, nbrs, p))

    def timed(fn, arg):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(arg))
        return time.perf_counter() - t0

    def params_for(size):
        members = [dict(nu=float(v)) for v in np.geomspace(1e-6, 1e-2, size)]
        return _batched_params(scene.params, members)

    return batched, single, params_for, timed, scene, n_steps


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scales", default="7.5,11,16,24", help="dam-break scale factors of part 1 (comma-separated)")
    ap.add_argument("--members", default="1,4,16,64,256", help="batch sizes of part 2 (comma-separated)")
    ap.add_argument("--l0", type=float, default=0.01, help="spacing of part 2's dam break (m)")
    ap.add_argument("--t-end", type=float, default=0.05, help="simulated time of each sweep call (s)")
    ap.add_argument("--repeats", type=int, default=3, help="timed calls of each sweep row")
    ap.add_argument("--budget-s", type=float, default=420.0,
                    help="wall seconds for the whole script; a row expected to pass it is skipped")
    ap.add_argument("--name", default="device_checks", help="results name (results/NAME.json, .md)")
    args = ap.parse_args()
    start = time.perf_counter()
    left = lambda: args.budget_s - (time.perf_counter() - start)  # noqa: E731
    device = device_name()
    print(f"[device checks] {device}", flush=True)
    scaling_rows, sweep_rows, skipped = [], [], []

    def write():
        table = [["dam break", r["particles"], r["fluid"], r["ms_per_step"], r["particle_steps_per_s"],
                  r["cg_iterations"], r["compile_s"], ""] for r in scaling_rows]
        table += [["sweep", r["members"], r["particles"], r["ms_per_step_batch"], r["particle_steps_per_s"],
                   "", r["compile_s"], r["members_sim_s_per_wall_s"]] for r in sweep_rows]
        slope = None
        if len(scaling_rows) >= 2:
            n = np.log([r["particles"] for r in scaling_rows])
            slope = float(np.polyfit(n, np.log([r["ms_per_step"] for r in scaling_rows]), 1)[0])
        notes = (f"Device: {device}. Part 1: the paper's dam break scaled up (scaling.py's measurement, 40 steps "
                 f"after the compiling call); log-log slope of ms/step against particles: "
                 f"{'n/a' if slope is None else f'{slope:.3f}'}.")
        if sweep_rows:
            notes += (f" Part 2: the dam break at l0 = {args.l0} m to t = {args.t_end} s, members vmapped in lockstep "
                      f"on one device (ν over 1e-6-1e-2), median of {args.repeats} calls after compilation; the last "
                      f"column is members × simulated seconds per wall second, against "
                      f"{sweep_rows[0]['single_sim_s_per_wall_s']:.3g} for one member jitted alone.")
        notes += " 'first call' is the compiling call, its run included."
        if skipped:
            notes += " Skipped for the time budget (--budget-s): " + ", ".join(skipped) + "."
        common.write(args.name, dict(device=device, scaling=scaling_rows, scaling_slope=slope, sweep=sweep_rows,
                                     skipped=skipped, budget_s=args.budget_s),
                     ["part", "particles or members", "fluid or particles", "ms/step (batch)", "particle-steps/s",
                      "CG it/step", "first call (s)", "members sim-s / wall-s"], table, notes)

    expected = None  # seconds the next row is expected to take
    for scale in [float(s) for s in args.scales.split(",") if s]:
        if expected is not None and expected > left():
            skipped.append(f"dam break × {scale:g}")
            continue
        t0 = time.perf_counter()
        r = scaling.time_size(scale)
        r["scale"] = scale
        r["particle_steps_per_s"] = r["particles"] / (r["ms_per_step"] * 1e-3)
        scaling_rows.append(r)
        took = time.perf_counter() - t0
        print(f"[dam break × {scale:g}] {r['particles']} particles, {r['ms_per_step']:.2f} ms/step, "
              f"compile {r['compile_s']:.1f} s, flags {r['flags']}", flush=True)
        expected = took * 2.5  # the next size: about twice the particles, and its compile
        write()

    members = [int(m) for m in args.members.split(",") if m]
    if members:
        batched, single, params_for, timed, scene, steps = sweep_runner(args.l0, args.t_end)
        n_particles, sim_s = scene.state.n_particles, steps * float(scene.params.dt)
        one = scene.params  # ν = 1e-6, the batches' first member
        compile_single = timed(single, one)
        single_s = float(np.median([timed(single, one) for _ in range(args.repeats)]))
        expected = None
        for size in members:
            if expected is not None and expected > left():
                skipped.append(f"sweep of {size}")
                continue
            t0 = time.perf_counter()
            params = params_for(size)
            compile_s = timed(batched, params)
            call_s = float(np.median([timed(batched, params) for _ in range(args.repeats)]))
            sweep_rows.append(dict(members=size, particles=n_particles, compile_s=compile_s, call_s=call_s,
                                   ms_per_step_batch=1e3 * call_s / steps,
                                   particle_steps_per_s=size * n_particles * steps / call_s,
                                   members_sim_s_per_wall_s=size * sim_s / call_s,
                                   single_sim_s_per_wall_s=sim_s / single_s, single_compile_s=compile_single))
            took = time.perf_counter() - t0
            print(f"[sweep of {size}] {call_s:.3f} s a call, {size * sim_s / call_s:.3g} member-sim-s per wall s "
                  f"(one alone: {sim_s / single_s:.3g})", flush=True)
            expected = took * 4.5  # the next batch is four times larger, and its compile
            write()
    if skipped or not (scaling_rows or sweep_rows):
        write()  # the skipped rows come after the last row written


if __name__ == "__main__":
    main()
