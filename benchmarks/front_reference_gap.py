"""How near the experiments a dam-break front can be while it follows Koshizuka & Oka's MPS curve.

    python benchmarks/front_reference_gap.py [--tolerance 0.05]

The solver's front target is the surge front within 0.05 L of Koshizuka & Oka's own MPS curve; the
peers comparison (peers.py) also ranks codes by their RMS relative distance from the experiments (Martin & Moyce 1952, Koshizuka & Oka's
experiment). The two references are far apart: the experiments lag the MPS curve (gate opening and
floor friction, which the simulations do not model). This script measures, from the reference data
alone and over the same window as every front figure (T in [0.4, 2.9]):

* the MPS curve's own RMS relative distance from each experiment;
* the least RMS relative distance that any front can have while it stays within ``tolerance`` of the
  MPS curve at each of the experiment's times: at each time the front moves from the MPS curve
  towards the measured value by at most ``tolerance`` (the relative error there is
  ``max(|ΔZ| - tolerance, 0) / Z``);
* the same for the MPS curve moved by ``tolerance`` towards the experiments everywhere, which is the
  edge of the front target measured as that target is (mean |ΔZ| = tolerance at the curve's times).

No simulation runs. Writes results/front_reference_gap.json and .md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

from jaxmps import observables  # noqa: E402

WINDOW = (0.4, 2.9)


def gap(t_mps, z_mps, t_exp, z_exp, tolerance: float) -> dict:
    """RMS relative distances from one experiment (see the module docstring) → dict of floats."""
    sel = (t_exp >= WINDOW[0]) & (t_exp <= WINDOW[1]) & (t_exp <= t_mps.max()) & (t_exp >= t_mps.min())
    z_ref = z_exp[sel]
    lead = np.interp(t_exp[sel], t_mps, z_mps) - z_ref  # > 0 where the MPS curve runs ahead
    closest = np.maximum(np.abs(lead) - tolerance, 0.0) / z_ref
    moved = observables.curve_error(t_mps, z_mps - tolerance * np.sign(np.mean(lead)), t_exp, z_exp, WINDOW)
    return dict(
        n_points=int(sel.sum()),
        mps_curve_rms_relative=float(np.sqrt(np.mean((lead / z_ref) ** 2))),
        mps_curve_mean_relative=float(np.mean(lead / z_ref)),
        least_rms_relative_within_tolerance_pointwise=float(np.sqrt(np.mean(closest ** 2))),
        rms_relative_of_curve_moved_by_tolerance=moved["rms_relative"],
    )


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tolerance", type=float, default=0.05, help="distance from the MPS curve, in L")
    args = parser.parse_args(argv)
    ko = observables.load_reference("koshizuka_oka")
    mm = observables.load_reference("martin_moyce")
    t_mps, z_mps = ko["mps"]
    experiments = {"Martin & Moyce": mm["front"], "Koshizuka & Oka's experiment": ko["experiment"]}
    rows, data = [], dict(tolerance_L=args.tolerance, window_T=list(WINDOW), experiments={})
    for name, (t_exp, z_exp) in experiments.items():
        g = gap(t_mps, z_mps, t_exp, z_exp, args.tolerance)
        data["experiments"][name] = g
        rows.append([name, g["n_points"], g["mps_curve_rms_relative"], g["mps_curve_mean_relative"],
                     g["least_rms_relative_within_tolerance_pointwise"], g["rms_relative_of_curve_moved_by_tolerance"]])
    common.write(
        "front_reference_gap", data,
        ["experiment", "points", "K&O MPS curve: RMS relative", "signed mean",
         f"least RMS relative within {args.tolerance} L of the curve at every time",
         f"the curve moved {args.tolerance} L towards the experiment"],
        rows,
        notes=(f"From the reference data alone (no simulation), T in [{WINDOW[0]}, {WINDOW[1]}]. A front that meets "
               f"the front target by staying within {args.tolerance} L of Koshizuka & Oka's MPS curve at every time "
               "cannot be nearer the experiments than the fifth column. `python benchmarks/front_reference_gap.py`."),
    )


if __name__ == "__main__":
    main()
