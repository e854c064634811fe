"""Runs the benchmark suite: ``--quick`` (under 15 min on 2 cores, results/quick/) or full (results/).

    python benchmarks/run_all.py --quick
    python benchmarks/run_all.py                  # every script at its own defaults (hours on 2 cores)
    python benchmarks/run_all.py --resume         # go on after an interrupted run: skip what finished

Each script runs in its own process; a failing script is recorded and the suite goes on. The suite
writes ``suite.json`` and ``suite.md`` (script, arguments, exit status, wall time) beside the results
after every script, so an interrupted run keeps the record of what it finished; ``--resume`` reads that
record and skips every script it lists as exited 0. On a GPU backend the full mode also runs
``device_checks.py``, the prepared device rows.
"""

from __future__ import annotations

import argparse
import json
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
    # 4 members (full: 1-32): each way compiles once, and compiling is most of the quick run
    ("sweep_throughput.py", ["--sizes", "4", "--t-end", "0.05", "--repeats", "2"]),
    ("scene_skipping.py", []),
    ("stacking_cost.py", ["--scales", "1"]),  # 3k particles (full: 3k and 51k)
    # the paper's friction solve, the cheapest, on two of the four slopes (each slope compiles its own step)
    ("slope_stability.py", ["--t-end", "0.2", "--stages", "implicit", "--slopes", "20,40"]),
    ("accuracy_cost.py", ["--quick"]),
    ("stability.py", ["--quick"]),
    ("roofline.py", ["--quick"]),
    ("step_profile.py", ["--repeats", "2"]),
]
FULL = [
    ("dam_break.py", []), ("front_reference_gap.py", []),
    ("scaling.py", []), ("still_water.py", ["--t-end", "20"]), ("sweep_throughput.py", []),
    ("host_devices.py", []), ("vmap_overhead.py", []),
    ("scene_skipping.py", []), ("stacking_cost.py", []), ("slope_stability.py", []), ("repose_angle.py", []),
    ("gradient_cost.py", []), ("calibration_baseline.py", []), ("ensemble_size.py", []),
    ("accuracy_cost.py", []), ("stability.py", []), ("roofline.py", []), ("step_profile.py", []),
    ("angle_recovery.py", []),
    ("still_water_options.py", []), ("still_water_seconds.py", []),
    ("still_water_seconds.py", ["--set", "lattice=hexagonal", "--set", "surface_beta=0.9",
                                "--set", "hide_dry_walls=True", "--name", "still_water_seconds_close_packed_dry"]),
    ("stability.py", ["--only", "1,3", "--set", "lattice=hexagonal", "--set", "surface_beta=0.9",
                      "--set", "hide_dry_walls=True", "--name", "stability_still_water_close_packed_dry"]),
    ("cg_tolerance.py", []), ("contact_sublist.py", []), ("exact_projection_prototype.py", []),
    ("peers.py", []), ("peers_repeats.py", ["--repeats", "5"]),
    # the grains' hard core with pairwise friction and no gradient correction (docs/model.md)
    ("repose_angle.py", ["--quick", "--stage", "pairwise", *HARD_CORE, "--name", "repose_angle_quick_pairwise_hard_core"]),
    ("slope_stability.py", ["--stages", "pairwise", *HARD_CORE, "--name", "slope_stability_hard_core"]),
    # where a held heap still moves, and the column-load stacking weight over three perturbed starts
    ("heap_creep.py", ["--configs", "default,pairwise-hard-core,pairwise-hard-core-300-sweeps"]),
    ("heap_creep.py", ["--configs", "pairwise-hard-core-column-load", "--perturbed", "3",
                       "--name", "heap_creep_column_load"]),
]


def machine_in_child() -> dict:
    """``common.machine()`` asked in a child process: this one never starts a JAX backend, which on a GPU
    would hold most of the device's memory while the scripts run."""
    probe = "import json, common; print(json.dumps(common.machine()))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=HERE, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def write_record(mode: str, rows: list[dict], total_s: float, plan_size: int, machine: dict) -> None:
    """``suite.json`` / ``suite.md`` for the rows run so far (rewritten after every script)."""
    done = len(rows) == plan_size
    resumed = sum(1 for r in rows if r.get("resumed"))
    notes = f"Total {total_s / 60:.1f} min"
    if resumed:
        notes += (f" in this invocation ({resumed} script{'s' if resumed != 1 else ''} finished in the run it resumed, "
                  "with the wall time of that run)")
    notes += "." if done else f"; {len(rows)} of {plan_size} scripts so far (if interrupted, `--resume` goes on)."
    common.write("suite", dict(mode=mode, rows=rows, total_s=total_s, complete=done),
                 ["script", "arguments", "exit", "wall (s)"],
                 [[r["script"], " ".join(r["args"]) or "—", r["returncode"],
                   f"{r['wall_s']:.0f}" + (" (resumed)" if r.get("resumed") else "")] for r in rows],
                 notes=notes, machine_info=machine)


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--resume", action="store_true",
                    help="skip every script the results folder's suite.json records as exited 0")
    args = ap.parse_args()
    mode = "quick" if args.quick else "full"
    plan = list(QUICK if args.quick else FULL)
    machine = machine_in_child()
    if not args.quick and machine["backend"] == "gpu":
        plan.append(("device_checks.py", []))
    results = Path(os.environ.get("JAXMPS_BENCH_RESULTS", HERE / "results" / ("quick" if args.quick else "")))
    common.RESULTS = results
    finished = {}
    record = results / "suite.json"
    if args.resume and record.exists():
        previous = json.loads(record.read_text())
        if previous.get("mode") == mode:
            finished = {(r["script"], tuple(r["args"])): r for r in previous["rows"] if r["returncode"] == 0}
    env = dict(os.environ, JAXMPS_BENCH_RESULTS=str(results))
    rows, t_suite = [], time.perf_counter()
    for script, script_args in plan:
        if (script, tuple(script_args)) in finished:
            rows.append(dict(finished[(script, tuple(script_args))], resumed=True))
            print(f"[suite] {script} {' '.join(script_args)}: finished in the run resumed, skipped", flush=True)
            continue
        t0 = time.perf_counter()
        print(f"[suite] {script} {' '.join(script_args)}", flush=True)
        rc = subprocess.run([sys.executable, str(HERE / script), *script_args], env=env, cwd=HERE).returncode
        rows.append(dict(script=script, args=script_args, returncode=rc, wall_s=time.perf_counter() - t0))
        print(f"[suite] {script}: exit {rc}, {rows[-1]['wall_s']:.0f} s", flush=True)
        write_record(mode, rows, time.perf_counter() - t_suite, len(plan), machine)
    write_record(mode, rows, time.perf_counter() - t_suite, len(plan), machine)
    sys.exit(1 if any(r["returncode"] for r in rows) else 0)


if __name__ == "__main__":
    main()
