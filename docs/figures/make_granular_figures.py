"""Writes the granular figures of docs/model.md (python docs/figures/make_granular_figures.py, ~5 min on 2 cores).

fig4_dam_break.png: the paper's Fig. 4 at l0 = 1 cm (fluid at two viscosities, solid at mu = 0.2 and 0.4,
snapshots at matching times); repose_pile.png: the repose heap at mu = 0.6 with its fitted flanks, for both
friction solves (the paper's implicit neighbour-mean condition, pairwise Coulomb).

    python docs/figures/make_granular_figures.py --model coulomb --l0 0.005 --only fig4

writes fig4_dam_break_coulomb_l0_5mm.png: the same figure with the solids in ``granular_model="coulomb"`` at
the paper's spacing (about 20 min on 2 cores).
"""

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import jaxmps  # noqa: E402
from jaxmps import observables as obs  # noqa: E402
from jaxmps.plot import pile, snapshot  # noqa: E402

HERE = Path(__file__).resolve().parent
T_END = 1.2


def fig4(l0, model):
    """The paper's Fig. 4: fluid at two viscosities, solid at mu = 0.2 and 0.4 (``granular_model=model``)."""
    cases = {"fluid, ν = 1e-2 m²/s": dict(material="fluid", nu=1e-2),
             "fluid, ν = 1e-6 m²/s": dict(material="fluid", nu=1e-6),
             "solid, μ = 0.2": dict(material="solid", mu=0.2, granular_model=model),
             "solid, μ = 0.4": dict(material="solid", mu=0.4, granular_model=model)}
    frames = [1, 3, 7]  # t = 0.3, 0.6, 1.2 s (frame i at (i + 1) T_END / 8)
    fig, axes = plt.subplots(len(cases), len(frames), figsize=(10, 7.2), squeeze=False)
    numbers = {}
    for row, (name, options) in enumerate(cases.items()):
        scene = jaxmps.build_scene("dam-break", l0=l0, **options)
        run = jaxmps.simulate(scene, t_end=T_END, frame_dt=T_END / 8, progress=False)
        kind = np.asarray(scene.state.kind)
        final = run.frames["position"][-1]
        numbers[name] = dict(runout_m=obs.runout_m(final, kind, l0), final_height_m=obs.final_height_m(final, kind, l0),
                             repose_angle_deg=obs.repose_angle_deg(final, kind, l0) if scene.spec.has_solid else None,
                             t_s=float(run.times[-1]))
        print(name, numbers[name], flush=True)
        for col, f in enumerate(frames):
            snapshot(axes[row, col], run.frames["position"][f], kind, l0=l0, limits=((-0.03, 0.63), (-0.03, 0.33)),
                     title=f"{name}, t = {run.times[f]:.2f} s")
            axes[row, col].title.set_fontsize(8)
    if model != "paper":
        fig.suptitle(f'solids with granular_model="{model}", l0 = {l0 * 1000:g} mm', fontsize=9)
    fig.tight_layout()
    stem = "fig4_dam_break" if (model, l0) == ("paper", 0.01) else f"fig4_dam_break_{model}_l0_{l0 * 1000:g}mm"
    fig.savefig(HERE / f"{stem}.png", dpi=110)
    (HERE / f"{stem}.json").write_text(json.dumps(dict(l0=l0, granular_model=model, cases=numbers), indent=1))


def repose_pile(l0):
    fig, axes = plt.subplots(2, 1, figsize=(9, 5.5))
    for ax, stage in zip(axes, ["implicit", "pairwise"]):
        scene = jaxmps.build_scene("repose", l0=l0, mu=0.6, friction_stage=stage, granular_model="paper")
        run = jaxmps.simulate(scene, t_end=1.5, progress=False)
        fits = pile(ax, run.frames["position"][-1], np.asarray(scene.state.kind), l0)
        ax.set_title(f"friction_stage={stage!r}, μ = 0.6, t = 1.5 s: "
                     + ", ".join(f"{f['side']} {f['angle_deg']:.1f}°" for f in fits))
        print(stage, [round(f["angle_deg"], 2) for f in fits], flush=True)
    fig.tight_layout()
    fig.savefig(HERE / "repose_pile.png", dpi=110)


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="paper", choices=sorted(jaxmps.scenes.GRANULAR_MODELS))
    ap.add_argument("--l0", type=float, default=0.01)
    ap.add_argument("--only", choices=["fig4", "repose_pile"], default=None)
    args = ap.parse_args()
    if args.only in (None, "fig4"):
        fig4(args.l0, args.model)
    if args.only in (None, "repose_pile"):
        repose_pile(args.l0)
