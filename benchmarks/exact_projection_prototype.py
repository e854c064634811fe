"""Still water with an exact projection: a prototype outside the solver, kept so its rows can be re-run.

    python benchmarks/exact_projection_prototype.py [--t-end 8] [--tau-scale 1.5] [--shifting 0.01]
        [--core 0.97] [--dt-scales 1,1.00001,0.99999] [--name exact_projection_prototype]

Question it answers (``docs/model.md``, *What sets the spurious speed*): does the pressure step feed
still water's noise? The solver's Poisson equation uses the MPS Laplacian, which is not the divergence
of the gradient that moves the particles, so its projection is approximate and can add kinetic energy.
Here the gradient is the momentum-conserving sum form and the divergence its negative adjoint (2D,
Koshizuka & Oka's weight ``w = re/r - 1``)::

    G p_i = (d/n0) Σ_j (p_i + p_j) r_ij w_ij / |r_ij|²        D u_i = (d/n0) Σ_j (u_j - u_i)·r_ij w_ij / |r_ij|²

and the pressure solves ``(G̃ᵀ G̃ + α ρ/dt²) p = (ρ/dt)(s - D u*)`` on the wall and interior fluid rows
(``G̃``: ``G`` on the fluid rows, ``s = dt/τ² (n - n0)/n0`` the mixed source's density target, the flagged
free surface at ``p = 0``). After ``u = u* - (dt/ρ) G̃ p``, ``D u = s`` to CG's tolerance (1e-4, Jacobi),
so with ``s = 0`` the pressure step only takes kinetic energy out. No neighbourhood minimum, corrective
matrix or ghost pressures. Optional: shifting of the interior fluid rows (the solver's formula, not made
tangential at the surface) and the fluid hard core (the solver's: stop approaching, open by half the
overlap). Viscosity is water's, explicit, on the MPS Laplacian. float32; a ``[N, 64]`` list within 3.8 l0,
rebuilt on the host every 50 steps; about 40-70 s per simulated second on 2 cores.

The column is the test suite's (0.2 × 0.2 m, l0 = 1 cm, 400 fluid particles, the ``hydrostatic`` scene's
lattice start). Reported: the fastest fluid particle of each whole second (over every step, not only
frames: at least as strict as the solver's benchmarks), the RMS speed at the end of each second, and the
mean pressure of the bottom fluid row over ρ g (H - y) at the end (H = 0.2 m, the lattice's top).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

L0, HEIGHT, WIDTH = 0.01, 0.2, 0.2
LIST_RADIUS, LIST_WIDTH = 3.8 * L0, 64


def neighbour_list(x: np.ndarray) -> np.ndarray:
    """``[N, 64]`` indices of the particles within 3.8 l0 (all pairs, on the host), padded with ``N``."""
    n = x.shape[0]
    dist = np.linalg.norm(x[None] - x[:, None], axis=-1)
    np.fill_diagonal(dist, np.inf)
    near = dist < LIST_RADIUS
    if near.sum(1).max() > LIST_WIDTH:
        raise RuntimeError(f"{int(near.sum(1).max())} neighbours within 3.8 l0: more than the list's {LIST_WIDTH}")
    idx = np.full((n, LIST_WIDTH), n, dtype=np.int32)
    for i in range(n):
        j = np.nonzero(near[i])[0]
        idx[i, :len(j)] = j
    return idx


def make_chunk(scene, dt: float, tau: float, shifting: float, core: float, steps: int):
    """A jitted ``chunk(carry, idx) -> (carry, (max speed, RMS speed) per step)`` of ``steps`` steps."""
    import jax
    import jax.numpy as jnp

    import jaxmps

    spec = scene.spec
    d = 2
    kind = np.asarray(scene.state.kind)
    fluid = jnp.asarray(kind == jaxmps.FLUID)
    rows = fluid | jnp.asarray(kind == jaxmps.WALL)
    n = kind.shape[0]
    rho = float(scene.params.rho)
    gravity = jnp.asarray(scene.params.gravity, jnp.float32)
    nu = float(scene.params.nu)
    re_n, re_g, re_l = spec.re_density * L0, spec.re_gradient * L0, spec.re_laplacian * L0
    n0, n0_g, n0_l, lam = spec.n0_density, spec.n0_gradient, spec.n0_laplacian, spec.lambda_laplacian
    diag_shift = spec.compressibility * rho / dt ** 2

    def weight(r, re):
        return jnp.where((r < re) & (r > 0), re / jnp.maximum(r, 1e-12) - 1.0, 0.0)

    def on_list(v, idx):
        """``v_j`` of every listed neighbour, 0 for the padding."""
        return jnp.concatenate([v, jnp.zeros((1,) + v.shape[1:], v.dtype)], 0)[idx]

    def geometry(x, idx):
        rij = jnp.concatenate([x, jnp.full((1, d), 1e3, x.dtype)], 0)[idx] - x[:, None, :]  # x_j - x_i
        return rij, jnp.sqrt(jnp.sum(rij ** 2, -1))

    def step(carry, idx):
        x, u, p_warm = carry
        rij, r = geometry(x, idx)
        n_start = jnp.sum(weight(r, re_n), 1)
        lap_u = (2 * d / (lam * n0_l)) * jnp.einsum("ij,ijk->ik", weight(r, re_l), on_list(u, idx) - u[:, None, :])
        u_star = jnp.where(fluid[:, None], u + dt * (nu * lap_u + gravity), 0.0)
        x_star = jnp.where(fluid[:, None], x + dt * u_star, x)
        rij, r = geometry(x_star, idx)
        n_star = jnp.sum(weight(r, re_n), 1)
        count = jnp.sum((r < re_n) & (r > 0), 1)
        surface = (n_star < spec.surface_beta * n0) & (count < spec.surface_count_ratio * spec.count0_density)
        unknown = rows & ~surface
        e = rij * (weight(r, re_g) / jnp.maximum(r, 1e-12) ** 2)[..., None] * (d / n0_g)
        e_sum = jnp.sum(e, 1)

        def gradient(p):  # on the fluid rows
            return jnp.where(fluid[:, None], p[:, None] * e_sum + jnp.einsum("ijk,ij->ik", e, on_list(p, idx)), 0.0)

        def divergence(v):
            return jnp.einsum("ijk,ijk->i", e, on_list(v, idx)) - jnp.sum(v * e_sum, 1)

        def operator(p):
            p = jnp.where(unknown, p, 0.0)
            return jnp.where(unknown, -divergence(gradient(p)) + diag_shift * p, 0.0)

        target = dt / tau ** 2 * (n_start - n0) / n0
        rhs = jnp.where(unknown, (rho / dt) * (target - divergence(u_star)), 0.0)
        fluid_e2 = jnp.where(fluid[:, None], jnp.sum(e ** 2, -1), 0.0)
        jacobi = (jax.ops.segment_sum(fluid_e2.ravel(), idx.ravel(), num_segments=n + 1)[:n]
                  + jnp.where(fluid, jnp.sum(e_sum ** 2, 1), 0.0) + diag_shift)
        p, _ = jax.scipy.sparse.linalg.cg(operator, rhs, x0=jnp.where(unknown, p_warm, 0.0), tol=1e-4, maxiter=300,
                                          M=lambda v: jnp.where(unknown, v / jacobi, 0.0))
        p = jnp.where(unknown, p, 0.0)
        du = -(dt / rho) * gradient(p)
        u_new, x_new = u_star + du, x_star + dt * du
        if shifting > 0:
            rij, r = geometry(x_new, idx)
            shift = -shifting * L0 ** 2 * (d / n0) * jnp.einsum(
                "ij,ijk->ik", weight(r, re_n) / jnp.maximum(r, 1e-12) ** 2, rij)
            x_new = x_new + jnp.where((fluid & ~surface)[:, None], jnp.clip(shift, -0.1 * L0, 0.1 * L0), 0.0)
        if core > 0:
            rij, r = geometry(x_new, idx)
            fluid_j = on_list(fluid.astype(jnp.float32), idx) > 0
            close = (r < core * L0) & (r > 0) & (fluid[:, None] | fluid_j)
            normal = rij / jnp.maximum(r, 1e-12)[..., None]
            approach = jnp.sum((on_list(u_new, idx) - u_new[:, None, :]) * normal, -1)
            share = jnp.where(fluid[:, None] & fluid_j, 0.5, 1.0)
            impulse = jnp.where(close & (approach < 0), approach, 0.0) * share
            u_new = u_new + jnp.where(fluid[:, None], jnp.einsum("ij,ijk->ik", impulse, normal), 0.0)
            opening = jnp.where(close, core * L0 - r, 0.0) * 0.5 * share
            x_new = x_new - jnp.where(fluid[:, None], jnp.einsum("ij,ijk->ik", opening, normal), 0.0)
        u_new = jnp.where(fluid[:, None], u_new, 0.0)
        speed = jnp.linalg.norm(u_new, axis=1)
        return (x_new, u_new, p), (jnp.max(speed), jnp.sqrt(jnp.sum(speed ** 2) / jnp.sum(fluid)))

    return jax.jit(lambda carry, idx: jax.lax.scan(lambda c, _: step(c, idx), carry, None, length=steps))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--t-end", type=float, default=8.0)
    ap.add_argument("--tau-scale", type=float, default=1.5,
                    help="τ over the solver's fluid default 0.32 sqrt(l0/g) (10.2 ms here)")
    ap.add_argument("--shifting", type=float, default=0.01)
    ap.add_argument("--core", type=float, default=0.97, help="fluid hard core over l0 (0: none)")
    ap.add_argument("--dt-scales", default="1,1.00001,0.99999",
                    help="dt over the scene's, one run each (1 ± 1e-5: runs that differ by round-off)")
    ap.add_argument("--name", default="exact_projection_prototype")
    args = ap.parse_args()
    import jax.numpy as jnp

    import jaxmps

    scene = jaxmps.build_scene("hydrostatic", l0=L0, width=WIDTH, height=HEIGHT)
    tau = 0.32 * np.sqrt(L0 / 9.81) * args.tau_scale
    fluid = np.asarray(scene.state.kind) == jaxmps.FLUID
    sqrt_gh = np.sqrt(9.81 * HEIGHT)
    runs = []
    for dt_scale in [float(v) for v in args.dt_scales.split(",")]:
        dt = float(scene.params.dt) * dt_scale
        steps = int(round(0.05 / dt))
        chunk = make_chunk(scene, dt, tau, args.shifting, args.core, steps)
        x0 = jnp.asarray(scene.state.position, jnp.float32)
        carry = (x0, jnp.zeros_like(x0), jnp.zeros(x0.shape[0], jnp.float32))
        t0 = time.perf_counter()
        times, maxima, rms, status = [], [], [], "ok"
        for c in range(int(round(args.t_end / (steps * dt)))):
            carry, (step_max, step_rms) = chunk(carry, jnp.asarray(neighbour_list(np.asarray(carry[0]))))
            step_max = np.asarray(step_max)
            times.append((c + 1) * steps * dt)
            maxima.append(float(step_max.max()) / sqrt_gh)
            rms.append(float(np.asarray(step_rms)[-1]) / sqrt_gh)
            if not np.isfinite(step_max).all() or maxima[-1] > 2:
                status = f"stopped at t = {times[-1]:.2f} s: max speed {maxima[-1]:.3g} sqrt(gH)"
                break
        times, maxima, rms = map(np.asarray, (times, maxima, rms))
        x, _, p = (np.asarray(a) for a in carry)
        bottom = fluid & (x[:, 1] < 1.5 * L0)
        seconds = range(int(times[-1] + 1e-9))
        runs.append(dict(dt_scale=dt_scale, status=status, wall_s=time.perf_counter() - t0,
                         bottom_ratio=float(np.mean(p[bottom] / (1000.0 * 9.81 * (HEIGHT - x[bottom, 1])))),
                         per_second_max=[float(maxima[(times > k) & (times <= k + 1 + 1e-9)].max()) for k in seconds],
                         rms_end_of_second=[float(rms[(times > k) & (times <= k + 1 + 1e-9)][-1]) for k in seconds]))
        print(f"[exact projection] dt x {dt_scale}: {status}, per second "
              + " ".join(f"{100 * v:.2f}" for v in runs[-1]["per_second_max"]) + " %", flush=True)
    n_seconds = min(len(r["per_second_max"]) for r in runs)
    rows = [[f"{k}-{k + 1}"] + [f"{100 * r['per_second_max'][k]:.2f} ({100 * r['rms_end_of_second'][k]:.2f})"
                                for r in runs] for k in range(n_seconds)]
    notes = (f"Exact projection (prototype), still water 0.2 x 0.2 m at l0 = 1 cm; tau = {1e3 * tau:.1f} ms "
             f"(x {args.tau_scale}), shifting {args.shifting}, fluid hard core {args.core}. Per run: "
             + "; ".join(f"dt x {r['dt_scale']}: {r['status']}, bottom fluid row p / rho g (H - y) at the end "
                         f"{r['bottom_ratio']:.3f}, {r['wall_s']:.0f} s wall" for r in runs)
             + ". Fastest particle of each second over every step (RMS at its end), in % of sqrt(gH); target below "
               "1 %. `python benchmarks/exact_projection_prototype.py`.")
    common.write(args.name, dict(t_end=args.t_end, tau_s=tau, tau_scale=args.tau_scale, shifting=args.shifting,
                                 core=args.core, runs=runs),
                 ["second (s)"] + [f"dt x {r['dt_scale']}: max (RMS) %" for r in runs], rows, notes)

if __name__ == "__main__":
    main()
