"""Host devices: a calibration's ensemble on one CPU device against one device per core.

    python benchmarks/host_devices.py [--l0 0.01] [--t-end 0.3] [--members 4] [--rounds 3] [--devices N]

JAX gives a CPU one device unless ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` is set
before it starts (``jaxmps sweep`` and ``jaxmps calibrate`` set it to the usable cores). With N
devices the ensemble's members are split over them (``shard_map``, no communication): each core
runs its own members instead of both cores sharing each member's small operations. Measured:
the forward-mode Jacobian of the ensemble-mean run-out with respect to (mu, c_w) of the
granular collapse (the calibration's evaluation), and the value alone. The count is fixed when
JAX starts, so every measurement runs in its own process, in rounds that run each device count
once (a slow minute of the machine falls on both).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

MEMBER = """
import json, sys, time
import numpy as np, jax, jaxmps
from jaxmps.calibrate import make_objective
l0, t_end, members = float(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
scene = jaxmps.build_scene("granular-collapse", mu=0.5, l0=l0, width=0.1, height=0.2, floor_length=0.6,
                           granular_model="paper")
objective = make_objective(scene, ["mu", "c_w"], ["runout_m"], t_end, members=members)
theta = np.array([0.5, 0.65])
out = dict(devices=objective.devices, particles=scene.state.n_particles, steps=objective.n_steps)
t0 = time.perf_counter(); objective.value(theta); out["value_first_s"] = time.perf_counter() - t0
t0 = time.perf_counter(); objective.value(theta); out["value_s"] = time.perf_counter() - t0
t0 = time.perf_counter(); objective.jacobian(theta); out["jacobian_first_s"] = time.perf_counter() - t0
t0 = time.perf_counter(); mean, jac, _ = objective.jacobian(theta); out["jacobian_s"] = time.perf_counter() - t0
out.update(mean=mean.tolist(), jacobian=jac.tolist())
print(json.dumps(out))
"""


def run_once(devices: int, args) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    env["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).resolve().parents[1]), env.get("PYTHONPATH", "")])
    out = subprocess.run([sys.executable, "-c", MEMBER, str(args.l0), str(args.t_end), str(args.members)],
                         capture_output=True, text=True, env=env, timeout=3600)
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-3000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--l0", type=float, default=0.01)
    ap.add_argument("--t-end", type=float, default=0.3)
    ap.add_argument("--members", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--devices", type=int, default=None, help="the many-device count (default: usable cores)")
    args = ap.parse_args()
    many = args.devices or len(os.sched_getaffinity(0))
    counts = [1, many] if many > 1 else [1]
    runs = {n: [] for n in counts}
    for r in range(args.rounds):
        for n in counts:
            runs[n].append(run_once(n, args))
            print(f"round {r + 1}: {n} device(s): value {runs[n][-1]['value_s']:.2f} s, "
                  f"jacobian {runs[n][-1]['jacobian_s']:.2f} s", flush=True)
    rows, summary = [], {}
    for n in counts:
        value = float(np.median([x["value_s"] for x in runs[n]]))
        jac = float(np.median([x["jacobian_s"] for x in runs[n]]))
        summary[n] = dict(value_s=value, jacobian_s=jac, used_devices=runs[n][0]["devices"])
        rows.append([n, runs[n][0]["devices"], value, jac, jac / value,
                     summary[1]["value_s"] / value, summary[1]["jacobian_s"] / jac])
    j1, jn = (np.asarray(runs[n][0]["jacobian"]) for n in (counts[0], counts[-1]))
    difference = float(np.max(np.abs(jn - j1) / np.maximum(np.abs(j1), 1e-12)))
    first = runs[counts[0]][0]
    notes = (f"Granular collapse 0.1 x 0.2 m at l0 = {args.l0} m ({first['particles']} particles), "
             f"{first['steps']} steps ({args.t_end} s), {args.members} perturbed members; forward-mode Jacobian "
             f"of the ensemble-mean run-out with respect to (mu, c_w). Medians of {args.rounds} rounds, each "
             f"measurement in its own process after one compiling call. The Jacobians of the two device "
             f"counts differ by {difference:.1e} of themselves at most.")
    common.write("host_devices", dict(runs={str(n): runs[n] for n in counts}, summary=summary,
                                      jacobian_relative_difference=difference, l0=args.l0, t_end=args.t_end,
                                      members=args.members),
                 ["host devices", "devices used", "value (s)", "value + Jacobian (s)", "Jacobian / value",
                  "value speed-up", "Jacobian speed-up"], rows, notes)


if __name__ == "__main__":
    main()
