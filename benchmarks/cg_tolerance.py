"""The pressure solve's CG tolerance against accuracy and cost, in round-off-perturbed triples of runs.

    flock /tmp/jaxmps_timing.lock python benchmarks/cg_tolerance.py            # about 20 min on 2 cores
    python benchmarks/cg_tolerance.py --tols 1e-5,1e-3 --skip-still-water

What it decides: the default ``cg_tol`` of scenes without solids (``jaxmps.spec.FLUID_CG_TOL``).
For each tolerance:

* the paper's dam break at l0 = 5 mm to t = 0.27 s, at the fixed default step (Courant 0.2) and with
  the adaptive step (``adaptive_courant=0.3`` under the Courant-0.3 cap, ``max_dt_halvings=4``):
  the front's mean |dZ| against Koshizuka & Oka's MPS curve and RMS relative error against Martin &
  Moyce, CG iterations a step, and ms a step after compilation;
* still water (the test suite's column, 0.2 x 0.2 m at l0 = 1 cm, 6 s, statistics over t >= 1 s):
  mean and std over time of the bottom pressure over rho g (H - y), max and RMS spurious speed over
  sqrt(gH), CG iterations a step.

One trajectory of either flow is chaotic, so each setting runs three times with dt x (1, 1 + 1e-5,
1 - 1e-5) and the table gives the mean and the range over the three. Runs are serial; each dam-break
run in a fresh process (compile time is not counted), in rounds that run every setting once, the
still-water runs in this process.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import common  # noqa: E402
import dam_break  # noqa: E402

SCALES = (1.0, 1.0 + 1e-5, 1.0 - 1e-5)
L0_DAM, T_DAM = 0.005, 0.27
L0_STILL, H_STILL, T_STILL, SETTLE = 0.01, 0.2, 6.0, 1.0


_WORKER = """
import json, sys
sys.path.insert(0, {here!r})
import dam_break
r = dam_break.run({l0}, {t_end}, cg_tol={tol}, **{options})
print("RESULT " + json.dumps(dict(front_ko_mps=r["front"]["vs_koshizuka_oka_mps"]["mean_abs"],
                                  rms_martin_moyce=r["front"]["vs_martin_moyce"]["rms_relative"],
                                  cg_iterations=r["cg_iterations_mean"], ms_per_step=r["ms_per_step"],
                                  steps=r["steps"], error=r["error"])))
"""


def dam_break_run(tol: float, adaptive: bool, scale: float) -> dict:
    """One run in a fresh process (its own compiled program and memory)."""
    import subprocess

    import jaxmps

    dt0 = 0.2 * L0_DAM / jaxmps.build_scene("dam-break", l0=L0_DAM).info["speed_scale"]
    options = dict(courant=0.3 * scale, max_dt_halvings=4, adaptive_courant=0.3) if adaptive else dict(dt=dt0 * scale)
    code = _WORKER.format(here=str(HERE), l0=L0_DAM, t_end=T_DAM, tol=tol, options=options)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    r = json.loads(next(line for line in out.splitlines() if line.startswith("RESULT {"))[7:])
    print(f"[cg_tolerance] dam break tol {tol:g} {'adaptive' if adaptive else 'fixed'} x{scale}: "
          f"front {r['front_ko_mps']:.4f} L, {r['cg_iterations']:.1f} CG it, {r['ms_per_step']:.2f} ms/step", flush=True)
    return dict(scale=scale, **r)


def still_water_runs(tol: float) -> list[dict]:
    import jaxmps
    from jaxmps import observables as obs
    from jaxmps.rollout import simulate

    base = jaxmps.build_scene("hydrostatic", l0=L0_STILL, width=0.2, height=H_STILL, cg_tol=tol)
    kind = np.asarray(base.state.kind)
    g, rho = 9.81, float(base.params.rho)
    runs = []
    for scale in SCALES:
        scene = dataclasses.replace(base, params=base.params.replace(dt=base.params.dt * scale))
        r = simulate(scene, t_end=T_STILL, frame_dt=0.05, progress=False)
        settled = r.times >= SETTLE
        ratio = obs.bottom_pressure(r.frames["position"][settled], r.frames["pressure"][settled], kind, L0_STILL,
                                    H_STILL, rho, g)
        speed = np.linalg.norm(r.frames["velocity"][settled][:, kind == jaxmps.FLUID], axis=-1) / np.sqrt(g * H_STILL)
        runs.append(dict(scale=scale, mean=float(ratio.mean()), std=float(ratio.std()), max_speed=float(speed.max()),
                         rms_speed=float(np.sqrt(np.mean(speed**2))),
                         cg_iterations=float(np.mean(r.diagnostics["cg_iterations_mean"]))))
        print(f"[cg_tolerance] still water tol {tol:g} x{scale}: mean {runs[-1]['mean']:.4f}, "
              f"max {100 * runs[-1]['max_speed']:.2f} %", flush=True)
    return runs


def _mean_range(values, fmt="{:.4g}", scale=1.0):
    v = scale * np.asarray(values, float)
    return f"{fmt.format(v.mean())} ({fmt.format(v.min())}-{fmt.format(v.max())})"


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--tols", default="1e-5,1e-4,3e-4,1e-3")
    ap.add_argument("--skip-still-water", action="store_true")
    args = ap.parse_args()
    tols = [float(t) for t in args.tols.split(",")]
    data, rows = dict(tols=tols, dam_break={}, still_water={}), []
    settings = [(tol, adaptive) for tol in tols for adaptive in (False, True)]
    runs = {setting: [] for setting in settings}
    for scale in SCALES:  # interleaved: every setting once per round, so the machine's drift hits them alike
        for tol, adaptive in settings:
            runs[tol, adaptive].append(dam_break_run(tol, adaptive, scale))
    for (tol, adaptive), rs in runs.items():
        data["dam_break"][f"{tol:g}-{'adaptive' if adaptive else 'fixed'}"] = rs
        rows.append([f"dam break 5 mm, {'adaptive C0.3' if adaptive else 'fixed C0.2'}", f"{tol:g}",
                     _mean_range([r["front_ko_mps"] for r in rs]),
                     _mean_range([r["rms_martin_moyce"] for r in rs], "{:.3f}"),
                     _mean_range([r["cg_iterations"] for r in rs], "{:.1f}"),
                     _mean_range([r["ms_per_step"] for r in rs], "{:.2f}"), "", "",
                     "; ".join(sorted({r["error"] for r in rs if r["error"]}))])
    if not args.skip_still_water:
        for tol in tols:
            runs = still_water_runs(tol)
            data["still_water"][f"{tol:g}"] = runs
            rows.append(["still water 1 cm, 5 s", f"{tol:g}", "", "",
                         _mean_range([r["cg_iterations"] for r in runs], "{:.1f}"), "",
                         f"{_mean_range([r['mean'] for r in runs], '{:.3f}')} / "
                         f"{_mean_range([r['std'] for r in runs], '{:.2f}', 100)} %",
                         f"{_mean_range([r['max_speed'] for r in runs], '{:.1f}', 100)} % "
                         f"(RMS {_mean_range([r['rms_speed'] for r in runs], '{:.2f}', 100)} %)", ""])
    notes = ("Mean (range) over three runs with dt x (1, 1 + 1e-5, 1 - 1e-5). Dam break: the paper's geometry at "
             f"l0 = {L0_DAM} m to t = {T_DAM} s; front = mean |dZ| (Z = x/L) against Koshizuka & Oka's MPS curve over "
             "T in [0.4, 2.9], and the RMS relative error against Martin & Moyce over T in [0.4, 3.0]; ms a step after "
             "the compiling chunk (runs serial, each in its own process, 2 cores: single timings scatter by up to 30 % here). "
             f"Still water: 0.2 x {H_STILL} m at l0 = {L0_STILL} m, statistics over t in [{SETTLE}, {T_STILL}] s; bottom "
             "pressure over rho g (H - y), mean / std over time; spurious speed over sqrt(gH). "
             "`python benchmarks/cg_tolerance.py`.")
    common.write("cg_tolerance", data,
                 ["flow", "cg_tol", "front vs K&O MPS (L)", "RMS rel vs M&M", "CG it/step", "ms/step",
                  "bottom pressure mean / std", "max (RMS) spurious speed / sqrt(gH)", "error"], rows, notes)


if __name__ == "__main__":
    main()
