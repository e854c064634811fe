"""Gradient cost and memory of whole-rollout derivatives (issue: differentiable rollouts).

    python benchmarks/gradient_cost.py            # paper resolution, about 15 min on 2 cores
    python benchmarks/gradient_cost.py --cost-only --rounds 7 --name gradient_cost_7_rounds

* Cost: wall time of the ensemble-mean run-out (value), of value + forward-mode Jacobian with respect
  to 2 parameters (μ, C_x) and of value + reverse-mode gradient (``jax.checkpoint`` over chunks of
  ≈√steps), each the median of three interleaved calls after compilation, on the solid dam break at
  l0 = 5 mm (3,032 particles), 1 member.
* Memory: XLA's compiled temporary-buffer size (``memory_analysis().temp_size_in_bytes``) of the
  same three functions for 500 to 5,000 steps, and of reverse mode without checkpointing; the
  log–log slope against the step count (√ growth is slope 0.5).
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402


def objective_for(n_steps, checkpoint_every, members=1):
    import jaxmps
    from jaxmps.calibrate import make_objective

    scene = jaxmps.build_scene("dam-break", material="solid", l0=0.005, mu=0.4, granular_model="paper")
    t_end = n_steps * float(scene.params.dt)
    return scene, make_objective(scene, ["mu", "c_x"], ["runout_m"], t_end, members=members,
                                 checkpoint_every=checkpoint_every)


def temp_bytes(fn, *args):
    return int(fn.lower(*args).compile().memory_analysis().temp_size_in_bytes)


def main():
    import argparse

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=3, help="interleaved timing rounds (median over them)")
    parser.add_argument("--cost-only", action="store_true", help="time the three calls, skip the memory table")
    parser.add_argument("--name", default="gradient_cost")
    args = parser.parse_args()
    import jax.numpy as jnp

    theta = jnp.asarray([0.4, 1.0], jnp.float32)
    target, scale = jnp.asarray([0.3], jnp.float32), jnp.asarray([0.01], jnp.float32)

    # cost at 200 steps
    n_cost = 200
    _, obj = objective_for(n_cost, int(round(math.sqrt(n_cost))))
    cost = {}
    calls = [("value", lambda: obj.value(theta)), ("forward_jacobian_2", lambda: obj.jacobian(theta)),
             ("reverse_gradient_2", lambda: obj.loss_and_grad(theta, target, scale))]
    for _, call in calls:
        call()  # compile
    times = {name: [] for name, _ in calls}
    for _ in range(args.rounds):  # interleaved, medians: single timings on this machine vary by 15 % or more
        for name, call in calls:
            t0 = time.perf_counter()
            call()
            times[name].append(time.perf_counter() - t0)
    for name, _ in calls:
        cost[name + "_s"] = float(np.median(times[name]))
        cost[name + "_runs_s"] = times[name]
        print(name, times[name], flush=True)
    cost["forward_ratio"] = cost["forward_jacobian_2_s"] / cost["value_s"]
    cost["reverse_ratio"] = cost["reverse_gradient_2_s"] / cost["value_s"]
    # the same ratios taken within each round (a value and a Jacobian timed back to back), then the median
    for key, name in (("forward_ratio_per_round", "forward_jacobian_2"), ("reverse_ratio_per_round", "reverse_gradient_2")):
        cost[key] = float(np.median(np.asarray(times[name]) / np.asarray(times["value"])))
    notes = (f"Cost over {n_cost} steps (median of {args.rounds} interleaved calls after compilation): value "
             f"{cost['value_s']:.1f} s, value + forward Jacobian {cost['forward_jacobian_2_s']:.1f} s "
             f"({cost['forward_ratio']:.2f}x; median of the per-round ratios {cost['forward_ratio_per_round']:.2f}x), "
             f"value + reverse gradient {cost['reverse_gradient_2_s']:.1f} s ({cost['reverse_ratio']:.2f}x; "
             f"per round {cost['reverse_ratio_per_round']:.2f}x).")
    if args.cost_only:
        rows = [[name, args.rounds, f"{np.median(times[name]):.2f}", " ".join(f"{t:.2f}" for t in times[name])]
                for name, _ in calls]
        common.write(args.name, dict(cost=cost, cost_steps=n_cost, rounds=args.rounds),
                     ["call", "rounds", "median (s)", "each round (s)"], rows,
                     notes="Solid dam break, l0 = 5 mm (3,032 particles), 1 member, run-out of (mu, c_x). " + notes)
        return

    memory = []
    for n in [500, 1000, 2000, 5000]:
        k = int(round(math.sqrt(n)))
        _, ck = objective_for(n, k)
        _, plain = objective_for(n, None)
        row = dict(steps=n, checkpoint_every=k,
                   value_mb=temp_bytes(ck._value, theta) / 2**20,
                   forward_mb=temp_bytes(ck._jacobian, theta) / 2**20,
                   reverse_checkpointed_mb=temp_bytes(ck._loss_grad, theta, target, scale) / 2**20,
                   reverse_plain_mb=temp_bytes(plain._loss_grad, theta, target, scale) / 2**20)
        memory.append(row)
        print(row, flush=True)
    steps = np.log([r["steps"] for r in memory])
    slopes = {key: float(np.polyfit(steps, np.log([r[key] for r in memory]), 1)[0])
              for key in ("value_mb", "forward_mb", "reverse_checkpointed_mb", "reverse_plain_mb")}
    table = [[r["steps"], r["checkpoint_every"], f"{r['value_mb']:.1f}", f"{r['forward_mb']:.1f}",
              f"{r['reverse_checkpointed_mb']:.1f}", f"{r['reverse_plain_mb']:.1f}"] for r in memory]
    table.append(["log–log slope", "", f"{slopes['value_mb']:.2f}", f"{slopes['forward_mb']:.2f}",
                  f"{slopes['reverse_checkpointed_mb']:.2f}", f"{slopes['reverse_plain_mb']:.2f}"])
    common.write(args.name, dict(cost=cost, cost_steps=n_cost, rounds=args.rounds, memory=memory, slopes=slopes),
                 ["steps", "chunk", "value (MiB)", "forward, 2 params (MiB)", "reverse, checkpointed (MiB)",
                  "reverse, no checkpoint (MiB)"], table,
                 notes=(f"Solid dam break, l0 = 5 mm (3,032 particles), 1 member, run-out of (mu, c_x). Memory: XLA "
                        f"temporary buffers of the compiled function. " + notes))


if __name__ == "__main__":
    main()
