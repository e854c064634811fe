"""Writes the granular figures of docs/model.md (python docs/figures/make_granular_figures.py, ~5 min on 2 cores).

fig4_dam_break.png: the paper's Fig. 4 at l0 = 1 cm (fluid at two viscosities, solid at mu = 0.2 and 0.4,
snapshots at matching times); repose_pile.png: the repose heap at mu = 0.6 with its fitted flanks, for both
friction solves (the paper's implicit neighbour-mean condition, pairwise Coulomb).
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import jaxmps  # noqa: E402
from jaxmps import observables as obs  # noqa: E402
from jaxmps.plot import pile, snapshot  # noqa: E402

HERE = Path(__file__).resolve().parent
L0, T_END = 0.01, 1.2

cases = {"fluid, ν = 1e-2 m²/s": dict(material="fluid", nu=1e-2), "fluid, ν = 1e-6 m²/s": dict(material="fluid", nu=1e-6),
         "solid, μ = 0.2": dict(material="solid", mu=0.2), "solid, μ = 0.4": dict(material="solid", mu=0.4)}
frames = [1, 3, 7]  # t = 0.3, 0.6, 1.2 s (frame i at (i + 1) T_END / 8)
fig, axes = plt.subplots(len(cases), len(frames), figsize=(10, 7.2), squeeze=False)
for row, (name, options) in enumerate(cases.items()):
    scene = jaxmps.build_scene("dam-break", l0=L0, **options)
    run = jaxmps.simulate(scene, t_end=T_END, frame_dt=T_END / 8, progress=False)
    kind = np.asarray(scene.state.kind)
    final = run.frames["position"][-1]
    print(f"{name}: run-out {obs.runout_m(final, kind, L0):.3f} m, height at back wall "
          f"{obs.final_height_m(final, kind, L0):.3f} m", flush=True)
    for col, f in enumerate(frames):
        snapshot(axes[row, col], run.frames["position"][f], kind, l0=L0, limits=((-0.03, 0.63), (-0.03, 0.33)),
                 title=f"{name}, t = {run.times[f]:.2f} s")
        axes[row, col].title.set_fontsize(8)
fig.tight_layout()
fig.savefig(HERE / "fig4_dam_break.png", dpi=110)

fig, axes = plt.subplots(2, 1, figsize=(9, 5.5))
for ax, stage in zip(axes, ["implicit", "pairwise"]):
    scene = jaxmps.build_scene("repose", l0=L0, mu=0.6, friction_stage=stage)
    run = jaxmps.simulate(scene, t_end=1.5, progress=False)
    fits = pile(ax, run.frames["position"][-1], np.asarray(scene.state.kind), L0)
    ax.set_title(f"friction_stage={stage!r}, μ = 0.6, t = 1.5 s: " + ", ".join(f"{f['side']} {f['angle_deg']:.1f}°" for f in fits))
    print(stage, [round(f["angle_deg"], 2) for f in fits], flush=True)
fig.tight_layout()
fig.savefig(HERE / "repose_pile.png", dpi=110)
