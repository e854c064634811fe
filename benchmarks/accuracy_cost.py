"""Run time against error on the paper's dam break: resolution, Courant number, CG tolerance, source, precision.

    python benchmarks/accuracy_cost.py            # full grid (~15-25 min on 2 cores)
    python benchmarks/accuracy_cost.py --quick    # l0 = 1 and 0.75 cm only, 9 runs (~3 min on 2 cores)
    python benchmarks/accuracy_cost.py --ladders  # the resolution ladder at the fixed and the adaptive step only

Every run is the fluid dam break (column 0.15 x 0.30 m, tank 0.60 m) to T = t sqrt(2g/L) = 3, each
in its own process (float64 needs its own JAX configuration; memory is returned between runs). The
grid is one factor at a time around the defaults (l0 = 5 mm, Courant 0.2 at sqrt(2gH), CG tolerance
3e-4, the fluid default, mixed source, float32) plus the resolution ladder l0 in {10, 7.5, 5, 3.5, 2.5} mm, which gives
the observed convergence: the log-log slope of the front's distance to the finest run (self-
convergence) and of its distance to Koshizuka & Oka's MPS curve. Writes results/accuracy_cost.json,
.md and accuracy_cost.png (error against wall time, the Pareto front marked).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

T_END = 0.27  # T = 3.0 at L = 0.15 m
# the shipped fluid defaults (cg_tol: jaxmps.spec.FLUID_CG_TOL, 1e-5 before 2026-12-20)
BASE = dict(l0=0.005, courant=0.2, cg_tol=3e-4, pressure_source="mixed", float64=False, max_dt_halvings=0)
LADDER = (0.01, 0.0075, 0.005, 0.0035, 0.0025)
# the adaptive step (rollout.simulate's adaptive_courant) under the Courant-0.3 cap, halvings as the backstop
ADAPTIVE = dict(courant=0.3, max_dt_halvings=4, adaptive_courant=0.3)


def grid(quick: bool, ladders: bool = False) -> list[dict]:
    if ladders:
        return [dict(BASE, l0=l0) for l0 in LADDER] + [dict(BASE, l0=l0, **ADAPTIVE) for l0 in LADDER]
    if quick:
        ladder = [0.01, 0.0075]
        configs = [dict(BASE, l0=l0) for l0 in ladder]
        configs += [dict(BASE, l0=0.01, **ADAPTIVE)]  # the adaptive ladder: the full grid's
        # the fixed steps at Courant 0.3 and 0.4 only show the run-time guard stopping them at the far
        # wall, which stability.py's Courant sweep already grades; quick runs them with halvings only
        configs += [dict(BASE, l0=0.01, courant=0.1)]
        configs += [dict(BASE, l0=0.01, courant=0.3, max_dt_halvings=4)]  # 0.4 with halvings: the full grid's
        configs += [dict(BASE, l0=0.01, cg_tol=t) for t in (1e-3, 1e-7)]
        configs += [dict(BASE, l0=0.01, pressure_source="original"), dict(BASE, l0=0.01, float64=True)]
        return configs
    configs = [dict(BASE, l0=l0) for l0 in LADDER]
    configs += [dict(BASE, l0=l0, **ADAPTIVE) for l0 in LADDER]
    configs += [dict(BASE, courant=c) for c in (0.1, 0.3, 0.4)]
    # the same time steps, halved for the chunks that would break the Courant limit (at the far wall)
    configs += [dict(BASE, courant=c, max_dt_halvings=4) for c in (0.3, 0.4)]
    configs += [dict(BASE, cg_tol=t) for t in (1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8)]
    configs += [dict(BASE, cg_tol=t, float64=True) for t in (1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8)]
    configs += [dict(BASE, pressure_source="original"), dict(BASE, pressure_source="original", courant=0.1)]
    return configs


def worker(config: dict) -> dict:
    """One dam-break run in this process (``dam_break.run``); returns its cost and front errors."""
    import dam_break

    l0 = config["l0"]
    r = dam_break.run(l0, T_END, config["float64"], max_dt_halvings=config.get("max_dt_halvings", 0),
                      courant=config["courant"], adaptive_courant=config.get("adaptive_courant"), cg_tol=config["cg_tol"], pressure_source=config["pressure_source"])
    front = r["front"]
    return dict(config, dt=r["dt"], particles=r["particles"], steps=r["steps"], dt_halvings=r["dt_halvings"],
                error=r["error"].splitlines()[0] if r["error"] else None,
                wall_s=r["wall_s_after_compile"] + r["compile_s"], compile_s=r["compile_s"], simulated_s=r["simulated_s"],
                cg_iterations_mean=r["cg_iterations_mean"],
                front_error_ko_mps=front["vs_koshizuka_oka_mps"]["mean_abs"],
                front_rms_rel_martin_moyce=front["vs_martin_moyce"]["rms_relative"], T=front["T"], Z=front["Z"])


def pareto(points: list[tuple[float, float]]) -> list[bool]:
    """Marks the points no other point beats in both wall time and error."""
    return [not any((w2 <= w and e2 <= e) and (w2 < w or e2 < e) for w2, e2 in points) for w, e in points]


def self_convergence(runs: list[dict], on_ladder=None) -> dict:
    """Front distance of each resolution to the finest one over T in [0.4, 2.9], and its log-log slope
    (the runs ``on_ladder`` selects; default the fixed-step ladder at the base settings)."""
    ladder = sorted((r for r in runs if (on_ladder or _is_ladder)(r)), key=lambda r: -r["l0"])
    if len(ladder) < 3:
        return {}
    finest = ladder[-1]
    T_grid = np.linspace(0.4, 2.9, 101)
    Z_fine = np.interp(T_grid, finest["T"], finest["Z"])
    rows = []
    for r in ladder[:-1]:
        rows.append(dict(l0=r["l0"], distance_to_finest=float(np.mean(np.abs(np.interp(T_grid, r["T"], r["Z"]) - Z_fine))),
                         error_ko_mps=r["front_error_ko_mps"]))
    l0 = np.log([row["l0"] for row in rows])
    slope_self = float(np.polyfit(l0, np.log([row["distance_to_finest"] for row in rows]), 1)[0])
    slope_ko = float(np.polyfit(np.log([r["l0"] for r in ladder]), np.log([r["front_error_ko_mps"] for r in ladder]), 1)[0])
    return dict(finest_l0=finest["l0"], rows=rows, slope_self=slope_self, slope_vs_ko_mps=slope_ko)


def _is_adaptive_ladder(r):
    return (all(r.get(k) == v for k, v in ADAPTIVE.items())
            and all(r.get(k) == BASE[k] for k in ("cg_tol", "pressure_source", "float64")))


def _is_ladder(r):
    return (all(r.get(k, 0) == BASE[k] for k in ("courant", "cg_tol", "pressure_source", "float64", "max_dt_halvings"))
            and not r.get("adaptive_courant"))


def label(r: dict) -> str:
    parts = [f"l0={r['l0'] * 1e3:g}mm", f"C={r['courant']}", f"tol={r['cg_tol']:.0e}",
             r["pressure_source"], "f64" if r["float64"] else "f32"]
    if r.get("max_dt_halvings"):
        parts.append(f"halvings<={r['max_dt_halvings']}")
    if r.get("adaptive_courant"):
        parts.append(f"adaptive {r['adaptive_courant']}")
    return " ".join(parts)


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--ladders", action="store_true", help="only the resolution ladder at the fixed and the adaptive "
                    "step (results/accuracy_cost_ladders.*)")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print("RESULT " + json.dumps(worker(json.loads(args.worker))), flush=True)
        return
    runs = []
    for config in grid(args.quick, args.ladders):
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, __file__, "--worker", json.dumps(config)], capture_output=True, text=True)
        line = [s for s in proc.stdout.splitlines() if s.startswith("RESULT ")]
        if proc.returncode or not line:
            runs.append(dict(config, error=f"exit {proc.returncode}: {proc.stderr.strip().splitlines()[-1:]}",
                             wall_s=float("nan"), front_error_ko_mps=float("nan")))
        else:
            runs.append(json.loads(line[0][7:]))
        r = runs[-1]
        print(f"[{time.perf_counter() - t0:5.0f} s] {label(r)}: wall {r['wall_s']:.1f} s, "
              f"|dZ| vs K&O MPS {r['front_error_ko_mps']:.4f}" + (f"  ERROR {r['error']}" if r.get("error") else ""),
              flush=True)
    ok = [r for r in runs if np.isfinite(r["wall_s"]) and np.isfinite(r["front_error_ko_mps"]) and not r.get("error")]
    front_flags = pareto([(r["wall_s"], r["front_error_ko_mps"]) for r in ok])
    for r, flag in zip(ok, front_flags):
        r["pareto"] = flag
    convergence = self_convergence(ok)
    convergence_adaptive = self_convergence(ok, _is_adaptive_ladder)
    # The front is the leading particle: runs that differ only in solver round-off (CG tolerance
    # <= 1e-5, either precision, at the base resolution, Courant number and source) scatter by this
    # much near the far wall. Differences below it are not resolved by this metric.
    same = [r["front_error_ko_mps"] for r in ok if r["cg_tol"] <= 1e-5 and r["l0"] == BASE["l0"]
            and r["courant"] == BASE["courant"] and r["pressure_source"] == BASE["pressure_source"]
            and not r.get("max_dt_halvings")]
    noise = float(max(same) - min(same)) if len(same) >= 2 else float("nan")
    best = min(r["front_error_ko_mps"] for r in ok)
    within = sorted((r for r in ok if r["front_error_ko_mps"] <= best + (noise if np.isfinite(noise) else 0.0)),
                    key=lambda r: r["wall_s"])
    recommended = label(within[0]) if within else None
    rows = [[label(r), r.get("particles", ""), r.get("dt", ""), r.get("steps", ""), r.get("cg_iterations_mean", ""),
             r["wall_s"], r["front_error_ko_mps"], r.get("front_rms_rel_martin_moyce", ""),
             "yes" if r.get("pareto") else "", r.get("error") or ""] for r in runs]
    notes = [f"Dam break to t = {T_END} s (T = 3). Wall time includes compilation (one process per run). "
             "Error: mean |dZ| of the front Z = x/L against Koshizuka & Oka's MPS curve over T in [0.4, 2.9]; "
             "RMS relative error against Martin & Moyce over T in [0.4, 3.0]. Pareto: no other run is both faster "
             "and closer."]
    if convergence:
        notes.append(f"Observed convergence (CG {BASE['cg_tol']:g}, Courant 0.2, float32): the front's distance to the "
                     f"l0 = {convergence['finest_l0'] * 1e3:g} mm run falls with slope {convergence['slope_self']:.2f} "
                     f"in log l0; its distance to K&O's MPS curve with slope {convergence['slope_vs_ko_mps']:.2f} "
                     "(K&O's curve is itself an l0 = 5 mm-class MPS result, not the converged solution).")
    if convergence_adaptive:
        notes.append(f"With the adaptive step (adaptive_courant 0.3 under the Courant-0.3 cap): slope "
                     f"{convergence_adaptive['slope_self']:.2f} to its own l0 = "
                     f"{convergence_adaptive['finest_l0'] * 1e3:g} mm run, {convergence_adaptive['slope_vs_ko_mps']:.2f} "
                     "to K&O's MPS curve.")
    if np.isfinite(noise):
        notes.append(f"Noise floor of the metric: the {len(same)} runs at the base settings with CG tolerance <= 1e-5 "
                     f"(float32 and float64) scatter over {min(same):.4f}-{max(same):.4f} L ({noise:.4f} L); the "
                     "front is one leading particle, and the runs part near the far wall (T > 2.5).")
    if recommended:
        notes.append(f"Cheapest run within that floor of the best error ({best:.4f} L): {recommended}.")
    data = dict(t_end=T_END, quick=args.quick, ladders=args.ladders, runs=runs, convergence=convergence,
                convergence_adaptive=convergence_adaptive, recommended=recommended,
                noise_floor=noise, best_error=best)
    header = ["run", "particles", "dt (s)", "steps", "CG it/step", "wall (s)", "mean abs dZ vs K&O MPS",
              "RMS rel vs M&M", "Pareto", "error"]
    name = "accuracy_cost_ladders" if args.ladders else "accuracy_cost"
    common.write(name, data, header, rows, "\n\n".join(notes))
    plot(ok, common.RESULTS / f"{name}.png")


def plot(runs, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    groups = {"resolution": _is_ladder, "resolution, adaptive step": _is_adaptive_ladder,
              "float64": lambda r: r["float64"], "original source": lambda r: r["pressure_source"] == "original"}
    done = set()
    for name, test in groups.items():
        sel = [r for r in runs if test(r) and id(r) not in done]
        done |= {id(r) for r in sel}
        if not sel:
            continue
        ax.scatter([r["wall_s"] for r in sel], [r["front_error_ko_mps"] for r in sel], label=name, s=30)
    rest = [r for r in runs if id(r) not in done]
    if rest:
        ax.scatter([r["wall_s"] for r in rest], [r["front_error_ko_mps"] for r in rest], label="Courant / CG tol (f32)", s=30)
    front = sorted((r for r in runs if r.get("pareto")), key=lambda r: r["wall_s"])
    ax.plot([r["wall_s"] for r in front], [r["front_error_ko_mps"] for r in front], "k--", lw=1, label="Pareto front")
    for r in runs:
        ax.annotate(label(r).replace(" mixed", "").replace(" f32", ""), (r["wall_s"], r["front_error_ko_mps"]),
                    fontsize=5, alpha=0.7)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("wall time incl. compile (s)")
    ax.set_ylabel("mean |dZ| vs Koshizuka & Oka MPS")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)


if __name__ == "__main__":
    main()
