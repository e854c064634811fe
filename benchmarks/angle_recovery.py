"""Synthetic recovery of μ from an angle of repose, from both sides.

    python benchmarks/angle_recovery.py             # about 11 min on 2 cores
    python benchmarks/angle_recovery.py --starts 0.7
    python benchmarks/angle_recovery.py --l0 0.005  # the paper's spacing → results/angle_recovery_l0_5mm
    python benchmarks/angle_recovery.py --l0 0.005 --set friction_stage=pairwise --set hard_core_ratio=0.9 \
        --set gradient_correction=false --name angle_recovery_l0_5mm_hard_core

The measured angle is the ensemble-mean soft angle of the ``repose`` heap at μ = 0.35 (seed 11); each
fit starts from another μ with the secant Jacobian (``jacobian="secant"``, a forward difference at the
start and Broyden updates), 2 members, tolerance 0.1°. The heap is the tall column (0.08 × 0.16 m,
l0 = 1 cm, 0.8 m floor, 1 s), whose angle rises with μ up to μ ≈ 0.75, where the column stops
collapsing and its angle reads 0° (a plateau). A start above the maximum (0.7 → 0.754 by its first
step) needs the calibration's plateau probe to come back. Reported per start: fitted μ and its error,
iterations, simulator evaluations, wall time (including compilation), the path of μ and the angle.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

HEAP = dict(l0=0.01, width=0.08, height=0.16, floor_length=0.8)
MU_TRUE = 0.35


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--starts", default="0.15,0.7", help="comma-separated starting values of mu")
    ap.add_argument("--members", type=int, default=2)
    ap.add_argument("--l0", type=float, default=HEAP["l0"], help="particle spacing (m); the paper's is 0.005")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="scene or solver option of every simulation (repeatable), e.g. hard_core_ratio=0.9")
    ap.add_argument("--name", help="result file name (default angle_recovery[_l0_Xmm])")
    args = ap.parse_args()
    import jaxmps
    from jaxmps.cli import parse_sets

    heap = {"granular_model": "paper", **dict(HEAP, l0=args.l0, **parse_sets("repose", args.set))}
    name = args.name or ("angle_recovery" if args.l0 == HEAP["l0"] else f"angle_recovery_l0_{args.l0 * 1000:g}mm")
    from jaxmps.calibrate import make_objective

    starts = [float(s) for s in args.starts.split(",")]
    t_end = 1.0
    t0 = time.perf_counter()
    measured = float(make_objective(jaxmps.build_scene("repose", mu=MU_TRUE, **heap), ["mu"], ["repose_angle_deg"],
                                    t_end, members=args.members, seed=11).value(np.array([MU_TRUE]))[0][0])
    print(f"measured angle at mu = {MU_TRUE}: {measured:.3f} deg ({time.perf_counter() - t0:.0f} s)", flush=True)
    notes = (f"Tall-column repose heap {heap}, {t_end:g} s, {args.members} members; measured angle {measured:.3f}° at "
             f"μ = {MU_TRUE} (seed 11); secant Jacobian, tolerance 0.1°. 'within 3 %' is the issue's criterion. "
             "Evaluations are ensemble values (each is members rollouts); wall time includes compilation. A fit "
             "that stops short of 0.1° stops at the ensemble's noise (with 2 members the mean angle jumps ~0.3° "
             "between μ = 0.34478 and 0.34479 at l0 = 1 cm).")
    runs, rows = [], []

    def report():
        """Writes the table of the starts finished so far (a run stopped halfway keeps them)."""
        done = "" if len(runs) == len(starts) else f" Incomplete: {len(runs)} of {len(starts)} starts so far."
        common.write(name, dict(heap=heap, t_end=t_end, members=args.members, mu_true=MU_TRUE,
                                measured_angle_deg=measured, runs=runs, complete=len(runs) == len(starts)),
                     ["start μ", "fitted μ", "error", "within 3 %", "angle within 0.1°", "iterations", "evaluations",
                      "wall s", "path: μ (angle)"], rows, notes + done)

    for start in starts:
        fit = jaxmps.calibrate("repose", {"repose_angle_deg": measured}, fit=["mu"], t_end=t_end,
                               members=args.members, mu=start, jacobian="secant", tol=0.1, **heap)
        mu = fit.parameters["mu"]
        path = [dict(mu=h["parameters"]["mu"], angle_deg=h["observables"]["repose_angle_deg"],
                     probed_to=(h.get("probe") or {}).get("mu")) for h in fit.history]
        runs.append(dict(start=start, fitted_mu=mu, error_pct=100 * (mu - MU_TRUE) / MU_TRUE, converged=fit.converged,
                         stop_reason=fit.stop_reason, iterations=fit.iterations, evaluations=fit.evaluations,
                         wall_s=fit.wall_time_s, path=path))
        steps = " → ".join(f"{p['mu']:.3f} ({p['angle_deg']:.1f}°)" + (f" ⇒ probe {p['probed_to']:.3f}"
                                                                       if p["probed_to"] else "") for p in path)
        rows.append([start, f"{mu:.4f}", f"{100 * (mu - MU_TRUE) / MU_TRUE:+.1f} %", abs(mu - MU_TRUE) < 0.03 * MU_TRUE,
                     fit.converged, fit.iterations, fit.evaluations, f"{fit.wall_time_s:.0f}", steps])
        report()


if __name__ == "__main__":
    main()
