"""Writes hard_core_dam_break.png of docs/model.md (python docs/figures/make_hard_core_figure.py, ~10 min on 2 cores).

The paper's solid dam break at its own spacing (l0 = 5 mm, 1,800 solid particles) at mu = 0.2 and 0.4: the
default solve (the paper's implicit neighbour-mean condition) against pairwise Coulomb friction with the
grains' hard core (``hard_core_ratio=0.9``) and without the pressure-gradient correction. Snapshots at
t = 0.3, 0.6 and 2.0 s; the numbers it prints (run-out, height at the back wall, angle, largest and median
speed at the end, nearest-neighbour distance) are the ones docs/model.md quotes.
"""

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import jaxmps  # noqa: E402
from jaxmps import observables as obs  # noqa: E402
from jaxmps.plot import snapshot  # noqa: E402

HERE = Path(__file__).resolve().parent
L0, T_END = 0.005, 2.0
HARD_CORE = dict(friction_stage="pairwise", hard_core_ratio=0.9, gradient_correction=False)
cases = {f"{label}, μ = {mu}": dict(options, mu=mu)
         for label, options in [("default (implicit)", {}), ("pairwise + hard core", HARD_CORE)] for mu in (0.2, 0.4)}
times = [0.3, 0.6, T_END]
fig, axes = plt.subplots(len(cases), len(times), figsize=(10, 7.2), squeeze=False)
summary = {}
for row, (name, options) in enumerate(cases.items()):
    scene = jaxmps.build_scene("dam-break", material="solid", l0=L0, granular_model="paper", **options)
    run = jaxmps.simulate(scene, t_end=T_END, frame_dt=0.1, progress=False)
    kind = np.asarray(scene.state.kind)
    final = run.frames["position"][-1]
    solid = kind == jaxmps.SOLID
    speed = np.linalg.norm(run.frames["velocity"][-1][solid], axis=-1)
    x = final[solid]
    gaps = np.linalg.norm(x[:, None] - x[None], axis=-1)
    np.fill_diagonal(gaps, np.inf)
    nearest = gaps.min(1) / L0
    summary[name] = dict(runout_m=obs.runout_m(final, kind, L0), final_height_m=obs.final_height_m(final, kind, L0),
                         repose_angle_deg=obs.repose_angle_deg(final, kind, L0), max_speed=float(speed.max()),
                         median_speed=float(np.median(speed)), nearest_median_l0=float(np.median(nearest)),
                         nearest_p5_l0=float(np.percentile(nearest, 5)), options=options)
    print(name, json.dumps(summary[name]), flush=True)
    for col, t in enumerate(times):
        f = int(np.argmin(np.abs(run.times - t)))
        snapshot(axes[row, col], run.frames["position"][f], kind, l0=L0, limits=((-0.03, 0.63), (-0.03, 0.33)),
                 title=f"{name}, t = {run.times[f]:.1f} s")
        axes[row, col].title.set_fontsize(8)
fig.tight_layout()
fig.savefig(HERE / "hard_core_dam_break.png", dpi=110)
(HERE / "hard_core_dam_break.json").write_text(json.dumps(summary, indent=1))
