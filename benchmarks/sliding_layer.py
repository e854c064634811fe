"""A granular layer sliding over a floor: does each friction solve decelerate it at the Coulomb rate?

    python benchmarks/sliding_layer.py      # l0 = 1 cm, 0.1 s per solve, about 2 min on 2 cores

A layer of ``R`` rows and length 0.4 m starts sliding at U = 0.5 m/s over a no-slip floor. Under Coulomb
friction with the paper's stacking normal force the basal shear stress is ``μ σ_base``,
``σ_base = C_w (W + m g) / l0`` with ``W = 2 C_x (R - 1) m g`` (the binned strip counts ``2 C_x``
columns), so the layer decelerates at ``a = μ C_w g (2 C_x (R - 1) + 1) / R`` while its bottom row slides.
The fitted deceleration of the layer's mean velocity (frames after 15 ms, while the bottom row in the
middle third still moves faster than U/10) is compared with it for each friction solve.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

import jaxmps

from common import write


def run(stage, rows, mu, speed, l0, length=0.4):
    import jax.numpy as jnp

    scene = jaxmps.build_scene("granular-collapse", l0=l0, width=length, height=rows * l0, floor_length=3 * length,
                               mu=mu, friction_stage=stage, granular_model="paper")
    solid = np.asarray(scene.state.kind) == jaxmps.SOLID
    velocity = np.asarray(scene.state.velocity).copy()
    velocity[solid, 0] = speed
    scene = dataclasses.replace(scene, state=scene.state.replace(velocity=jnp.asarray(velocity)))
    r = jaxmps.simulate(scene, t_end=0.1, frame_dt=0.01, progress=False)
    t = np.asarray(r.times)
    u = np.asarray(r.frames["velocity"])[:, solid, 0]
    start = np.asarray(scene.state.position)[solid]
    bottom_mid = (start[:, 1] < l0) & (start[:, 0] > length / 4) & (start[:, 0] < 3 * length / 4)
    fit = (t > 0.015) & (u[:, bottom_mid].mean(axis=1) > 0.1 * speed)
    decel = float(-np.polyfit(t[fit], u[fit].mean(axis=1), 1)[0])
    coulomb = mu * float(scene.params.c_w) * 9.81 * (2 * float(scene.params.c_x) * (rows - 1) + 1) / rows
    return dict(stage=stage, rows=rows, mu=mu, deceleration=decel, coulomb=coulomb, ratio=decel / coulomb,
                mean_velocity=u.mean(axis=1).tolist(), times=t.tolist(), fitted_frames=int(fit.sum()),
                wall_s=r.wall_time)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=6)
    ap.add_argument("--mu", type=float, default=0.4)
    ap.add_argument("--l0", type=float, default=0.01)
    args = ap.parse_args()
    results = []
    for stage in ["implicit", "pairwise", "viscoplastic"]:
        results.append(run(stage, args.rows, args.mu, 0.5, args.l0))
        print({k: v for k, v in results[-1].items() if k not in ("mean_velocity", "times")}, flush=True)
    write("sliding_layer", dict(rows=args.rows, mu=args.mu, l0=args.l0, results=results),
          ["friction solve", "deceleration (m/s²)", "Coulomb (m/s²)", "ratio"],
          [[r["stage"], r["deceleration"], r["coulomb"], r["ratio"]] for r in results],
          notes=f"Layer of {args.rows} rows x 0.4 m at l0 = {args.l0} m sliding at 0.5 m/s, μ = {args.mu}, stacking "
                f"normal force (C_w = 0.65, C_x = 1, own weight counted).")


if __name__ == "__main__":
    main()
