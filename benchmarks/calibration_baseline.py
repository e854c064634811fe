"""Gauss–Newton through the rollout against derivative-free baselines, in simulator evaluations.

    python benchmarks/calibration_baseline.py     # about 2 min on 2 cores

Synthetic recovery of μ = 0.35 from the ensemble-mean run-out of the small granular collapse
(l0 = 2 cm, 0.1 × 0.2 m column, 0.3 s, 2 members; the scene of the recovery test), from μ = 0.15 and
μ = 0.7, to the same accuracy: scaled residual |r| / 1 cm below 0.01 (run-out within 0.1 mm).

* ``gauss-newton``: :func:`jaxmps.calibrate` (forward-mode Jacobian, secant fallback); one
  evaluation is a value + Jacobian.
* ``bisection``: on the sign of the residual over [0.1, 1.0] (run-out falls with μ); value only.
* ``nelder-mead``: scipy's Nelder–Mead on the squared scaled residual in log μ, from the same start;
  value only, stopped at the same residual.
Wall times: bisection and Nelder–Mead reuse one compiled objective; Gauss–Newton's include compiling
its own value and Jacobian (``calibrate`` builds its objective).

    python benchmarks/calibration_baseline.py --angle             # the paper's spacing, 80 min on 2 cores
    python benchmarks/calibration_baseline.py --angle --l0 0.01   # the tall heap at 1 cm

``--angle``: the same comparison on the angle loss of ``angle_recovery.py`` — the ensemble-mean soft
angle of the tall-column ``repose`` heap (0.08 × 0.16 m, 0.8 m floor, 1 s, 4 members), measured at
μ = 0.35 with the perturbations of seed 11 and fitted with those of seed 0, stopped at |angle −
measured| < 0.1°. Its Gauss–Newton uses the secant Jacobian (``jacobian="secant"``: the rollout
derivative of the angle is dominated by particle-scale chaos, ``docs/calibrate.md``), so each of its
evaluations is one ensemble value, like the baselines'. Bisection brackets μ in [0.1, 0.7]: the angle
rises with μ there and drops to 0° above μ ≈ 0.75, where the column no longer collapses. A value asked
for twice (bisection visits the same midpoints from either start) is simulated once; each method is
charged the evaluations it asked for and their simulation time.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

SMALL = dict(l0=0.02, width=0.1, height=0.2, floor_length=0.6, granular_model="paper")
T_END, MEMBERS, TOL, SCALE = 0.3, 2, 0.01, 0.01
HEAP = dict(width=0.08, height=0.16, floor_length=0.8)  # angle_recovery.py's tall column
MU_TRUE = 0.35


class Stop(Exception):
    pass


def run_out_problem():
    """The small collapse's run-out: value, target, and how the methods are set up."""
    import jaxmps
    from jaxmps.calibrate import make_objective

    objective = make_objective(jaxmps.build_scene("granular-collapse", mu=MU_TRUE, **SMALL), ["mu"], ["runout_m"],
                               T_END, members=MEMBERS)
    target = float(objective.value(np.array([MU_TRUE]))[0][0])
    return dict(name="calibration_baseline", scene="granular-collapse", options=SMALL, observable="runout_m",
                t_end=T_END, members=MEMBERS, seed=0, objective=objective, target=target, scale=SCALE, tol=TOL,
                bracket=(0.1, 1.0), rises_with_mu=False, jacobian="rollout",
                notes=f"granular-collapse {SMALL}, t = {T_END} s, {MEMBERS} members; target run-out {target:.4f} m "
                      f"(μ = {MU_TRUE}); stop at |residual| < {TOL} × 1 cm.")


def angle_problem(l0: float, members: int):
    """The tall heap's angle (angle_recovery.py's loss): measured with seed 11, fitted with seed 0."""
    import jaxmps
    from jaxmps.calibrate import make_objective

    heap = dict(HEAP, l0=l0, granular_model="paper")
    t_end = 1.0
    measured = float(make_objective(jaxmps.build_scene("repose", mu=MU_TRUE, **heap), ["mu"], ["repose_angle_deg"],
                                    t_end, members=members, seed=11).value(np.array([MU_TRUE]))[0][0])
    objective = make_objective(jaxmps.build_scene("repose", mu=MU_TRUE, **heap), ["mu"], ["repose_angle_deg"], t_end,
                               members=members, seed=0)
    return dict(name=f"calibration_baseline_angle_l0_{l0 * 1000:g}mm", scene="repose", options=heap,
                observable="repose_angle_deg", t_end=t_end, members=members, seed=0, objective=objective,
                target=measured, scale=1.0, tol=0.1, bracket=(0.1, 0.7), rises_with_mu=True, jacobian="secant",
                notes=f"repose heap {heap}, t = {t_end:g} s, {members} members (seed 0); measured angle {measured:.3f}° "
                      f"at μ = {MU_TRUE} (seed 11: the fit cannot reproduce the measurement's own particle noise, so "
                      f"the μ that meets it is not exactly {MU_TRUE}); stop at |angle − measured| < 0.1°. Gauss–Newton "
                      "with the secant Jacobian: every evaluation is one ensemble value, as for the baselines. "
                      "Wall time: the simulation time of the values each method asked for (a value asked for twice "
                      "is simulated once and charged twice); Gauss–Newton's includes compiling its objective.")


def main():
    import argparse

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--angle", action="store_true", help="the angle loss of the tall repose heap instead of the "
                                                        "small collapse's run-out")
    ap.add_argument("--l0", type=float, default=0.005, help="--angle: particle spacing (m), the paper's 0.005")
    ap.add_argument("--members", type=int, default=4, help="--angle: ensemble size")
    ap.add_argument("--starts", default="0.15,0.7", help="comma-separated starting values of mu")
    args = ap.parse_args()
    import scipy.optimize

    import jaxmps

    problem = angle_problem(args.l0, args.members) if args.angle else run_out_problem()
    objective, target, scale, tol = problem["objective"], problem["target"], problem["scale"], problem["tol"]
    print(f"target {problem['observable']} = {target:.5f} at mu = {MU_TRUE}", flush=True)
    objective.value(np.array([0.3]))  # compiled
    cache = {}

    def residual(mu: float) -> tuple[float, float]:
        """Scaled residual at ``mu`` and the seconds its simulation took (once per distinct mu)."""
        if mu not in cache:
            t0 = time.perf_counter()
            value = float(objective.value(np.array([mu]))[0][0])
            cache[mu] = ((value - target) / scale, time.perf_counter() - t0)
        return cache[mu]

    rows = []

    def report():
        for r in rows:
            r["mu_error_rel"] = abs(r["mu"] - MU_TRUE) / MU_TRUE
        table = [[r["method"], r["start"], f"{r['mu']:.5f}", f"{r['mu_error_rel']:.2%}", f"{r['residual']:+.3f}",
                  r["evaluations"], r["kind"], f"{r['wall_s']:.1f}", r["converged"]] for r in rows]
        meta = {k: v for k, v in problem.items() if k not in ("objective", "notes", "name")}
        common.write(problem["name"], dict(meta, rows=rows), ["method", "start μ", "fitted μ", "|error| / 0.35",
                     "scaled residual", "evaluations", "one evaluation", "wall (s)", "reached tolerance"], table,
                     notes=problem["notes"])

    for start in [float(s) for s in args.starts.split(",")]:
        result = jaxmps.calibrate(problem["scene"], {problem["observable"]: target}, ["mu"], t_end=problem["t_end"],
                                  members=problem["members"], seed=problem["seed"], mu=start, tol=tol,
                                  jacobian=problem["jacobian"], scales={problem["observable"]: scale}, progress=False,
                                  **problem["options"])
        last = (result.observables[problem["observable"]] - target) / scale
        kind = "value" if problem["jacobian"] == "secant" else "value + Jacobian"
        rows.append(dict(method=f"gauss-newton ({problem['jacobian']} Jacobian)", start=start, mu=result.fitted["mu"],
                         residual=last, evaluations=result.evaluations, kind=kind, wall_s=result.wall_time_s,
                         converged=result.converged))
        print(rows[-1], flush=True)

        # bisection on the residual's sign
        evals, wall = 0, 0.0
        lo, hi = problem["bracket"]
        best = (math.inf, start)
        while True:
            mu = 0.5 * (lo + hi) if evals else start
            r, seconds = residual(mu)
            evals, wall = evals + 1, wall + seconds
            best = min(best, (abs(r), mu))
            if abs(r) < tol or evals >= 40 or hi - lo < 1e-6:
                break
            if (r > 0) == problem["rises_with_mu"]:  # the observable is above its target at mu: less friction
                hi = min(hi, mu)
            else:
                lo = max(lo, mu)
        r_best, mu_best = best
        rows.append(dict(method="bisection", start=start, mu=mu_best, residual=residual(mu_best)[0], evaluations=evals,
                         kind="value", wall_s=wall, converged=r_best < tol))
        print(rows[-1], flush=True)

        # Nelder-Mead in log mu, stopped at the same residual
        count = dict(n=0, mu=start, r=math.inf, wall=0.0)

        def loss(z):
            mu_ = float(math.exp(z[0]))
            r_, seconds_ = residual(mu_)
            count["n"] += 1
            count["wall"] += seconds_
            if abs(r_) < abs(count["r"]):
                count.update(mu=mu_, r=r_)
            if abs(r_) < tol:
                raise Stop
            return r_ * r_

        try:
            scipy.optimize.minimize(loss, [math.log(start)], method="Nelder-Mead",
                                    options=dict(maxfev=60, xatol=1e-6, fatol=1e-8,
                                                 initial_simplex=[[math.log(start)], [math.log(start) + 0.2]]))
        except Stop:
            pass
        rows.append(dict(method="nelder-mead", start=start, mu=count["mu"], residual=count["r"], evaluations=count["n"],
                         kind="value", wall_s=count["wall"], converged=abs(count["r"]) < tol))
        print(rows[-1], flush=True)
        report()  # a run stopped halfway keeps the starts finished so far


if __name__ == "__main__":
    main()
