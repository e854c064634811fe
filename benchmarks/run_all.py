"""Runs the benchmark suite: ``--quick`` (under 15 min on 2 cores, results/quick/) or full (results/).

    python benchmarks/run_all.py --quick
    python benchmarks/run_all.py                  # every script at its own defaults (hours on 2 cores)

Each script runs in its own process; a failing script is recorded and the suite goes on. The suite
writes ``suite.json`` and ``suite.md`` (script, arguments, exit status, wall time) beside the results.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import common

HERE = Path(__file__).resolve().parent

HARD_CORE = ["--set", "hard_core_ratio=0.9", "--set", "gradient_correction=false"]
QUICK = [
    ("dam_break.py", ["--l0", "0.01", "--t-end", "0.26"]),
    ("front_reference_gap.py", []),  # reference data only, no simulation
    ("scaling.py", ["--quick"]),
    ("still_water.py", ["--l0", "0.01", "--t-end", "2", "--width", "0.2", "--height", "0.2"]),
    ("sweep_throughput.py", ["--sizes", "1,4", "--t-end", "0.05"]),
    ("scene_skipping.py", []),
    ("stacking_cost.py", ["--scales", "1,2.5"]),  # 3k and 14k particles (full: 3k and 51k)
    ("slope_stability.py", ["--t-end", "0.2", "--stages", "implicit"]),  # the default friction solve only
    ("accuracy_cost.py", ["--quick"]),
    ("stability.py", ["--quick"]),
    ("roofline.py", ["--quick"]),
    ("step_profile.py", ["--repeats", "3"]),
]
FULL = [
    ("dam_break.py", []), ("front_reference_gap.py", []),
    ("scaling.py", []), ("still_water.py", ["--t-end", "20"]), ("sweep_throughput.py", []),
    ("host_devices.py", []), ("vmap_overhead.py", []),
    ("scene_skipping.py", []), ("stacking_cost.py", []), ("slope_stability.py", []), ("repose_angle.py", []),
    ("gradient_cost.py", []), ("calibration_baseline.py", []), ("ensemble_size.py", []),
    ("accuracy_cost.py", []), ("stability.py", []), ("roofline.py", []), ("step_profile.py", []),
    ("angle_recovery.py", []),
    ("still_water_options.py", []), ("peers.py", []),
    # the grains' hard core with pairwise friction and no gradient correction (docs/model.md)
    ("repose_angle.py", ["--quick", "--stage", "pairwise", *HARD_CORE, "--name", "repose_angle_quick_pairwise_hard_core"]),
    ("slope_stability.py", ["--stages", "pairwise", *HARD_CORE, "--name", "slope_stability_hard_core"]),
    # where a held heap still moves, and the column-load stacking weight over three perturbed starts
    ("heap_creep.py", ["--configs", "default,pairwise-hard-core,pairwise-hard-core-300-sweeps"]),
    ("heap_creep.py", ["--configs", "pairwise-hard-core-column-load", "--perturbed", "3",
                       "--name", "heap_creep_column_load"]),
]


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    plan = QUICK if args.quick else FULL
    results = Path(os.environ.get("JAXMPS_BENCH_RESULTS", HERE / "results" / ("quick" if args.quick else "")))
    env = dict(os.environ, JAXMPS_BENCH_RESULTS=str(results))
    rows, t_suite = [], time.perf_counter()
    for script, script_args in plan:
        t0 = time.perf_counter()
        print(f"[suite] {script} {' '.join(script_args)}", flush=True)
        rc = subprocess.run([sys.executable, str(HERE / script), *script_args], env=env, cwd=HERE).returncode
        rows.append(dict(script=script, args=script_args, returncode=rc, wall_s=time.perf_counter() - t0))
        print(f"[suite] {script}: exit {rc}, {rows[-1]['wall_s']:.0f} s", flush=True)
    total = time.perf_counter() - t_suite
    common.RESULTS = results
    common.write("suite", dict(mode="quick" if args.quick else "full", rows=rows, total_s=total),
                 ["script", "arguments", "exit", "wall (s)"],
                 [[r["script"], " ".join(r["args"]) or "—", r["returncode"], f"{r['wall_s']:.0f}"] for r in rows],
                 notes=f"Total {total / 60:.1f} min.")
    sys.exit(1 if any(r["returncode"] for r in rows) else 0)


if __name__ == "__main__":
    main()
