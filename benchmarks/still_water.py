"""Still water at the paper's resolution: bottom pressure, its oscillation, spurious speed.

    python benchmarks/still_water.py [--l0 0.005] [--t-end 10] [--width 0.3] [--height 0.3]
        [--set NAME=VALUE ...] [--name still_water]

Writes results/NAME.json and .md (default still_water). Figures are over t >= --settle seconds.
Targets: mean bottom pressure within 2 % of rho g (H - y), its standard deviation
over time below 2 %, max spurious speed below 1 % of sqrt(g H), no particle
through a wall.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402


def surface_flags_of(spec):
    """``flags(positions, kind) -> [frames, n] bool``: the particles the step's free-surface test marks in
    each frame of ``positions`` (``[frames, n, dim]``; ``kind`` is ``[n]``).

    The step's own test, on the step's own building blocks: under ``free_surface="virtual"`` a moving
    particle is a surface row when its Laplacian-radius number density over every neighbour falls below
    ``surface_beta n0`` (it then gets virtual zero-pressure neighbours and the surface's shifting); under
    ``"dirichlet"`` the flag of :func:`jaxmps.pressure.free_surface` (``n* < β n0`` and too few neighbours).
    With ``hide_dry_walls`` the dry walls are hidden first, as in the step. The step tests the predicted
    positions of a step; this tests a frame's, the end of a step.
    """
    import jax
    import jax.numpy as jnp

    from jaxmps import FLUID, SOLID
    from jaxmps.neighbors import make_neighbor_search, pair_geometry
    from jaxmps.operators import neighbor_count, number_density, pair_weights
    from jaxmps.physics.dry_walls import hide_dry_walls
    from jaxmps.pressure import free_surface
    from jaxmps.state import DUMMY, WALL

    search = make_neighbor_search(spec)
    far = 2.0 * spec.cutoff + spec.l0

    @jax.jit
    def flags(position, kind, nbrs):
        nbrs = search.update(position, nbrs)
        rows = position.shape[0] - spec.n_dummy
        geometry = pair_geometry(position, nbrs.idx, far, rows)
        if spec.hide_dry_walls and spec.has_fluid:
            geometry = hide_dry_walls(geometry, position, (kind == WALL) | (kind == DUMMY), kind == FLUID,
                                      kind[:rows] == FLUID, spec.l0, far)
        if spec.free_surface == "virtual":
            n_lap = number_density(pair_weights(geometry, spec.re_laplacian * spec.l0))
            surface = (kind[:rows] <= SOLID) & (n_lap < spec.surface_beta * spec.n0_laplacian)
        else:
            w = pair_weights(geometry, spec.re_density * spec.l0)
            surface = free_surface(number_density(w), neighbor_count(w), spec) & (kind[:rows] != DUMMY)
        return jnp.concatenate([surface, jnp.zeros(spec.n_dummy, bool)]), nbrs

    def run(positions, kind):
        nbrs = search.allocate(positions[0])
        out = []
        for position in positions:
            surface, nbrs = flags(jnp.asarray(position), jnp.asarray(kind), nbrs)
            out.append(np.asarray(surface))
        return np.stack(out)

    return run


def interior_flagged_as_surface(scene, positions, kind) -> tuple[float, float]:
    """Fraction of interior fluid particle-frames the free-surface test marks, and the mean surface count.

    Interior: fluid particles more than the Laplacian radius below the frame's highest fluid particle, so
    the surface cannot truncate their neighbourhood (their walls and dummies complete it at the sides).
    ``positions`` is ``[frames, n, dim]``.
    """
    import jaxmps

    fluid = kind == jaxmps.FLUID
    surface = surface_flags_of(scene.spec)(positions, kind)  # [frames, n]
    top = positions[:, fluid, 1].max(axis=1)  # [frames]
    interior = fluid[None, :] & (positions[..., 1] < top[:, None] - scene.spec.re_laplacian * scene.spec.l0)
    fraction = float((surface & interior).sum() / max(int(interior.sum()), 1))
    return fraction, float((surface & fluid[None, :]).sum(axis=1).mean())


def measure(scene, t_end: float, settle: float, progress: bool = True) -> dict:
    """Runs still water ``scene`` and returns its bottom-pressure, spurious-speed and penetration figures."""
    import jaxmps
    from jaxmps import observables as obs

    kind = np.asarray(scene.state.kind)
    width, H, l0 = scene.info["tank_size"][0], scene.info["water_depth"], scene.info["l0"]
    result, error = common.simulate_to_failure(scene, t_end, frame_dt=0.05, progress=progress)
    settled = result.times >= settle
    g, rho = 9.81, float(scene.params.rho)
    ratio = obs.bottom_pressure(result.frames["position"][settled], result.frames["pressure"][settled], kind,
                                l0, H, rho, g)
    # MPS holds p = 0 at the centres of the surface particles, half a spacing below the water's top:
    # the discrete model's own hydrostatic column is rho g (H - l0/2 - y), first order in l0 off the
    # continuum's (at the bottom row (H - l0) / (H - l0/2): 0.974 at l0 = 1 cm, H = 0.2 m).
    ratio_discrete = obs.bottom_pressure(result.frames["position"][settled], result.frames["pressure"][settled],
                                         kind, l0, H - 0.5 * l0, rho, g)
    fluid = kind == jaxmps.FLUID
    speed = np.linalg.norm(result.frames["velocity"][settled][:, fluid], axis=-1)
    pos = result.frames["position"][settled][:, fluid]
    penetrations = int(np.sum((pos[..., 0] < 0) | (pos[..., 0] > width) | (pos[..., 1] < 0)))
    ref_speed = math.sqrt(g * H)
    misflagged, surface_mean = interior_flagged_as_surface(scene, result.frames["position"][settled], kind)
    return dict(l0=l0, width=width, height=H, t_end=t_end, settle=settle,
                simulated_s=float(result.times[-1]) if len(result.times) else 0.0,
                particles=int(len(kind)), fluid=int(fluid.sum()), dt=float(scene.params.dt),
                bottom_pressure_mean=float(ratio.mean()), bottom_pressure_std=float(ratio.std()),
                bottom_pressure_mean_vs_discrete_surface=float(ratio_discrete.mean()),
                spurious_speed_max=float(speed.max()), spurious_speed_rms=float(np.sqrt((speed**2).mean())),
                spurious_speed_max_over_sqrt_gH=float(speed.max() / ref_speed), wall_penetrations=penetrations,
                interior_flagged_as_surface=misflagged, surface_particles_mean=surface_mean,
                all_finite=bool(np.isfinite(result.frames["position"]).all() and np.isfinite(result.frames["pressure"]).all()),
                wall_s=result.wall_time, cg_iterations_mean=float(np.mean(result.diagnostics["cg_iterations_mean"])),
                error=error)


def rows_of(data: dict) -> list[list]:
    penetrations = data["wall_penetrations"]
    return [["mean bottom pressure / rho g (H-y)", data["bottom_pressure_mean"], "within 0.98-1.02",
             abs(data["bottom_pressure_mean"] - 1) < 0.02],
            ["mean bottom pressure / rho g (H-l0/2-y), p = 0 at the surface particles' centres",
             data["bottom_pressure_mean_vs_discrete_surface"], "(figure)", ""],
            ["std over time / rho g (H-y)", data["bottom_pressure_std"], "< 0.02", data["bottom_pressure_std"] < 0.02],
            ["max spurious speed / sqrt(gH)", data["spurious_speed_max_over_sqrt_gH"], "< 0.01",
             data["spurious_speed_max_over_sqrt_gH"] < 0.01],
            ["RMS spurious speed (m/s)", data["spurious_speed_rms"], "", ""],
            ["wall penetrations (particle-frames)", penetrations, "0", penetrations == 0],
            ["interior fluid particles flagged as surface (fraction of particle-frames; interior: more than "
             "the Laplacian radius below the top)", data.get("interior_flagged_as_surface", float("nan")), "(figure)", ""],
            ["fluid particles flagged as surface, mean per frame", data.get("surface_particles_mean", float("nan")),
             "(figure)", ""]]


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--l0", type=float, default=0.005)
    ap.add_argument("--t-end", type=float, default=10.0)
    ap.add_argument("--width", type=float, default=0.3)
    ap.add_argument("--height", type=float, default=0.3)
    ap.add_argument("--settle", type=float, default=1.0)
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE")
    ap.add_argument("--name", default="still_water", help="results file name (a variant's own, with --set)")
    args = ap.parse_args()
    import jaxmps
    from jaxmps.cli import parse_sets

    options = parse_sets("hydrostatic", args.set)
    scene = jaxmps.build_scene("hydrostatic", l0=args.l0, width=args.width, height=args.height, **options)
    data = dict(measure(scene, args.t_end, args.settle), options=options)
    notes = (f"{data['fluid']} fluid particles, {args.width} x {args.height} m at l0 = {args.l0} m, dt = {data['dt']:.3g} s, "
             f"{args.t_end} s simulated, statistics over t >= {args.settle} s. "
             + (f"Run error: {data['error']}" if data["error"] else ""))
    common.write(args.name, data, ["figure", "value", "target", "passed"], rows_of(data), notes)


if __name__ == "__main__":
    main()
