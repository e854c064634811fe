"""Writes docs/figures/friction_stages.png (python docs/figures/make_friction_stage_figure.py, ~4 min on 2 cores).

The paper's solid dam break (column 0.15 m x 0.30 m against the back wall, mu = 0.4, l0 = 1 cm) with each
friction solve: the paper's neighbour-mean static condition (implicit, the default), pairwise Coulomb
friction at contacts, and the viscoplastic Coulomb stress; snapshots coloured by speed, with the height at
the back wall, the run-out and the flank angle of the final frame.
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import jaxmps  # noqa: E402
from jaxmps import observables as obs  # noqa: E402
from jaxmps.plot import snapshot  # noqa: E402

HERE = Path(__file__).resolve().parent
L0, MU, T_END = 0.01, 0.4, 1.5
STAGES = ["implicit", "pairwise", "viscoplastic"]
TIMES = [0.3, 0.6, T_END]

fig, axes = plt.subplots(len(STAGES), len(TIMES), figsize=(10, 6.0), squeeze=False)
for row, stage in enumerate(STAGES):
    scene = jaxmps.build_scene("dam-break", l0=L0, material="solid", mu=MU, friction_stage=stage, granular_model="paper")
    run = jaxmps.simulate(scene, t_end=T_END, frame_dt=0.1, progress=False)
    kind = np.asarray(scene.state.kind)
    final = np.asarray(run.frames["position"][-1])
    summary = (f"height at wall {obs.final_height_m(final, kind, L0):.3f} m, run-out {obs.runout_m(final, kind, L0):.3f} m, "
               f"angle {obs.repose_angle_deg(final, kind, L0):.1f}°")
    print(f"{stage}: {summary}, wall time {run.wall_time:.0f} s", flush=True)
    for col, t in enumerate(TIMES):
        f = int(np.argmin(np.abs(np.asarray(run.times) - t)))
        snapshot(axes[row, col], run.frames["position"][f], kind, values=run.frames["velocity"][f], color_by="speed",
                 l0=L0, vmin=0.0, vmax=1.5, limits=((-0.03, 0.63), (-0.03, 0.33)), colorbar=col == len(TIMES) - 1,
                 title=f"{stage}, t = {run.times[f]:.2f} s" + (f"\n{summary}" if col == len(TIMES) - 1 else ""))
        axes[row, col].title.set_fontsize(7)
fig.suptitle(f"solid dam break, μ = {MU}, l0 = {L0} m: the three friction solves", fontsize=9)
fig.tight_layout()
fig.savefig(HERE / "friction_stages.png", dpi=110)
