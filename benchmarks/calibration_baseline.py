"""Gauss–Newton through the rollout against derivative-free baselines, in simulator evaluations.

    python benchmarks/calibration_baseline.py     # about 5 min on 2 cores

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
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

SMALL = dict(l0=0.02, width=0.1, height=0.2, floor_length=0.6)
T_END, MEMBERS, TOL, SCALE = 0.3, 2, 0.01, 0.01


class Stop(Exception):
    pass


def main():
    import argparse

    argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter).parse_args()
    import scipy.optimize

    import jaxmps
    from jaxmps.calibrate import make_objective

    truth = jaxmps.build_scene("granular-collapse", mu=0.35, **SMALL)
    objective = make_objective(truth, ["mu"], ["runout_m"], T_END, members=MEMBERS)
    target = float(objective.value(np.array([0.35]))[0][0])
    objective.value(np.array([0.3]))  # compiled
    rows = []
    for start in (0.15, 0.7):
        result = jaxmps.calibrate("granular-collapse", {"runout_m": target}, ["mu"], t_end=T_END, members=MEMBERS,
                                  mu=start, tol=TOL, progress=False, **SMALL)
        rows.append(dict(method="gauss-newton", start=start, mu=result.fitted["mu"], evaluations=result.evaluations,
                         kind="value + Jacobian", wall_s=result.wall_time_s, converged=result.converged))
        print(rows[-1], flush=True)

        # bisection on the residual's sign
        evals, t0 = 0, time.perf_counter()
        lo, hi, mu = 0.1, 1.0, start
        while True:
            mu = 0.5 * (lo + hi) if evals else start
            r = (float(objective.value(np.array([mu]))[0][0]) - target) / SCALE
            evals += 1
            if abs(r) < TOL or evals >= 60:
                break
            if r > 0:  # run-out too long: more friction
                lo = max(lo, mu)
            else:
                hi = min(hi, mu)
        rows.append(dict(method="bisection", start=start, mu=mu, evaluations=evals, kind="value",
                         wall_s=time.perf_counter() - t0, converged=abs(r) < TOL))
        print(rows[-1], flush=True)

        # Nelder-Mead in log mu, stopped at the same residual
        count = dict(n=0, mu=start, r=math.inf)
        t0 = time.perf_counter()

        def loss(z):
            mu_ = float(math.exp(z[0]))
            r_ = (float(objective.value(np.array([mu_]))[0][0]) - target) / SCALE
            count["n"] += 1
            if abs(r_) < abs(count["r"]):
                count.update(mu=mu_, r=r_)
            if abs(r_) < TOL:
                raise Stop
            return r_ * r_

        try:
            scipy.optimize.minimize(loss, [math.log(start)], method="Nelder-Mead",
                                    options=dict(maxfev=80, xatol=1e-6, fatol=1e-8, initial_simplex=[[math.log(start)], [math.log(start) + 0.2]]))
        except Stop:
            pass
        rows.append(dict(method="nelder-mead", start=start, mu=count["mu"], evaluations=count["n"], kind="value",
                         wall_s=time.perf_counter() - t0, converged=abs(count["r"]) < TOL))
        print(rows[-1], flush=True)
    for r in rows:
        r["mu_error_rel"] = abs(r["mu"] - 0.35) / 0.35
    table = [[r["method"], r["start"], f"{r['mu']:.5f}", f"{r['mu_error_rel']:.2%}", r["evaluations"], r["kind"],
              f"{r['wall_s']:.1f}", r["converged"]] for r in rows]
    common.write("calibration_baseline", dict(target_runout_m=target, rows=rows, scene=SMALL, t_end=T_END,
                                              members=MEMBERS, tol=TOL),
                 ["method", "start μ", "fitted μ", "|error| / 0.35", "evaluations", "one evaluation", "wall (s)",
                  "reached tolerance"], table,
                 notes=f"granular-collapse {SMALL}, t = {T_END} s, {MEMBERS} members; target run-out {target:.4f} m "
                       f"(μ = 0.35); stop at |residual| < {TOL} × 1 cm.")


if __name__ == "__main__":
    main()
