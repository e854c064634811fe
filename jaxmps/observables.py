"""Observables: numbers a run is judged by, computed from frames on the host.

Dam-break conventions (Koshizuka & Oka 1996; Martin & Moyce 1952):
``Z = x_front / L`` with ``x_front`` measured from the wall behind the column
(the tank's inner face at x = 0) to the outer edge of the leading particle
(its centre plus l0/2), and ``T = t sqrt(2 g / L)``; the residual column height
is ``H = h / (2 L)`` against ``τ = t sqrt(g / L)`` (``2L`` is the initial height).
"""

from __future__ import annotations

import csv
import importlib.resources
import math

import numpy as np

from .state import FLUID, SOLID


def moving_mask(kind) -> np.ndarray:
    kind = np.asarray(kind)
    return (kind == FLUID) | (kind == SOLID)


def surge_front(position, kind, l0: float, x_max: float = np.inf) -> np.ndarray:
    """Front position (m) per frame: max x of moving particles on or above the floor, plus l0/2.

    Args:
        position: ``[F, n, dim]`` or ``[n, dim]``.
        kind: ``[n]``.
        l0: spacing (m).
        x_max: ignore particles beyond this x (e.g. the far wall: splashes that left the tank).

    Returns:
        ``[F]`` (or scalar) front x (m). Particles that fell below the floor (escaped
        over a wall) are not counted.
    """
    pos = np.asarray(position)
    single = pos.ndim == 2
    pos = pos[None] if single else pos
    m = moving_mask(kind)
    inside = (pos[..., -1] > -0.5 * l0) & (pos[..., 0] <= x_max)
    x = np.where(m[None] & inside, pos[..., 0], -np.inf)
    front = x.max(axis=1) + 0.5 * l0
    return front[0] if single else front


def column_height(position, kind, l0: float, band: float | None = None) -> np.ndarray:
    """Height (m) of the moving particles against the back wall (within ``band`` of x = 0, default 2 l0)."""
    pos = np.asarray(position)
    single = pos.ndim == 2
    pos = pos[None] if single else pos
    band = 2 * l0 if band is None else band
    m = moving_mask(kind)[None] & (pos[..., 0] < band)
    y = np.where(m, pos[..., -1], -np.inf)
    h = np.maximum(y.max(axis=1) + 0.5 * l0, 0.0)
    return h[0] if single else h


def dimensionless_front(times, front, column_width: float, g: float = 9.81):
    """``(T, Z)`` with ``T = t sqrt(2 g / L)``, ``Z = x / L``."""
    return np.asarray(times) * math.sqrt(2 * g / column_width), np.asarray(front) / column_width


def load_reference(name: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Reference curves shipped with the package: ``"koshizuka_oka"`` or ``"martin_moyce"``.

    Returns:
        ``{kind: (x, y)}``: for Koshizuka & Oka ``experiment`` and ``mps`` (T, Z); for
        Martin & Moyce ``front`` (T, Z) and ``height`` (τ, H).
    """
    files = {"koshizuka_oka": "koshizuka_oka_1996_n2_2.csv", "martin_moyce": "martin_moyce_1952_n2_2.csv"}
    if name not in files:
        raise ValueError(f"unknown reference {name!r}; choose one of {sorted(files)}")
    text = importlib.resources.files("jaxmps.data").joinpath(files[name]).read_text()
    rows = [r for r in csv.reader(line for line in text.splitlines() if line and not line.startswith("#"))]
    out: dict[str, list] = {}
    for kind, a, b in rows[1:]:
        out.setdefault(kind, []).append((float(a), float(b)))
    return {k: (np.array([p[0] for p in v]), np.array([p[1] for p in v])) for k, v in out.items()}


def curve_error(T, Z, T_ref, Z_ref, t_range=(0.4, 2.9)):
    """Differences of a simulated curve from a reference over ``t_range``.

    The simulated curve is interpolated linearly at the reference abscissae inside
    ``t_range`` (and inside the simulated range).

    Returns:
        dict with ``mean_abs`` (mean |ΔZ|), ``rms_relative`` (RMS of ΔZ / Z_ref),
        ``mean_relative`` (mean ΔZ / Z_ref, signed) and ``n_points``.
    """
    T, Z = np.asarray(T), np.asarray(Z)
    sel = (T_ref >= t_range[0]) & (T_ref <= t_range[1]) & (T_ref <= T.max()) & (T_ref >= T.min())
    if not sel.any():
        return dict(mean_abs=float("nan"), rms_relative=float("nan"), mean_relative=float("nan"), n_points=0)
    z_sim = np.interp(T_ref[sel], T, Z)
    diff = z_sim - Z_ref[sel]
    rel = diff / Z_ref[sel]
    return dict(mean_abs=float(np.mean(np.abs(diff))), rms_relative=float(np.sqrt(np.mean(rel**2))),
                mean_relative=float(np.mean(rel)), n_points=int(sel.sum()))


def dam_break_report(times, position, kind, l0: float, column_width: float, g: float = 9.81,
                     tank_width: float = np.inf) -> dict:
    """Front curve and its errors against Koshizuka & Oka (MPS and experiment) and Martin & Moyce."""
    front = surge_front(position, kind, l0, x_max=tank_width + 0.5 * l0)
    T, Z = dimensionless_front(times, front, column_width, g)
    ko = load_reference("koshizuka_oka")
    mm = load_reference("martin_moyce")
    report = dict(T=T.tolist(), Z=Z.tolist())
    report["vs_koshizuka_oka_mps"] = curve_error(T, Z, *ko["mps"])
    report["vs_koshizuka_oka_experiment"] = curve_error(T, Z, *ko["experiment"], t_range=(0.4, 3.0))
    report["vs_martin_moyce"] = curve_error(T, Z, *mm["front"], t_range=(0.4, 3.0))
    return report


def bottom_pressure(position, pressure, kind, l0: float, water_depth: float, rho: float, g: float = 9.81):
    """Mean pressure of the lowest fluid row over its hydrostatic value ``ρ g (H - y)``.

    Args:
        position: ``[F, n, dim]``; pressure: ``[F, n]``; kind: ``[n]``.
        water_depth: the still-water depth H (m).

    Returns:
        ``[F]`` ratio of measured to hydrostatic pressure.
    """
    pos, p = np.asarray(position), np.asarray(pressure)
    m = moving_mask(kind)[None] & (pos[..., -1] < l0) & (pos[..., -1] > -0.5 * l0)  # not what fell out
    y = np.where(m, pos[..., -1], 0).sum(1) / np.maximum(m.sum(1), 1)
    mean_p = np.where(m, p, 0).sum(1) / np.maximum(m.sum(1), 1)
    return mean_p / (rho * abs(g) * (water_depth - y))


def kinetic_energy(velocity, kind, mass: float) -> np.ndarray:
    """``Σ ½ m |u|²`` over moving particles, per frame → ``[F]`` (J, per unit depth in 2D)."""
    v = np.asarray(velocity)
    m = moving_mask(kind)
    return 0.5 * mass * np.sum(np.where(m[None, :, None], v, 0) ** 2, axis=(1, 2))


# --- Granular piles -----------------------------------------------------------------------------------------
#
# Angle of repose from the settled free surface. The top surface is the highest moving particle per
# column bin (width ``bin_width``, default l0); its slope is fitted by least squares over the band of
# each flank that leaves out the crest and the toe (heights between ``band[0]`` and ``band[1]`` of the
# pile's height), on both flanks where a heap has two. The differentiable version replaces the max per
# bin by a soft-max of heights (temperature ``tau`` in m) and the hard band by smooth weights, so it is a
# smooth function of the positions (and so of μ, C_w, C_x through a rollout).


def _surface_profile(x, y, lo, hi, bin_width):
    edges = np.arange(lo, hi + bin_width, bin_width)
    idx = np.digitize(x, edges) - 1
    top = np.full(len(edges) - 1, -np.inf)
    np.maximum.at(top, idx[(idx >= 0) & (idx < len(top))], y[(idx >= 0) & (idx < len(top))])
    centres = 0.5 * (edges[:-1] + edges[1:])
    keep = np.isfinite(top)
    return centres[keep], top[keep]


def repose_fit(position, kind, l0: float, band=(0.2, 0.8), bin_width=None, flank="both") -> list[dict]:
    """Straight-line fits of a settled pile's flanks (the robust repose angle's fits).

    The top surface is the highest particle top per column bin; on each side of the crest the
    bins whose height lies within ``band`` (fractions of the crest height above the floor) are
    fitted by least squares, leaving out crest and toe.

    Args:
        position: ``[n, dim]`` final positions (2D).
        kind: ``[n]``.
        l0: spacing (m).
        band: fraction of the pile height the fit uses on each flank.
        bin_width: column-bin width (m), default l0.
        flank: ``"both"``, ``"left"`` or ``"right"``.

    Returns:
        one dict per flank with at least 3 surface points in the band: ``side``, ``angle_deg``,
        ``slope``, ``intercept`` (height = slope·x + intercept, m), ``x_range`` of the fitted bins and
        ``wrong_tilt`` (the fit falls towards the crest: its angle is 0, not ``atan|slope|``).
    """
    pos = np.asarray(position, float)
    m = moving_mask(kind) & (pos[:, -1] > -0.5 * l0)
    x, y = pos[m, 0], pos[m, -1] + 0.5 * l0  # top of the particle
    bw = l0 if bin_width is None else bin_width
    xc, top = _surface_profile(x, y, x.min() - 0.5 * bw, x.max() + bw, bw)
    crest = int(np.argmax(top))
    h = top[crest]
    fits = []
    for side, sel in (("left", np.arange(len(xc)) <= crest), ("right", np.arange(len(xc)) >= crest)):
        if flank not in ("both", side):
            continue
        inband = sel & (top >= band[0] * h) & (top <= band[1] * h)
        if inband.sum() >= 3:
            slope, intercept = np.polyfit(xc[inband], top[inband], 1)
            # A flank rises towards the crest; a fit that tilts the other way (a saw-tooth or concave
            # top) is no slope at all and counts as 0 degrees, not as |slope|.
            rise = slope if side == "left" else -slope
            fits.append(dict(side=side, angle_deg=math.degrees(math.atan(max(rise, 0.0))), slope=float(slope),
                             wrong_tilt=bool(rise < 0),
                             intercept=float(intercept),
                             x_range=(float(xc[inband].min()), float(xc[inband].max()))))
    return fits


def repose_angle_deg(position, kind, l0: float, band=(0.2, 0.8), bin_width=None, flank="both") -> float:
    """Angle of repose (degrees) of a settled pile, robust host version.

    Args: as :func:`repose_fit`.

    Returns:
        the mean angle of the fitted flanks (NaN if no flank has 3 surface points in the band).
    """
    fits = repose_fit(position, kind, l0, band, bin_width, flank)
    return float(np.mean([f["angle_deg"] for f in fits])) if fits else float("nan")


def repose_angle_soft(position, kind, l0: float, x_range, band=(0.2, 0.8), tau=None, sharpness=None,
                      flank="both"):
    """Differentiable angle of repose (degrees), a JAX function of ``position``.

    Surface: per column bin (width l0 over the static ``x_range``), ``h_b = tau·logsumexp(y_j / tau)`` over particles with a smooth bin membership
    (logistic in ``x`` with width ``l0/50``, sharp enough that a higher particle one bin away does not leak into the soft-max). Band: smooth weights ``σ((h_b - band[0] H)/s)·σ((band[1] H - h_b)/s)``
    with ``H`` the soft crest height; the flanks are split at the soft-argmax of ``h_b``. The slope is a
    weighted least-squares fit per flank; the angle is the mean over the flanks of ``atan`` of the flank's
    rise towards the crest, smoothly clipped at 0 (a flank tilting the wrong way reads 0°, as in the
    robust version).

    Args:
        position: ``[n, dim]`` (jax array).
        kind: ``[n]`` (static: numpy).
        l0: spacing (m).
        x_range: static ``(lo, hi)`` (m) the bins cover, e.g. the tank's inner width.
        band: as in :func:`repose_angle_deg`.
        tau: soft-max temperature (m), default ``l0/10``.
        sharpness: band edge width (m), default ``l0/4``.
        flank: ``"both"``, ``"left"`` or ``"right"``.
    """
    import jax
    import jax.numpy as jnp

    tau = l0 / 10 if tau is None else tau
    s = l0 / 4 if sharpness is None else sharpness
    m = np.asarray(moving_mask(kind))
    pos = jnp.asarray(position)[m]
    x, y = pos[:, 0], pos[:, -1] + 0.5 * l0
    # Static bins over x_range; bins with nobody in them get zero weight.
    lo = float(x_range[0]) - l0
    n_bins = int(np.ceil((float(x_range[1]) - float(x_range[0])) / l0)) + 2
    centres = lo + (jnp.arange(n_bins) + 0.5) * l0
    d = x[None, :] - centres[:, None]
    # log-membership in closed form: a far particle's weight falls off linearly in log space (a floor
    # like log(member + 1e-30) would let tall far-away columns leak into every bin).
    log_member = jax.nn.log_sigmoid((d + 0.5 * l0) / (l0 / 50)) + jax.nn.log_sigmoid((0.5 * l0 - d) / (l0 / 50))
    h = tau * jax.scipy.special.logsumexp(log_member + y[None, :] / tau, axis=1)
    occupied = jnp.sum(jnp.exp(log_member), axis=1) > 0.5
    h = jnp.where(occupied, h, -1.0)
    H = tau * jax.scipy.special.logsumexp(jnp.where(occupied, h, -1.0) / tau)
    crest = jnp.sum(jax.nn.softmax(jnp.where(occupied, h, -1.0) / tau) * centres)
    w_band = jax.nn.sigmoid((h - band[0] * H) / s) * jax.nn.sigmoid((band[1] * H - h) / s)
    w_band = jnp.where(occupied, w_band, 0.0)
    angles, weights = [], []
    for side, sgn in (("left", -1.0), ("right", 1.0)):
        if flank not in ("both", side):
            continue
        w = w_band * jax.nn.sigmoid(sgn * (centres - crest) / (l0 / 4))
        sw = jnp.sum(w)
        xm = jnp.sum(w * centres) / (sw + 1e-12)
        hm = jnp.sum(w * h) / (sw + 1e-12)
        slope = jnp.sum(w * (centres - xm) * (h - hm)) / (jnp.sum(w * (centres - xm) ** 2) + 1e-12)
        # outward rise (positive on a heap's flank), smoothly clipped at 0 like the robust version's
        # max(rise, 0): softplus with a width of 0.005 in slope (0.2 degrees at zero rise).
        rise = -sgn * slope
        angles.append(jnp.degrees(jnp.arctan(jax.nn.softplus(rise / 0.005) * 0.005)))
        weights.append(jnp.clip(sw - 2.0, 0.0, 1.0))  # a flank with < 3 points in the band does not count
    angles, weights = jnp.stack(angles), jnp.stack(weights)
    return jnp.sum(angles * weights) / (jnp.sum(weights) + 1e-12)


def runout_m(position, kind, l0: float, back_wall_x: float = 0.0) -> float:
    """Run-out (m): the front (outer edge of the farthest moving particle on the floor) from the back wall."""
    return float(surge_front(position, kind, l0)) - back_wall_x


def final_height_m(position, kind, l0: float, band: float | None = None) -> float:
    """Height of the pile (m) against the back wall (top of the particles within ``band`` of x = 0)."""
    return float(column_height(position, kind, l0, band))


def deposit_observables(position, kind, l0: float, angle: bool = True) -> dict:
    """A deposit's observables from one frame (host numpy), named as in ``summary.json``,
    ``sweep.csv`` and :mod:`jaxmps.calibrate`: ``runout_m``, ``final_height_m`` and, with ``angle``
    (granular scenes), ``repose_angle_deg`` (NaN where no flank can be fitted)."""
    out = dict(runout_m=runout_m(position, kind, l0), final_height_m=final_height_m(position, kind, l0))
    if angle:
        try:
            out["repose_angle_deg"] = repose_angle_deg(position, kind, l0)
        except ValueError:  # no moving particle: no pile to fit
            out["repose_angle_deg"] = float("nan")
    return out


def settle_time_s(times, kinetic, threshold: float, window: float) -> float:
    """First time from which the kinetic energy stays below ``threshold`` for at least ``window`` seconds.

    Args:
        times: ``[F]`` frame times (s); kinetic: ``[F]`` kinetic energy (J).
        threshold: energy threshold (J), e.g. ``0.5 m N (1e-3 m/s)²``.
        window: how long it must stay below (s).

    Returns:
        the start of the first such quiet window, or NaN if the run never settled.
    """
    t, k = np.asarray(times, float), np.asarray(kinetic, float)
    quiet = k < threshold
    start = None
    for i in range(len(t)):
        if quiet[i]:
            start = t[i] if start is None else start
            if t[i] - start >= window:
                return float(start)
        else:
            start = None
    return float("nan")


def settled_stop(speed: float = 1e-3, window: float = 0.1):
    """A ``stop_when`` for :func:`jaxmps.rollout.simulate`: stop once the pile has settled.

    Settled: the largest particle speed (the per-frame ``max_speed`` diagnostic, so no host copy of the
    particles is needed) has stayed below ``speed`` for ``window`` seconds.
    """

    def stop(state, times, diagnostics):
        ms = np.asarray(diagnostics.get("max_speed", []))
        t = np.asarray(times)
        if len(ms) == 0:
            return False
        loud = np.nonzero(ms >= speed)[0]
        quiet_from = t[loud[-1] + 1] if len(loud) and loud[-1] + 1 < len(t) else (t[0] if not len(loud) else None)
        return quiet_from is not None and t[-1] - quiet_from >= window

    return stop
