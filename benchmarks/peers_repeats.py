"""The peers comparison repeated: jaxmps and PySPH's fast schemes, interleaved, medians and ranges.

    flock /tmp/jaxmps_timing.lock python benchmarks/peers_repeats.py [--repeats 3] [--l0 0.005] [--cores 2]
    flock /tmp/jaxmps_timing.lock python benchmarks/peers_repeats.py --cores 1 \
        --codes jaxmps,jaxmps-adaptive,pysph-wcsph,pysph-sisph-dt1e-3 --name peers_repeats_1core

One invocation of ``peers.py`` times each code once, and on this kind of machine single runs of the
same code differ by up to 30 % between invocations. Here every code of the list runs ``--repeats``
times in turn (round 1: each code once, round 2: each code once, ...), through ``peers.run_one``
(same drivers, same pinning, same timing rules; PySPH's venv must exist: run ``peers.py`` once).
Reports each code's median wall time per simulated second with its range, and the ratio of the
fastest PySPH scheme's median to each jaxmps variant's median. Writes results/peers_repeats.json/.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import common  # noqa: E402
import peers  # noqa: E402

DEFAULT_CODES = "jaxmps,jaxmps-adaptive,pysph-wcsph+openmp,pysph-sisph-dt1e-3+openmp"


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--l0", type=float, default=0.005)
    ap.add_argument("--cores", type=int, default=2)
    ap.add_argument("--t-end", type=float, default=0.27)
    ap.add_argument("--codes", default=DEFAULT_CODES, help="comma list; '+openmp' runs a PySPH scheme with --openmp")
    ap.add_argument("--name", default="peers_repeats", help="results file stem (e.g. peers_repeats_1core)")
    args = ap.parse_args()
    codes = args.codes.split(",")
    peers.write_drivers()
    runs = {code: [] for code in codes}
    for round_ in range(args.repeats):
        for code in codes:
            base, openmp = code.removesuffix("+openmp"), code.endswith("+openmp")
            r = peers.run_one(base, args.l0, args.cores, args.t_end, timeout=1800, openmp=openmp)
            wall = r.get("wall_per_simulated_second", float("nan")) if r.get("status") == "ok" else float("nan")
            front = peers.front_errors(r)[0]
            runs[code].append(dict(wall_per_simulated_second=wall, front_ko_mps=front, status=r.get("status")))
            print(f"[repeats] round {round_ + 1} {code}: {wall:.2f} s per simulated s, front {front:.4f} L", flush=True)

    def median(code):
        w = [x["wall_per_simulated_second"] for x in runs[code]]
        return float(np.nanmedian(w)) if np.isfinite(w).any() else float("nan")

    pysph = [c for c in codes if c.startswith("pysph") and np.isfinite(median(c))]
    fastest = min(pysph, key=median) if pysph else None
    rows, summary = [], {}
    for code in codes:
        w = np.array([x["wall_per_simulated_second"] for x in runs[code]])
        m = median(code)
        ratio = median(fastest) / m if fastest and code.startswith("jaxmps") else None
        summary[code] = dict(median=m, min=float(np.nanmin(w)), max=float(np.nanmax(w)), runs=runs[code],
                             speedup_vs_fastest_pysph_median=ratio)
        rows.append([code, len(w), m, f"{np.nanmin(w):.2f}-{np.nanmax(w):.2f}", runs[code][0]["front_ko_mps"],
                     f"{ratio:.2f}" if ratio else ""])
    notes = (f"Dam break at l0 = {args.l0} m, {args.cores} core(s), t_end = {args.t_end} s; {args.repeats} rounds, "
             "each code once a round, in the order listed. Wall time per simulated second as peers.py times it "
             "(jaxmps after its compiling chunk, PySPH its solve()). jaxmps-adaptive: adaptive_courant 0.3 under "
             "the Courant-0.3 cap, max_dt_halvings 4, what `jaxmps run dam-break` does by default; jaxmps: the "
             "scene's fixed Courant-0.2 step (`--fixed-step`, and the step of every differentiated rollout). "
             + (f"Fastest PySPH scheme by median: {fastest}." if fastest else "No PySPH run finished."))
    common.write(args.name, dict(l0=args.l0, cores=args.cores, t_end=args.t_end, repeats=args.repeats,
                                       fastest_pysph=fastest, codes=summary),
                 ["code", "runs", "median s per sim s", "range", "front vs K&O MPS (L)", "fastest PySPH median / this"],
                 rows, notes)


if __name__ == "__main__":
    main()
