"""Calibration of traced parameters (μ, C_w, ...) against measured observables, by differentiating rollouts.

>>> result = jaxmps.calibrate("repose", {"repose_angle_deg": 25.0}, fit=["mu"], l0=0.01)
>>> result.fitted["mu"]

The objective is the mean over a small ensemble of slightly perturbed initial
conditions, run inside one compiled program (on the CPU one member after another
under ``lax.map``, elsewhere all members ``vmap``-ped in lockstep; ``vmap_width``
of :func:`make_objective`): granular flow is chaotic particle by
particle, and the ensemble mean is the smooth quantity a measurement
constrains. Each observable is a differentiable (soft) version of the
reported one, a JAX function of the final state
(:func:`jaxmps.observables.repose_angle_soft` for the angle).

Gradients. With a handful of fitted parameters the Jacobian of the ensemble
mean is taken in **forward mode** (``jax.jacfwd``): one rollout carries the
tangents of every fitted parameter alongside the state, so memory does not
grow with the number of steps, and the pressure solve is differentiated
implicitly (a second CG solve, see :mod:`jaxmps.pressure`). ``mode="reverse"``
uses ``jax.grad`` over ``jax.checkpoint``-ed chunks of ``checkpoint_every``
steps instead (memory ~ steps / chunk + chunk states), for many parameters.
Neighbour indices are constants of the derivative.

Optimiser. ``method="gauss-newton"`` (default) is a Levenberg–Marquardt
iteration on the residuals ``(o_k - t_k) / s_k``: a least-squares problem with
one evaluation (value + Jacobian) per iteration and the Jacobian it needs for
the identifiability check anyway. ``method="adam"`` uses ``optax.adam`` on the
loss ``½ Σ r_k²`` (and works with either mode). Parameters are optimised in
unconstrained coordinates that keep them in bounds: ``μ, ν, ρ = exp(z)``,
``C_w = sigmoid(z)`` (in (0, 1)), ``C_x = MAX_CX · sigmoid(z)``.

Identifiability. From the sensitivity matrix ``S = ∂r/∂log θ`` at the fitted
point: if ``S`` has fewer significant singular values than parameters
(σ_min < 1e-3 σ_max, or fewer observables than parameters), the data cannot
separate them. With the stacking normal force μ and C_w enter only as the
product μ·C_w, so fitting both to one angle is flagged and the report gives
the product, not an arbitrary pair.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec

from . import observables as obs
from .neighbors import make_neighbor_search
from .physics.friction import MAX_CX
from .rollout import batch_mesh, default_vmap_width, make_batch_runner, make_rollout, shard_over_batch
from .scenes import Scene, build_scene
from .step import ERROR_MESSAGES, NEIGHBOR_OVERFLOW

FITTABLE = ("mu", "c_w", "c_x", "nu", "rho")
OBSERVABLES = ("repose_angle_deg", "runout_m", "final_height_m", "kinetic_energy_j")
TARGET_RANGES = {  # what a measurement of each observable can be; anything else is a typo or a unit slip
    "repose_angle_deg": (lambda v: 0 < v < 90, "an angle of repose lies strictly between 0 and 90 degrees"),
    "runout_m": (lambda v: v > 0, "a run-out is a positive length in m"),
    "final_height_m": (lambda v: v > 0, "a deposit's height is a positive length in m"),
    "kinetic_energy_j": (lambda v: v >= 0, "a kinetic energy is >= 0 J"),
}
# Residual scale of each observable: a residual of 1 is one degree, one centimetre, one joule.
DEFAULT_SCALES = {"repose_angle_deg": 1.0, "runout_m": 0.01, "final_height_m": 0.01, "kinetic_energy_j": 1.0}


# --------------------------------------------------------------------------- bounds


def to_unconstrained(name: str, value: float) -> float:
    """Parameter value → unconstrained coordinate ``z``."""
    _check_in_bounds(name, value)
    if name == "c_w":
        return math.log(value / (1.0 - value)) if value < 1.0 else 9.0
    if name == "c_x":
        q = value / MAX_CX
        return math.log(q / (1.0 - q))
    return math.log(value)


def from_unconstrained(name: str, z):
    """Unconstrained coordinate → parameter value (a JAX function, differentiable)."""
    if name == "c_w":
        return jax.nn.sigmoid(z)
    if name == "c_x":
        return MAX_CX * jax.nn.sigmoid(z)
    return jnp.exp(z)


def _check_in_bounds(name, value):
    if name not in FITTABLE:
        raise ValueError(f"cannot fit {name!r}: choose from {FITTABLE}")
    value = float(value)
    ok = math.isfinite(value) and value > 0
    if name == "c_w":
        ok = ok and value <= 1.0
        why = "C_w must lie in (0, 1]"
    elif name == "c_x":
        ok = ok and value < MAX_CX
        why = f"C_x must lie in (0, {MAX_CX})"
    else:
        why = f"{name} must be a positive finite number"
    if not ok:
        raise ValueError(f"{name}={value!r}: {why}; start the fit from a value inside the bounds with --set "
                         f"{name}=...")


# --------------------------------------------------------------------------- observables


def soft_observable(name: str, scene: Scene) -> Callable:
    """Differentiable version of a reported observable: ``f(position [n,d], velocity [n,d]) -> []``.

    ``repose_angle_deg``: :func:`jaxmps.observables.repose_angle_soft` over the tank's floor.
    ``runout_m``: soft maximum (temperature l0/10) of the moving particles' x, plus l0/2, from the
    back wall. ``final_height_m``: soft maximum of the tops of the particles within 2 l0 of the back
    wall. ``kinetic_energy_j``: ``½ m Σ |u|²`` of the moving particles (per metre of depth in 2D).
    """
    if name not in OBSERVABLES:
        raise ValueError(f"unknown observable {name!r}: the differentiable ones are {OBSERVABLES}")
    kind = np.asarray(scene.state.kind)
    moving = obs.moving_mask(kind)
    l0 = scene.spec.l0
    tau = l0 / 10
    width = float(scene.info.get("tank_size", [scene.spec.domain_hi[0]])[0])
    back = float(scene.info.get("back_wall_x", 0.0))
    if name == "repose_angle_deg":
        return lambda p, v: obs.repose_angle_soft(p, kind, l0, (0.0, width))
    if name == "runout_m":
        def runout(p, v):
            x = jnp.where(moving, p[:, 0], -jnp.inf)
            return tau * jax.scipy.special.logsumexp(x / tau) + 0.5 * l0 - back
        return runout
    if name == "final_height_m":
        def height(p, v):
            near = jax.nn.sigmoid((2 * l0 - (p[:, 0] - back)) / (l0 / 4))
            y = p[:, -1] + 0.5 * l0
            logw = jnp.where(moving, jnp.log(near + 1e-30), -jnp.inf)
            return tau * jax.scipy.special.logsumexp(logw + y / tau)
        return height
    mass = scene.params.rho * l0**scene.spec.dim

    def kinetic(p, v):
        return 0.5 * mass * jnp.sum(jnp.where(moving[:, None], v * v, 0.0))
    return kinetic


def perturbed_positions(scene: Scene, members: int, amplitude: float, seed: int) -> jax.Array:
    """``[members, n, dim]`` initial positions: moving particles displaced uniformly by ±amplitude·l0."""
    rng = np.random.default_rng(seed)
    pos = np.asarray(scene.state.position)
    moving = obs.moving_mask(np.asarray(scene.state.kind))
    out = np.repeat(pos[None], members, axis=0)
    shift = rng.uniform(-amplitude, amplitude, (members, int(moving.sum()), pos.shape[1])) * scene.spec.l0
    out[:, moving] += shift
    return jnp.asarray(out, scene.state.position.dtype)


# --------------------------------------------------------------------------- ensemble objective


@dataclasses.dataclass
class EnsembleObjective:
    """Ensemble-mean observables of one scene as a function of the fitted parameters.

    ``value(theta)`` → ``[n_obs]`` means; ``jacobian(theta)`` → (means ``[n_obs]``, ``[n_obs, n_fit]``)
    in forward mode; ``members(theta)`` → ``[members, n_obs]``. ``theta`` is the vector of fitted
    parameter values (in their natural units, ordered as ``fit``). ``vmap_width``: members
    stepped in lockstep under ``vmap`` (groups run one after another); ``"auto"``: one on the
    CPU, all of them elsewhere (:func:`jaxmps.rollout.default_vmap_width`).
    """

    scene: Scene
    fit: tuple
    observables: tuple
    n_steps: int
    positions: jax.Array
    checkpoint_every: int | None
    vmap_width: int | None | str = "auto"
    shard: bool = True
    extra_capacity: int = 8
    evaluations: int = 0
    member_rollouts: int = 0

    def __post_init__(self):
        self._build()

    def _build(self):
        scene = self.scene
        search = make_neighbor_search(scene.spec)
        nbrs = search.allocate(scene.state.position, extra_capacity=self.extra_capacity)
        fns = [soft_observable(o, scene) for o in self.observables]
        base = scene.params
        fit = self.fit
        width = default_vmap_width(1) if self.vmap_width == "auto" else self.vmap_width
        n_dev = self.devices
        if n_dev > 1 and width is not None:
            width = max(1, width // n_dev)  # lockstep members within each device's block

        def run_members(params, positions):
            def make_member(axis_name):
                rollout = make_rollout(scene.spec, search, self.n_steps, checkpoint_every=self.checkpoint_every,
                                       axis_name=axis_name)

                def member(position):
                    state, flags = rollout(scene.state.replace(position=position), nbrs, params)
                    return jnp.stack([f(state.position, state.velocity) for f in fns]), flags
                return member

            return make_batch_runner(make_member, width, "ensemble")(positions)

        if n_dev > 1:
            # each device its own block of members; the parameters (and their tangents) replicated
            run_members = shard_over_batch(run_members, batch_mesh(), in_specs=(PartitionSpec(), PartitionSpec("batch")))

        def ensemble(theta):
            params = base.replace(**{name: theta[i].astype(getattr(base, name).dtype) for i, name in enumerate(fit)})
            values, flags = run_members(params, self.positions)
            mean = jnp.mean(values, axis=0)
            return mean, (mean, values, flags)

        self._value = jax.jit(ensemble)
        self._jacobian = jax.jit(jax.jacfwd(ensemble, has_aux=True))

        def loss(theta, target, scale):
            mean, aux = ensemble(theta)
            r = (mean - target) / scale
            return 0.5 * jnp.sum(r * r), aux

        self._loss_grad = jax.jit(jax.value_and_grad(loss, has_aux=True))

    @property
    def devices(self) -> int:
        """Devices the members are split over: all of them where ``shard`` and they divide the ensemble."""
        n_dev = len(jax.devices())
        return n_dev if self.shard and n_dev > 1 and self.positions.shape[0] % n_dev == 0 else 1

    def _call(self, name, theta, *args):
        """Runs the compiled function ``name``; on neighbour overflow, reallocates larger and re-runs."""
        while True:
            out = getattr(self, name)(theta, *args)
            flags = out[1][-1] if name == "_jacobian" else (out[0][1][-1] if name == "_loss_grad" else out[1][-1])
            if np.any(np.asarray(flags) & NEIGHBOR_OVERFLOW):
                self.extra_capacity += 16
                self._build()
                continue
            self._account(theta, flags)
            return out

    def value(self, theta):
        theta = jnp.asarray(theta, self.scene.params.mu.dtype)
        _, (mean, values, _) = self._call("_value", theta)
        return np.asarray(mean, float), np.asarray(values, float)

    def jacobian(self, theta):
        theta = jnp.asarray(theta, self.scene.params.mu.dtype)
        jac, (mean, values, _) = self._call("_jacobian", theta)
        jac = np.asarray(jac, float)
        if not np.all(np.isfinite(jac)):
            raise FloatingPointError(f"the rollout Jacobian at {np.asarray(theta).tolist()} is not finite")
        return np.asarray(mean, float), jac, np.asarray(values, float)

    def loss_and_grad(self, theta, target, scale):
        theta = jnp.asarray(theta, self.scene.params.mu.dtype)
        (loss, (mean, _, _)), grad = self._call("_loss_grad", theta, jnp.asarray(target, theta.dtype),
                                                jnp.asarray(scale, theta.dtype))
        return float(loss), np.asarray(mean, float), np.asarray(grad, float)

    def _account(self, theta, flags):
        self.evaluations += 1
        self.member_rollouts += int(self.positions.shape[0])
        bad = int(np.bitwise_or.reduce(np.asarray(flags).ravel())) & ~NEIGHBOR_OVERFLOW
        if bad:
            why = "; ".join(m for bit, m in ERROR_MESSAGES.items() if bad & bit)
            raise FloatingPointError(f"a calibration rollout failed at {dict(zip(self.fit, np.asarray(theta).tolist()))}: "
                                     f"{why}. Reduce dt, or keep the fitted parameters in a physical range.")


def make_objective(scene: Scene, fit: Sequence[str], observables: Sequence[str], t_end: float, *, members: int = 4,
                   amplitude: float = 0.05, seed: int = 0, checkpoint_every: int | None = None,
                   vmap_width: int | None | str = "auto", tangent_tol: float | None = 1e-3,
                   shard: bool = True) -> EnsembleObjective:
    """Builds the :class:`EnsembleObjective` of ``scene`` after ``t_end`` seconds.

    ``shard``: split the members over every device (``shard_map``) where their number divides
    the ensemble; on a CPU started with one host device per core (``jaxmps calibrate`` does) the
    members of a 2-core machine run two at a time.

    ``tangent_tol`` is the relative residual of the pressure equation's derivative solves
    (``SolverSpec.cg_tangent_tol``; ``None`` keeps the scene's). At 1e-3 rather than the pressure's
    1e-5 a forward Jacobian of 2 parameters is 15-20 % cheaper, and on the paper's solid dam break it
    moves by 1e-4 of itself (``benchmarks/gradient_cost.py``).
    """
    if not (math.isfinite(t_end) and t_end > 0):
        raise ValueError(f"t_end={t_end!r} s: must be a positive finite time")
    if members < 1:
        raise ValueError(f"members={members!r}: the ensemble needs at least one member")
    if not 0.0 <= amplitude < 0.3:
        raise ValueError(f"amplitude={amplitude!r}: perturb by less than 0.3 l0 (0.05 is the default) or particles "
                         f"may overlap the walls")
    for name in fit:
        _check_in_bounds(name, float(getattr(scene.params, name)))
    n_steps = max(1, int(round(t_end / float(scene.params.dt))))
    if tangent_tol is not None:
        if not 0.0 < tangent_tol < 1.0:
            raise ValueError(f"tangent_tol={tangent_tol!r}: the relative tolerance must lie in (0, 1), or None "
                             "for the scene's own")
        scene = dataclasses.replace(scene, spec=scene.spec.replace(cg_tangent_tol=tangent_tol))
    if vmap_width not in ("auto", None) and not (isinstance(vmap_width, int) and vmap_width >= 1
                                                 and members % vmap_width == 0):
        raise ValueError(f"vmap_width={vmap_width!r}: must be a positive divisor of members ({members}), "
                         f"None (all members in lockstep) or 'auto'")
    return EnsembleObjective(scene, tuple(fit), tuple(observables), n_steps,
                             perturbed_positions(scene, members, amplitude, seed), checkpoint_every, vmap_width,
                             shard)


# --------------------------------------------------------------------------- identifiability


def identifiability(sensitivity: np.ndarray, fit: Sequence[str], threshold: float = 1e-3) -> dict:
    """Verdict from the sensitivity matrix ``S = ∂r/∂log θ`` ``[n_obs, n_fit]``.

    Returns a dict: ``identifiable`` (bool), ``singular_values``, ``null_direction`` (the
    unconstrained combination of log-parameters, if any), ``correlation`` (of the fitted
    parameters from ``(SᵀS)⁻¹`` where it exists) and a ``message``.
    """
    S = np.atleast_2d(np.asarray(sensitivity, float))
    n_obs, n_fit = S.shape
    sv = np.linalg.svd(S, compute_uv=False) if S.size else np.zeros(0)
    sv_full = np.concatenate([sv, np.zeros(max(0, n_fit - len(sv)))])
    significant = int(np.sum(sv_full > threshold * max(sv_full.max(initial=0.0), 1e-300)))
    out = dict(identifiable=bool(significant == n_fit and sv_full.max(initial=0.0) > 0),
               singular_values=sv_full.tolist(), threshold=threshold)
    if n_fit > 1:
        _, _, vt = np.linalg.svd(S, full_matrices=True)
        null = vt[-1]
        null = null / (np.sign(null[np.argmax(np.abs(null))]) or 1.0)
        out["null_direction"] = dict(zip(fit, null.round(4).tolist()))
        out["correlation"] = None
        if out["identifiable"]:
            # (SᵀS)⁻¹ of a rank-deficient S is round-off (its diagonal can come out negative): no correlation then
            try:
                cov = np.linalg.inv(S.T @ S)
                d = np.sqrt(np.diag(cov))
                out["correlation"] = (cov / np.outer(d, d)).round(6).tolist()
            except np.linalg.LinAlgError:
                pass
    if out["identifiable"]:
        out["message"] = f"the measurements constrain all of {list(fit)} (singular values {np.round(sv_full, 4).tolist()})"
    else:
        product = (set(fit) >= {"mu", "c_w"} and n_fit == 2 and "null_direction" in out
                   and abs(abs(out["null_direction"]["mu"]) - abs(out["null_direction"]["c_w"])) < 0.05
                   and out["null_direction"]["mu"] * out["null_direction"]["c_w"] < 0)
        if product:
            out["message"] = ("not identifiable: only the product mu*c_w is constrained (with the stacking normal force "
                              "mu and c_w enter the friction only as mu*c_w). Hold one fixed (--fit mu) or add a "
                              "measurement that constrains them differently.")
        else:
            out["message"] = (f"not identifiable: {n_obs} measurement(s) constrain only {significant} combination(s) "
                              f"of {list(fit)}; the unconstrained direction (in log-parameters) is "
                              f"{out.get('null_direction')}. Fit fewer parameters or add measurements.")
    return out


# --------------------------------------------------------------------------- driver


@dataclasses.dataclass
class CalibrationResult:
    """What a calibration returns and writes to ``calibration.json``.

    Attributes:
        fitted: fitted values by name (for a non-identifiable pair only the constrained
            combination, e.g. ``{"mu*c_w": ...}``).
        start: starting values.
        targets: ``{observable: target}``.
        observables: ensemble-mean observables at the fitted point.
        loss: final loss ``½ Σ ((o - t)/s)²``.
        history: one dict per iteration (parameters, loss, observables, gradient).
        iterations, evaluations, member_rollouts, wall_time_s: cost.
        identifiability: the verdict (see :func:`identifiability`).
        converged: the residual met the tolerance.
        verification: ensemble-mean observables re-simulated with fresh perturbations (if run).
        stop_reason: why an unconverged fit stopped (empty when it converged).
    """

    fitted: dict
    start: dict
    targets: dict
    observables: dict
    loss: float
    history: list
    iterations: int
    evaluations: int
    member_rollouts: int
    wall_time_s: float
    identifiability: dict
    converged: bool
    settings: dict
    parameters: dict = dataclasses.field(default_factory=dict)
    verification: dict | None = None
    stop_reason: str = ""

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def _broyden(J, dr, step):
    """Broyden's rank-one update of the Jacobian ``J`` so that it maps ``step`` to the observed ``dr``."""
    size = step @ step
    if not size > 0:
        return J  # no step, nothing measured
    return J + np.outer(dr - J @ step, step) / size


PROBE_STEPS = (0.1, 0.2, 0.4, 0.8, 1.6)  # in the unconstrained coordinate: factors e^±0.1 ... e^±1.6
# A Gauss-Newton step shorter than this (in z; 0.1 % of the parameter) is no progress: where the damping
# has shrunk the step that far, a lower loss is the ensemble's particle-scale noise, not the trend.
MIN_STEP = 1e-3
# Probe only where some scaled residual exceeds this many tolerances: near the targets a step that fails is
# the ensemble's noise floor (more members lower it), and no probe of a smooth trend would do better.
PROBE_RESIDUAL = 10.0


def _probe(loss_at: Callable, z: np.ndarray, loss: float, steps: Sequence[float] = PROBE_STEPS):
    """Searches out of a plateau where the observables do not respond (zero Jacobian).

    Tries ``z ± s e_k`` for each parameter ``k`` and growing ``s`` in ``steps`` (down
    first), and returns the first point whose loss is lower, as ``(z_new, value)`` with
    ``value = loss_at(z_new)``; ``None`` when no probe reduced the loss. ``loss_at(z)``
    returns a tuple whose last entry is the loss. At most ``2 · len(steps) · len(z)``
    evaluations.
    """
    for size in steps:
        for k in range(len(z)):
            for sign in (-1.0, 1.0):
                cand_z = np.array(z, float)
                cand_z[k] += sign * size
                value = loss_at(cand_z)
                if value[-1] < loss:
                    return cand_z, value
    return None


def _report(it, loss, theta, fit, grad, mean, observables, stream):
    params = "  ".join(f"{n}={v:.5g}" for n, v in zip(fit, theta))
    values = "  ".join(f"{o}={m:.4g}" for o, m in zip(observables, mean))
    g = "  ".join(f"d/d{n}={v:.3g}" for n, v in zip(fit, grad))
    print(f"[calibrate] iter {it:2d}  loss {loss:.4g}  {params}  |  {values}  |  {g}", file=stream, flush=True)


def calibrate(scene_name: str, targets: dict, fit: Sequence[str] = ("mu",), *, t_end: float | None = None,
              members: int = 4, amplitude: float = 0.05, seed: int = 0, method: str = "gauss-newton",
              mode: str = "auto", max_iter: int = 20, tol: float = 0.05, scales: dict | None = None,
              learning_rate: float = 0.1, checkpoint_every: int | None = None, verify: bool = False,
              jacobian: str = "rollout",
              progress: bool = True, out_dir=None, **scene_options) -> CalibrationResult:
    """Fits ``fit`` parameters of scene ``scene_name`` so its ensemble-mean observables match ``targets``.

    Args:
        scene_name: a registered scene (``repose``, ``granular-collapse``, ``dam-break``, ...).
        targets: ``{observable: measured value}``, observables from :data:`OBSERVABLES`
            (e.g. ``{"repose_angle_deg": 34.0}``).
        fit: parameter names from :data:`FITTABLE`; each starts from its value in
            ``scene_options`` or the scene default.
        t_end: simulated time of each rollout (s); default the scene's ``default_t_end``.
        members: ensemble size (perturbed initial conditions, one vmapped rollout).
        amplitude: perturbation of the initial positions (fraction of l0, uniform).
        seed: seed of the perturbations; ``verify`` re-simulates with ``seed + 1``.
        method: ``"gauss-newton"`` (Levenberg–Marquardt, default) or ``"adam"`` (optax).
        mode: ``"forward"`` (jacfwd), ``"reverse"`` (grad over checkpointed chunks) or
            ``"auto"``: forward for up to 4 parameters. Gauss–Newton needs forward mode.
        max_iter: iteration limit.
        tol: stop when every scaled residual ``|o - t| / s`` is below this (s: 1° for angles,
            1 cm for lengths; see ``scales``).
        scales: per-observable residual scales overriding :data:`DEFAULT_SCALES`.
        learning_rate: Adam step in the unconstrained coordinates.
        checkpoint_every: chunk length of ``jax.checkpoint`` in reverse mode (default ≈ √steps).
        jacobian: Gauss–Newton's Jacobian: ``"rollout"`` (forward-mode derivative of the whole
            rollout, replaced by the secant update when it mispredicts a step) or ``"secant"``
            (derivative-free: a forward difference at the start, Broyden updates from every
            evaluated step; for observables such as the angle whose rollout derivative is
            dominated by particle-scale chaos although the ensemble mean is smooth).
        verify: re-simulate the fitted parameters with fresh perturbations and report the
            observables there.
        progress: print one line per iteration (loss, parameters, observables, gradient).
        out_dir: write ``calibration.json`` and ``calibration.png`` there.
        **scene_options: options of the scene (``l0``, geometry, spec, parameters).
    """
    t0 = time.perf_counter()
    if not targets:
        raise ValueError("no targets: give at least one measurement, e.g. {'repose_angle_deg': 34.0}")
    for name, value in targets.items():
        if name not in OBSERVABLES:
            raise ValueError(f"target {name!r}: unknown observable; the differentiable ones are {OBSERVABLES}")
        if not math.isfinite(float(value)):
            raise ValueError(f"target {name}={value!r}: must be a finite number")
        in_range, what = TARGET_RANGES[name]
        if not in_range(float(value)):
            raise ValueError(f"target {name}={value!r}: out of range, {what}; check the measurement and its unit")
    fit = tuple(fit)
    if not fit:
        raise ValueError("nothing to fit: name at least one parameter, e.g. fit=['mu']")
    for name in fit:
        if name not in FITTABLE:
            raise ValueError(f"cannot fit {name!r}: choose from {FITTABLE}")
    if len(set(fit)) != len(fit):
        raise ValueError(f"fit={list(fit)}: a parameter is named twice")
    if method not in ("gauss-newton", "adam"):
        raise ValueError(f"method={method!r}: choose 'gauss-newton' or 'adam'")
    if jacobian not in ("rollout", "secant"):
        raise ValueError(f"jacobian={jacobian!r}: choose 'rollout' (differentiate the rollout) or 'secant'")
    if jacobian == "secant" and method != "gauss-newton":
        raise ValueError("jacobian='secant' is a Gauss-Newton option; use method='gauss-newton'")
    if mode not in ("auto", "forward", "reverse"):
        raise ValueError(f"mode={mode!r}: choose 'auto', 'forward' or 'reverse'")
    if mode == "auto":
        mode = "forward" if len(fit) <= 4 else "reverse"
    if method == "gauss-newton" and mode == "reverse":
        raise ValueError("Gauss-Newton needs the Jacobian (forward mode); use method='adam' with mode='reverse'")
    if max_iter < 1:
        raise ValueError(f"max_iter={max_iter!r}: need at least one iteration")
    if out_dir is not None:
        from .io import prepare_output_folder  # h5py only where outputs are written

        prepare_output_folder(out_dir)  # before the fit: its results must have somewhere to go

    scene = build_scene(scene_name, **scene_options)
    if not scene.spec.has_solid and any(name in ("mu", "c_w", "c_x") for name in fit):
        raise ValueError(f"scene {scene_name!r} has no solid particles: friction parameters {fit} have no effect")
    t_end = float(scene.info.get("default_t_end", 1.0)) if t_end is None else float(t_end)
    observables = tuple(targets)
    target = np.array([float(targets[o]) for o in observables])
    scale_map = dict(DEFAULT_SCALES, **(scales or {}))
    scale = np.array([float(scale_map[o]) for o in observables])
    n_steps = max(1, int(round(t_end / float(scene.params.dt))))
    if mode == "reverse" and checkpoint_every is None:
        checkpoint_every = max(1, int(round(math.sqrt(n_steps))))
    objective = make_objective(scene, fit, observables, t_end, members=members, amplitude=amplitude, seed=seed,
                               checkpoint_every=checkpoint_every if mode == "reverse" else None)
    start = {name: float(getattr(scene.params, name)) for name in fit}
    z = np.array([to_unconstrained(name, start[name]) for name in fit])

    def theta_of(zv):
        return np.array([float(from_unconstrained(name, zi)) for name, zi in zip(fit, zv)])

    def dtheta_dz(zv):
        return np.array([float(jax.grad(lambda q, n=name: from_unconstrained(n, q))(float(zi)))
                         for name, zi in zip(fit, zv)])

    stream = sys.stderr
    history = []
    converged = False
    stalled = ""

    def evaluate(zv, with_jacobian=True):
        theta = theta_of(zv)
        if not with_jacobian:
            mean = objective.value(theta)[0]
            r = (mean - target) / scale
            return theta, mean, r, None, float(0.5 * r @ r)
        mean, jac, _ = objective.jacobian(theta)
        r = (mean - target) / scale
        J = (jac / scale[:, None]) * dtheta_dz(zv)[None, :]  # ∂r/∂z
        return theta, mean, r, J, float(0.5 * r @ r)

    def secant_start(zv, value=None):
        """Value at ``zv`` (unless given, from ``evaluate``) and a forward-difference Jacobian (one
        value per parameter, step 0.1 in z)."""
        theta, mean, r, _, loss = evaluate(zv, with_jacobian=False) if value is None else value
        J = np.zeros((len(r), len(zv)))
        for k in range(len(zv)):
            dz = np.zeros(len(zv))
            dz[k] = 0.1
            J[:, k] = (evaluate(zv + dz, with_jacobian=False)[2] - r) / 0.1
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(J))):
            raise FloatingPointError(f"the observables {observables} are not finite near {dict(zip(fit, theta.tolist()))} "
                                     f"(e.g. no slope to fit): start elsewhere or choose another observable")
        return theta, mean, r, J, loss

    sensitivity = None
    if method == "gauss-newton":
        secant_only = jacobian == "secant"
        theta, mean, r, J, loss = secant_start(z) if secant_only else evaluate(z)
        damping = 1e-3
        probed = False  # the last move was a plateau probe (one probe per plateau)
        jacobian_source = "finite difference" if secant_only else "rollout"
        for it in range(max_iter):
            grad_z = J.T @ r
            history.append(dict(iteration=it, parameters=dict(zip(fit, theta.tolist())), loss=loss,
                                observables=dict(zip(observables, mean.tolist())), gradient=dict(zip(fit, grad_z.tolist())),
                                jacobian=jacobian_source))
            if progress:
                _report(it, loss, theta, fit, grad_z, mean, observables, stream)
            if np.all(np.abs(r) < tol):
                converged = True
                break
            if it == max_iter - 1:
                break
            JtJ = J.T @ J
            # Where the observables stopped responding (a plateau, e.g. an angle of 0 where the column
            # no longer collapses) no Gauss-Newton step can be taken.
            responds = bool(np.any(np.abs(grad_z) > 0))
            why = ("no step reduced the loss" if responds else
                   f"the observables {observables} do not respond to {fit} near {dict(zip(fit, theta.tolist()))}")
            accepted = False
            for _ in range(6 if responds else 0):
                A = JtJ + damping * (np.diag(np.diag(JtJ)) + 1e-12 * np.eye(len(fit)))
                step = -np.linalg.lstsq(A, grad_z, rcond=None)[0]
                step = step * min(1.0, 1.0 / max(np.abs(step).max(), 1e-300))  # at most a factor e per iteration
                if np.abs(step).max() < MIN_STEP:
                    why = f"the damped steps shrank below {MIN_STEP:g} in log-parameter without lowering the loss"
                    break
                cand = evaluate(z + step, with_jacobian=not secant_only)
                if secant_only and not cand[4] < loss and np.all(np.isfinite(cand[2])):
                    # a rejected step still measures the response: fold it into the secant Jacobian
                    J = _broyden(J, cand[2] - r, step)
                    JtJ, grad_z = J.T @ J, J.T @ r
                if cand[4] < loss:
                    r_old, J_old = r, J
                    z = z + step
                    theta, mean, r, J, loss = cand
                    # Chaotic rollouts can give a rollout derivative that disagrees with how the
                    # ensemble mean actually responds; if it does not predict the change just seen,
                    # use the secant (Broyden) update of the previous Jacobian instead.
                    dr = r - r_old
                    secant = _broyden(J_old, dr, step)
                    if secant_only:
                        J = secant
                    elif np.linalg.norm(J @ step - dr) > 0.5 * np.linalg.norm(dr):
                        J, jacobian_source = secant, "secant"
                    else:
                        jacobian_source = "rollout"
                    damping = max(damping / 3.0, 1e-7)
                    accepted = True
                    break
                damping *= 10.0
            if accepted:
                probed = False
                continue
            # Stuck (a plateau, or the edge of one, where the response jumps): search out of it with
            # growing steps in each direction, once, and restart the Jacobian where the loss is lower.
            near = bool(np.max(np.abs(r)) <= PROBE_RESIDUAL * tol)
            if near:
                stalled = (f"{why} within {PROBE_RESIDUAL:g}x the tolerance of the targets: the residual "
                           f"{np.max(np.abs(r)):.3g} is at the ensemble's noise (more members lower it)")
                break
            found = None if probed else _probe(lambda zv: evaluate(zv, with_jacobian=False), z, loss)
            if found is None:
                stalled = (f"{why}, also after a probe out of the last plateau: start elsewhere" if probed else
                           f"{why}, and no probe up to a factor e^{PROBE_STEPS[-1]:g} either way lowered the loss: "
                           f"start elsewhere")
                break
            probed = True
            z = found[0]
            theta, mean, r, J, loss = secant_start(z, found[1]) if secant_only else evaluate(z)
            history[-1]["probe"] = dict(zip(fit, theta.tolist()))
            if progress:
                print(f"[calibrate] {why}: probed out to {dict(zip(fit, theta.tolist()))} (loss {loss:.4g})",
                      file=stream, flush=True)
        sensitivity = J / dtheta_dz(z)[None, :] * theta[None, :]  # ∂r/∂log θ
    else:
        import optax

        opt = optax.adam(learning_rate)
        zj = jnp.asarray(z)
        state = opt.init(zj)
        for it in range(max_iter):
            theta = theta_of(np.asarray(zj))
            loss, mean, grad_theta = objective.loss_and_grad(theta, target, scale)
            grad_z = grad_theta * dtheta_dz(np.asarray(zj))
            history.append(dict(iteration=it, parameters=dict(zip(fit, theta.tolist())), loss=loss,
                                observables=dict(zip(observables, mean.tolist())), gradient=dict(zip(fit, grad_z.tolist()))))
            if progress:
                _report(it, loss, theta, fit, grad_z, mean, observables, stream)
            r = (mean - target) / scale
            if np.all(np.abs(r) < tol):
                converged = True
                break
            updates, state = opt.update(jnp.asarray(grad_z), state)
            zj = optax.apply_updates(zj, updates)
        z = np.asarray(zj)
        theta = theta_of(z)
        if mode == "forward":
            _, _, _, J, _ = evaluate(z)
            sensitivity = J / dtheta_dz(z)[None, :] * theta[None, :]
    verdict = identifiability(sensitivity, fit) if sensitivity is not None else dict(
        identifiable=None, message="not assessed in reverse mode (needs the Jacobian)")
    last = history[-1]
    fitted = dict(last["parameters"])
    if verdict.get("identifiable") is False:
        if set(fit) >= {"mu", "c_w"} and "product" in verdict["message"]:
            fitted = {"mu*c_w": fitted["mu"] * fitted["c_w"]}
        else:
            fitted = {}
    result = CalibrationResult(
        fitted=fitted, start=start, targets=dict(targets), observables=dict(last["observables"]), loss=last["loss"],
        history=history, iterations=len(history), evaluations=objective.evaluations,
        member_rollouts=objective.member_rollouts, wall_time_s=time.perf_counter() - t0, identifiability=verdict,
        converged=converged, parameters=dict(last["parameters"]),
        stop_reason="" if converged else (stalled or ("no step reduced the loss" if len(history) < max_iter
                                                       else f"reached max_iter={max_iter}")),
        settings=dict(scene=scene_name, scene_options={k: (v if isinstance(v, (int, float, str, bool)) else str(v))
                                                       for k, v in scene_options.items()},
                      t_end=t_end, n_steps=n_steps, members=members, amplitude=amplitude, seed=seed, method=method,
                      jacobian=jacobian, mode=mode, tol=tol, scales=dict(zip(observables, scale.tolist())), max_iter=max_iter,
                      dtype=str(scene.params.mu.dtype), devices=objective.devices, platform=jax.default_backend()))
    if verify:
        check = make_objective(scene, fit, observables, t_end, members=members, amplitude=amplitude, seed=seed + 1)
        mean, members_values = check.value(theta_of(z))
        result.verification = dict(seed=seed + 1, observables=dict(zip(observables, mean.tolist())),
                                   error=dict(zip(observables, (mean - target).tolist())),
                                   member_values=members_values.tolist())
    result.wall_time_s = time.perf_counter() - t0
    if out_dir is not None:
        write_calibration(out_dir, result)
    if progress:
        print(f"[calibrate] {'converged' if converged else 'stopped'} after {result.iterations} iterations, "
              f"{result.evaluations} evaluations ({result.member_rollouts} member rollouts), "
              f"{result.wall_time_s:.1f} s: {fitted}; {verdict['message']}"
              + (f"; {result.stop_reason}" if result.stop_reason else ""), file=stream, flush=True)
    return result


def write_calibration(out_dir, result: CalibrationResult) -> Path:
    """Writes ``calibration.json`` (atomically) and ``calibration.png`` (loss and parameter history)."""
    from .io import write_json_atomic

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "calibration.json"
    write_json_atomic(path, result.to_json())
    try:
        plot_calibration(result, out / "calibration.png")
    except Exception as e:  # a missing plot must not lose the fit
        print(f"[calibrate] could not draw calibration.png: {e}", file=sys.stderr)
    return path


def plot_calibration(result: CalibrationResult, path) -> Path:
    """Loss and parameter history of a calibration."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 3.2))
    ax1, ax2 = fig.subplots(1, 2)
    its = [h["iteration"] for h in result.history]
    ax1.semilogy(its, [max(h["loss"], 1e-12) for h in result.history], "o-")
    ax1.set_xlabel("iteration")
    ax1.set_ylabel("loss ½Σ((o−t)/s)²")
    for name in result.start:
        ax2.plot(its, [h["parameters"][name] for h in result.history], "o-", label=name)
    ax2.set_xlabel("iteration")
    ax2.set_ylabel("parameter")
    ax2.legend()
    fig.suptitle(", ".join(f"{k} → {v:g}" for k, v in result.targets.items()))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return Path(path)
