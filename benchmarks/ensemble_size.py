"""How many perturbed members make the ensemble-mean observable smooth enough to calibrate on.

    python benchmarks/ensemble_size.py            # about 15 min on 2 cores

For each ensemble size M, the ensemble-mean observable is evaluated on a fine μ grid; its
roughness is the RMS deviation from a quadratic fit over the grid, in units of the observable's
change over one grid step of that fit (roughness < 1: the grid-step trend dominates the noise, a
secant or Gauss–Newton step sees the trend). Observables: run-out of the small granular collapse
(l0 = 2 cm, 0.3 s; the recovery test's scene) and the soft angle of the repose heap (l0 = 1 cm, 1 s).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402


def study(scene_name, observable, options, t_end, mus, sizes, seed=3):
    import jaxmps
    from jaxmps.calibrate import make_objective

    rows = []
    for m in sizes:
        scene = jaxmps.build_scene(scene_name, mu=float(mus[0]), **{"granular_model": "paper", **options})
        objective = make_objective(scene, ["mu"], [observable], t_end, members=m, seed=seed)
        t0 = time.perf_counter()
        values = np.array([objective.value(np.array([mu]))[0][0] for mu in mus])
        wall = time.perf_counter() - t0
        fit = np.polyval(np.polyfit(mus, values, 2), mus)
        step_change = float(np.abs(np.diff(fit)).mean())
        roughness = float(np.sqrt(np.mean((values - fit) ** 2)) / max(step_change, 1e-12))
        monotone = float(np.mean(np.sign(np.diff(values)) == np.sign(np.diff(fit))))
        rows.append(dict(scene=scene_name, observable=observable, members=m, mus=list(map(float, mus)),
                         values=values.tolist(), roughness=roughness, monotone_fraction=monotone,
                         trend_per_step=step_change, wall_s=wall))
        print({k: v for k, v in rows[-1].items() if k not in ("mus", "values")}, flush=True)
    return rows


def main():
    import argparse

    argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter).parse_args()
    rows = study("granular-collapse", "runout_m", dict(l0=0.02, width=0.1, height=0.2, floor_length=0.6), 0.3,
                 np.linspace(0.30, 0.40, 21), [1, 2, 4, 8])
    rows += study("repose", "repose_angle_deg", dict(l0=0.01), 1.0, np.linspace(0.30, 0.50, 9), [1, 4])
    table = [[r["scene"], r["observable"], r["members"], f"{r['roughness']:.2f}", f"{r['monotone_fraction']:.0%}",
              f"{r['trend_per_step']:.3g}", f"{r['wall_s']:.0f}"] for r in rows]
    common.write("ensemble_size", dict(rows=rows),
                 ["scene", "observable", "members", "roughness (grid steps)", "steps with the trend's sign",
                  "trend per grid step", "wall (s)"], table,
                 notes="Roughness: RMS deviation of the ensemble mean from a quadratic fit over the μ grid, divided by "
                       "the fit's mean change per grid step (run-out: 21 values in [0.30, 0.40]; angle: 9 values in "
                       "[0.30, 0.50]).")


if __name__ == "__main__":
    main()
