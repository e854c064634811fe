"""Still water second by second: does the spurious speed decay after the settling period, and how fast?

    python benchmarks/still_water_seconds.py [--t-end 11] [--set NAME=VALUE ...] [--name still_water_seconds]
    python benchmarks/still_water_seconds.py --set fluid_hard_core_ratio=0.97 --name still_water_seconds_fluid_hard_core

The test suite's column (0.2 x 0.2 m, l0 = 1 cm, 400 fluid particles) in three runs that differ only by
dt x (1, 1 + 1e-5, 1 - 1e-5), as in ``tests/test_flows.py`` (one trajectory of this column is chaotic).
Per run: the max and RMS speed over sqrt(gH) over the test's window t in [1, 6] s and over [1, t_end],
the mean bottom pressure over rho g (H - y), and the fastest particle of each whole second after the
first (t = 1-2 s, 2-3 s, ...), which says whether the noise is a start-up transient that dies away or a
level the scheme keeps. Target (issue 2): below 1 % of sqrt(gH).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

L0, H, WIDTH, SETTLE, WINDOW_END = 0.01, 0.2, 0.2, 1.0, 6.0
DT_SCALES = (1.0, 1.0 + 1e-5, 1.0 - 1e-5)


def measure(options: dict, dt_scale: float, t_end: float) -> dict:
    import jaxmps
    from jaxmps import observables as obs

    base = jaxmps.build_scene("hydrostatic", l0=L0, width=WIDTH, height=H, **options)
    scene = dataclasses.replace(base, params=base.params.replace(dt=base.params.dt * dt_scale))
    kind = np.asarray(scene.state.kind)
    fluid = kind == jaxmps.FLUID
    t0 = time.perf_counter()
    result, error = common.simulate_to_failure(scene, t_end, frame_dt=0.05, progress=False)
    error = error and error[:120]
    g, rho = 9.81, float(scene.params.rho)
    depth = scene.info["water_depth"]  # H, or the close-packed lattice's whole rows (0.1954 m)
    scale = np.sqrt(g * depth)
    times = result.times
    speed = np.linalg.norm(result.frames["velocity"][:, fluid], axis=-1) / scale  # [frames, fluid]
    settled = times >= SETTLE - 1e-9
    window = settled & (times <= WINDOW_END + 1e-9)
    ratio = obs.bottom_pressure(result.frames["position"][settled], result.frames["pressure"][settled], kind, L0,
                                depth, rho, g)
    per_second = [float(speed[(times >= s - 1e-9) & (times < s + 1 - 1e-9)].max())
                  for s in np.arange(SETTLE, np.floor(times[-1] + 1e-9))]
    return dict(dt=float(scene.params.dt), dt_scale=dt_scale, error=error, reached_s=float(times[-1]),
                window_max=float(speed[window].max()), window_rms=float(np.sqrt(np.mean(speed[window] ** 2))),
                all_max=float(speed[settled].max()), all_rms=float(np.sqrt(np.mean(speed[settled] ** 2))),
                bottom_pressure_mean=float(ratio.mean()), bottom_pressure_std=float(ratio.std()),
                per_second_max=per_second, wall_s=time.perf_counter() - t0)


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--t-end", type=float, default=11.0)
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE")
    ap.add_argument("--name", default="still_water_seconds")
    args = ap.parse_args()
    from jaxmps.cli import parse_sets

    options = parse_sets("hydrostatic", args.set)
    runs, rows = [], []
    for dt_scale in DT_SCALES:
        print(f"[still water] {options or 'defaults'}, dt x {dt_scale}", flush=True)
        r = measure(options, dt_scale, args.t_end)
        runs.append(r)
        rows.append([f"{dt_scale:.5f}", r["error"] or "ok", f"{100 * r['window_max']:.1f} % ({100 * r['window_rms']:.2f} %)",
                     f"{100 * r['all_max']:.1f} % ({100 * r['all_rms']:.2f} %)", f"{r['bottom_pressure_mean']:.3f}",
                     " ".join(f"{100 * m:.2f}" for m in r["per_second_max"])])
    label = ", ".join(f"{k}={v}" for k, v in options.items()) or "the defaults"
    notes = (f"Still water {WIDTH} x {H} m at l0 = {L0} m, {label}, {args.t_end:g} s; statistics from t = {SETTLE:g} s. "
             "Speeds in % of sqrt(gH); target: max below 1 %.")
    common.write(args.name, dict(l0=L0, height=H, width=WIDTH, t_end=args.t_end, settle=SETTLE, options=options,
                                 runs=runs),
                 ["dt scale", "run", f"max (RMS), t in [{SETTLE:g}, {WINDOW_END:g}] s",
                  f"max (RMS), t in [{SETTLE:g}, {args.t_end:g}] s", "mean p / rho g (H-y)",
                  "fastest particle of each second from t = 1 s (%)"], rows, notes)


if __name__ == "__main__":
    main()
