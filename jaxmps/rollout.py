"""Rollouts: chunked ``lax.scan`` over steps, and the host driver around them.

Two layers:

* :func:`make_chunk_runner` — pure and jittable: ``run(carry, params) ->
  (carry, frames, frame_diagnostics)`` advances ``frames_per_chunk × steps_per_frame``
  steps in nested scans, recording one frame per ``steps_per_frame`` steps. Error
  bits are carried as data (:mod:`jaxmps.step`).
* :func:`simulate` — the host driver: checks the bits once per chunk, re-runs a
  chunk whose neighbour list overflowed with a larger list (from the chunk's saved
  start state), stops with :class:`SimulationError` on a non-finite state or a
  Courant violation after writing every good frame (or, with ``max_dt_halvings``,
  re-runs that chunk at half the time step first), and shows progress.

:func:`make_rollout` is the differentiable form used by ``jvp``/``grad``/``vmap``:
a fixed number of steps with a fixed neighbour capacity, checkpointed per chunk.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
import weakref
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .neighbors import NeighborSearch, make_neighbor_search
from .state import SOLID
from .step import COURANT, ERROR_MESSAGES, NEIGHBOR_OVERFLOW, NONFINITE, make_step


class SimulationError(RuntimeError):
    """A run stopped because its state went bad; ``frames_written`` frames were kept."""

    def __init__(self, message, time=None, frames_written=0):
        super().__init__(message)
        self.time = time
        self.frames_written = frames_written
        self.result = None  # the RunResult of the good frames, attached by simulate


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Carry:
    """Scan carry: state, neighbour list, accumulated error bits, step counters.

    Attributes:
        state: the particle state.
        nbrs: the jax-md neighbour list.
        flags: ``[]`` int, OR of every step's error bits.
        step: ``[]`` int, steps taken since the start of the run.
        first_error_step: ``[]`` int, step at which a bit was first raised (-1: none).
    """

    state: object
    nbrs: object
    flags: jax.Array
    step: jax.Array
    first_error_step: jax.Array


def init_carry(state, nbrs) -> Carry:
    return Carry(state=state, nbrs=nbrs, flags=jnp.zeros((), jnp.int32), step=jnp.zeros((), jnp.int32),
                 first_error_step=jnp.full((), -1, jnp.int32))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FrameDiagnostics:
    """Diagnostics aggregated over the steps of one frame (each field ``[frames]``)."""

    cg_iterations_mean: jax.Array
    cg_iterations_max: jax.Array
    cg_residual_max: jax.Array
    max_speed: jax.Array
    courant_max: jax.Array
    max_pressure: jax.Array
    n_surface: jax.Array
    flags: jax.Array
    n_escaped: jax.Array


def _carry_step(step_fn, c: Carry, params):
    """One step of the carry → ``(carry, StepDiagnostics)``, the error bits accumulated."""
    state, nbrs, d = step_fn(c.state, c.nbrs, params)
    first = jnp.where((c.first_error_step < 0) & (d.flags != 0), c.step, c.first_error_step)
    # Once a bit is raised, freeze the state: later frames repeat the last good one.
    bad = c.flags != 0
    state = jax.tree.map(lambda new, old: jnp.where(bad, old, new), state, c.state)
    return Carry(state, nbrs, c.flags | d.flags, c.step + 1, first), d


def _advance(step_fn, carry: Carry, params, n_steps):
    return jax.lax.scan(lambda c, _: _carry_step(step_fn, c, params), carry, None, length=n_steps)


def _advance_frame(step_fn, carry: Carry, params, n_steps, courant_target, l0: float, max_steps, adaptive: bool):
    """One frame's steps as :func:`_advance` does them → ``(carry, FrameDiagnostics, steps taken)``.

    Fixed (``adaptive`` False, a trace-time choice): ``n_steps`` (traced, may be 0) steps of
    ``params.dt``. Adaptive: the frame's span ``n_steps · params.dt`` is covered by
    steps chosen one at a time from the state: the step that brings
    ``(max|u| + |g| dt) dt / l0`` to the target, at most ``params.dt`` and at least
    ``span / max_steps``, evened out over what is left of the span (the remaining time
    over the whole number of such steps it needs), so the frame ends on time and no step
    is a sliver. A loop with a traced trip count: one compiled chunk serves every time
    step and every chunk length (the host driver's halved steps and padded last chunk).
    Forward only: :func:`make_rollout` keeps the fixed-length scan that reverse mode needs.
    """
    real = carry.state.velocity.dtype
    zero_i, zero_f = jnp.zeros((), jnp.int32), jnp.zeros((), real)
    acc = dict(cg_sum=zero_f, cg_max=zero_i, residual=zero_f, speed=zero_f, courant=zero_f, pressure=zero_f,
               n_surface=zero_i, flags=zero_i, n_escaped=zero_i)
    dt_max = params.dt
    span = n_steps.astype(real) * dt_max
    dt_min = span / jnp.maximum(max_steps, 1).astype(real)
    gravity = jnp.linalg.norm(params.gravity)

    def step_length(c, remaining):
        speed = jnp.max(jnp.linalg.norm(c.state.velocity, axis=-1)) + gravity * dt_max
        wanted = jnp.clip(courant_target * l0 / jnp.maximum(speed, 1e-12), dt_min, dt_max)
        wanted = jnp.where(jnp.isfinite(wanted), wanted, dt_min)
        pieces = jnp.maximum(jnp.ceil(remaining / wanted * (1 - 1e-5)), 1.0)
        return remaining / pieces

    def cond(loop):
        i, remaining, _, _ = loop
        if adaptive:
            return (remaining > 0) & (i < 2 * max_steps + 2)
        return i < n_steps

    def body(loop):
        i, remaining, c, a = loop
        if adaptive:
            dt = step_length(c, remaining)
            c, d = _carry_step(step_fn, c, params.replace(dt=dt))
            # the last piece is exactly what remained, so the span closes at zero
            remaining = jnp.where(dt >= remaining, 0.0, remaining - dt).astype(real)
        else:  # params as given: the fixed step's program is the one the step was always compiled to
            c, d = _carry_step(step_fn, c, params)
        a = dict(cg_sum=a["cg_sum"] + d.cg_iterations.astype(real),
                 cg_max=jnp.maximum(a["cg_max"], d.cg_iterations.astype(jnp.int32)),
                 residual=jnp.maximum(a["residual"], d.cg_residual.astype(real)),
                 speed=jnp.maximum(a["speed"], d.max_speed.astype(real)),
                 courant=jnp.maximum(a["courant"], d.courant.astype(real)),
                 pressure=jnp.maximum(a["pressure"], d.max_pressure.astype(real)),
                 n_surface=d.n_surface.astype(jnp.int32), flags=a["flags"] | d.flags.astype(jnp.int32),
                 n_escaped=d.n_escaped.astype(jnp.int32))
        return i + 1, remaining, c, a

    steps, _, carry, a = jax.lax.while_loop(cond, body, (zero_i, span, carry, acc))
    diag = FrameDiagnostics(
        cg_iterations_mean=(a["cg_sum"] / jnp.maximum(steps, 1)).astype(jnp.float32),
        cg_iterations_max=a["cg_max"], cg_residual_max=a["residual"], max_speed=a["speed"],
        courant_max=a["courant"], max_pressure=a["pressure"], n_surface=a["n_surface"], flags=a["flags"],
        n_escaped=a["n_escaped"])
    return carry, diag, steps


def make_chunk_runner(spec, search: NeighborSearch, steps_per_frame: int, frames_per_chunk: int,
                      adaptive: bool = False) -> Callable:
    """``run(carry, params, frame_steps=None, max_frame_steps=None, courant_target=0.3)``
    ``-> (carry, frames, FrameDiagnostics)``, jitted.

    ``frames`` holds ``position [F, n, dim]``, ``velocity [F, n, dim]``,
    ``pressure [F, n]``, ``time [F]``, and the mean ``dt [F]`` and ``steps [F]`` of each
    frame, one frame after each frame's steps: ``frame_steps`` ``[F]`` int steps of
    ``params.dt`` (default ``steps_per_frame`` for every frame). With
    ``adaptive`` each frame covers the same span with steps chosen for ``courant_target`` instead
    (at most ``params.dt``, at most ``max_frame_steps`` of them; see
    :func:`_advance_frame`). Step counts, time step and target are data, not part of
    the compiled program: one compilation runs any time step and any chunk shorter
    than ``F`` frames (steps 0 for the frames past its end, which repeat the last state).
    """
    step_fn = make_step(spec, search)
    l0 = float(spec.l0)

    def chunk(carry: Carry, params, frame_steps, max_frame_steps, courant_target):
        def frame(c, n):
            c, d, steps = _advance_frame(step_fn, c, params, n, courant_target, l0, max_frame_steps, adaptive)
            s = c.state
            mean_dt = n.astype(params.dt.dtype) * params.dt / jnp.maximum(steps, 1).astype(params.dt.dtype)
            out = dict(position=s.position, velocity=s.velocity, pressure=s.pressure, time=s.time,
                       dt=mean_dt, steps=steps)
            return c, (out, d)

        carry, (frames, diag) = jax.lax.scan(frame, carry, frame_steps)
        return carry, frames, diag

    compiled = jax.jit(chunk)
    default_steps = np.full(frames_per_chunk, steps_per_frame, np.int32)

    def run(carry: Carry, params, frame_steps=None, max_frame_steps=None, courant_target=0.3):
        steps = default_steps if frame_steps is None else np.asarray(frame_steps, np.int32)
        if steps.shape != (frames_per_chunk,):
            raise ValueError(f"frame_steps has shape {steps.shape}: this runner takes {frames_per_chunk} frames")
        most = int(steps.max()) if max_frame_steps is None else int(max_frame_steps)
        return compiled(carry, params, steps, np.int32(most), np.float32(courant_target))

    return run


def make_rollout(spec, search: NeighborSearch, n_steps: int, checkpoint_every: int | None = None,
                 axis_name: str | None = None) -> Callable:
    """Differentiable ``rollout(state, nbrs, params) -> (final_state, flags)``.

    A fixed number of steps with the neighbour capacity of ``nbrs`` (allocate it from
    the initial state with some head-room; overflow shows in ``flags``). With
    ``checkpoint_every`` the steps are scanned in chunks of that length under
    ``jax.checkpoint``, so reverse mode stores one state per chunk and recomputes
    inside it: memory ~ ``n_steps / checkpoint_every + checkpoint_every`` states.
    Under ``vmap(..., axis_name=name)`` pass ``axis_name=name`` (one neighbour-rebuild
    decision per batch instead of a rebuild of every member at every step).
    """
    step_fn = make_step(spec, search, axis_name)

    def rollout(state, nbrs, params):
        carry = init_carry(state, nbrs)
        if not checkpoint_every:
            carry, _ = _advance(step_fn, carry, params, n_steps)
        else:
            n_chunks, rest = divmod(n_steps, checkpoint_every)

            @jax.checkpoint
            def chunk(c, _):
                c, _ = _advance(step_fn, c, params, checkpoint_every)
                return c, None

            carry, _ = jax.lax.scan(chunk, carry, None, length=n_chunks)
            if rest:
                carry, _ = _advance(step_fn, carry, params, rest)
        return carry.state, carry.flags

    return rollout


def make_settling_rollout(spec, search: NeighborSearch, n_steps: int, check_every: int, settle_speed: float,
                          quiet_checks: int = 3, axis_name: str | None = None) -> Callable:
    """Forward-only ``rollout(state, nbrs, params) -> (final_state, flags, steps)`` that ends early at rest.

    Every ``check_every`` steps the largest speed of a moving particle is compared with
    ``settle_speed`` (m/s); the rollout ends at the ``quiet_checks``-th check in a row below it,
    or after ``n_steps``. ``steps`` is the number taken. Under ``vmap`` a member that has come to
    rest keeps its state while the others go on (a batched ``while_loop``): on one device a
    lockstep batch still costs its slowest member's steps, members run one after another
    (``lax.map``, the CPU default) each stop at their own.
    """
    step_fn = make_step(spec, search, axis_name)

    def rollout(state, nbrs, params):
        moving = state.kind <= SOLID

        def cond(loop):
            _, done, quiet = loop
            return (done < n_steps) & (quiet < quiet_checks)

        def body(loop):
            c, done, quiet = loop
            k = jnp.minimum(check_every, n_steps - done)
            c, _, _ = _advance_frame(step_fn, c, params, k, 0.0, spec.l0, k, False)
            speed = jnp.max(jnp.where(moving, jnp.linalg.norm(c.state.velocity, axis=-1), 0.0))
            return c, done + k, jnp.where(speed < settle_speed, quiet + 1, 0)

        zero = jnp.zeros((), jnp.int32)
        carry, steps, _ = jax.lax.while_loop(cond, body, (init_carry(state, nbrs), zero, zero))
        return carry.state, carry.flags, steps

    return rollout


def default_vmap_width(n_dev: int) -> int | None:
    """Members stepped in lockstep by default: one per device on CPUs, the whole batch elsewhere (None).

    On a CPU a vmapped batch multiplies the working set of the neighbour gathers (the particle
    arrays and the ``[rows, k]`` index table of every member) past the caches, and the lockstep
    CG runs to the slowest member: measured, a batch of 8-32 members is 0.7-0.9x a serial loop
    (``benchmarks/sweep_throughput.py``). Members run one after another inside the same compiled
    program (``lax.map`` over the plain rollout) keep the loop's speed without its dispatches.
    """
    return n_dev if jax.default_backend() == "cpu" else None


def grouped_runner(run_group, width: int | None):
    """``run(batch)`` over a batch ``[size, ...]``: ``lax.map`` over groups of ``width`` vmapped members.

    ``run_group`` maps a ``[width, ...]`` batch (``width=None``: the whole batch at once).
    Group ``g`` holds the contiguous members ``g * width ... (g + 1) * width - 1``: a sweep
    orders its members by their parameters, so a lockstep group holds neighbouring parameter
    sets, whose CG counts and neighbour rebuilds differ least (on 2 CPU host devices, groups of
    2 members of a sweep over nu = 1e-6..1e-2 ran at 1.09-1.58x a serial loop for 2-32 members;
    each device's block in one lockstep group at 0.85-1.59x, ``benchmarks/sweep_throughput.py``).
    """

    def run(batch):
        size = jax.tree.leaves(batch)[0].shape[0]
        if width is None or width >= size:
            return run_group(batch)
        groups = size // width

        def to_groups(x):
            return x.reshape((groups, width) + x.shape[1:])

        def from_groups(x):
            return x.reshape((size,) + x.shape[2:])

        out = jax.lax.map(run_group, jax.tree.map(to_groups, batch))
        return jax.tree.map(from_groups, out)

    return run


def make_batch_runner(make_member: Callable, width: int | None, axis_name: str = "batch") -> Callable:
    """``run(batch [size, ...])`` → every member's outputs stacked ``[size, ...]`` (jit it).

    ``make_member(axis)`` returns the function of one member's slice of the batch; it builds
    its rollout with ``axis_name=axis``. Members run in groups of ``width`` (``None``: the whole
    batch) stepped in lockstep under ``vmap`` (``axis`` = ``axis_name``: one neighbour-rebuild
    decision per group), the groups one after another (``lax.map``). A group of one (``width=1``,
    or a batch of one) runs the plain rollout (``axis=None``), not a size-1 ``vmap``: on the CPU
    a gather with a leading dimension of one is several times slower than the plain gather (a
    size-1 vmapped ensemble made a forward-mode Jacobian 3.6x its value instead of 2.44x,
    ``benchmarks/gradient_cost.py``).
    """

    def run(batch):
        size = jax.tree.leaves(batch)[0].shape[0]
        group_width = size if width is None else min(width, size)
        if group_width == 1:
            member = make_member(None)

            def group(members):
                out = member(jax.tree.map(lambda x: x[0], members))
                return jax.tree.map(lambda x: x[None], out)
        else:
            group = jax.vmap(make_member(axis_name), axis_name=axis_name)
        return grouped_runner(group, group_width)(batch)

    return run


def batch_mesh() -> jax.sharding.Mesh:
    """Every device in one mesh axis ``"batch"`` (the axis :func:`shard_over_batch` splits)."""
    return jax.sharding.Mesh(np.asarray(jax.devices()), ("batch",))


def shard_over_batch(f: Callable, mesh, in_specs=None, out_specs=None) -> Callable:
    """``shard_map`` of ``f`` over the mesh axis ``"batch"``: each device runs ``f`` on its own block.

    ``in_specs`` / ``out_specs`` default to every input and output split along its leading (batch)
    axis. For independent members (a sweep, an ensemble) the blocks never communicate, unlike a
    ``jit`` of a vmapped batch laid out over the devices, which turns every per-step decision
    taken across the batch (the neighbour rebuild, a while-loop's exit) into a collective.
    """
    try:  # jax >= 0.7
        from jax import shard_map

        options = dict(check_vma=False)
    except ImportError:  # pragma: no cover - older jax
        from jax.experimental.shard_map import shard_map

        options = dict(check_rep=False)
    batch = jax.sharding.PartitionSpec("batch")
    return shard_map(f, mesh=mesh, in_specs=batch if in_specs is None else in_specs,
                     out_specs=batch if out_specs is None else out_specs, **options)


@functools.lru_cache(maxsize=32)
def _cached_search(spec, capacity_multiplier: float) -> NeighborSearch:
    # One search per (spec, head-room): its functions are static fields of every list it allocates,
    # so reusing it lets a second run of the same scene reuse the compiled chunks.
    return make_neighbor_search(spec, capacity_multiplier)


@functools.lru_cache(maxsize=64)
def _cached_runner(spec, capacity_multiplier: float, steps_per_frame: int, frames_per_chunk: int,
                   adaptive: bool = False) -> Callable:
    return make_chunk_runner(spec, _cached_search(spec, capacity_multiplier), steps_per_frame, frames_per_chunk,
                             adaptive)


@dataclasses.dataclass
class RunResult:
    """What :func:`simulate` returns.

    Attributes:
        state: final :class:`~jaxmps.state.ParticleState` (host copy).
        times: ``[F]`` frame times.
        frames: dict of stacked frames (``position``, ``velocity``, ``pressure``) when
            ``keep_frames``; else None.
        diagnostics: dict of ``[F]`` arrays (see :class:`FrameDiagnostics`).
        n_steps: steps taken.
        wall_time: seconds spent stepping in chunks that ran compiled code (``timed_steps`` steps).
        compile_time: seconds of the chunks that compiled first (the first chunk, a chunk re-run
            after a neighbour reallocation): compilation plus their steps.
        reallocations: neighbour-list reallocations after overflow.
        stopped_early: the run stopped at ``stop_when``.
        timed_steps: steps taken in the chunks ``wall_time`` covers; the cost of a step is
            ``wall_time / timed_steps``.
        timed_time: simulated seconds those chunks covered (``timed_steps × dt`` at a fixed
            time step); the cost per simulated second is ``wall_time / timed_time``.
        dt_halvings: chunks re-run at half the time step (``max_dt_halvings``).
    """

    state: object
    times: np.ndarray
    frames: dict | None
    diagnostics: dict
    n_steps: int
    wall_time: float
    compile_time: float
    reallocations: int
    stopped_early: bool = False
    timed_steps: int = 0
    timed_time: float = 0.0
    dt_halvings: int = 0


# The call signatures each chunk runner has compiled for, so that a chunk that compiles is timed as
# compilation, not as stepping (weak keys: a runner dropped from the lru_cache takes its entry along).
_compiled_signatures: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _first_call(run, carry) -> bool:
    """Whether ``run(carry, ...)`` compiles: the first call with this carry's shapes and static fields."""
    leaves, treedef = jax.tree.flatten(carry)
    signature = (treedef, tuple((np.shape(x), str(getattr(x, "dtype", type(x)))) for x in leaves))
    seen = _compiled_signatures.setdefault(run, set())
    if signature in seen:
        return False
    seen.add(signature)
    return True


ADAPTIVE_RANGE_HALVINGS = 4
"""An adaptive step (``simulate(adaptive_courant=...)``) goes down to at least ``dt / 2**4``."""


def simulate(scene, t_end: float, frame_dt: float | None = None, *, frames_per_chunk: int = 10, writer=None,
             progress: bool = True, keep_frames: bool = True, stop_when: Callable | None = None,
             start_carry: Carry | None = None, start_frame: int = 0, on_chunk: Callable | None = None,
             capacity_multiplier: float = 1.3, max_dt_halvings: int = 0,
             adaptive_courant: float | None = None) -> RunResult:
    """Runs ``scene`` to ``t_end`` seconds on the host driver.

    Args:
        scene: a :class:`~jaxmps.scenes.Scene`.
        t_end: simulated end time (s).
        frame_dt: time between frames (s); default ``t_end / 50``, rounded to whole steps.
        frames_per_chunk: frames per jitted chunk (one host check per chunk).
        writer: optional object with ``write(frames: dict, diagnostics: dict)``; called per chunk.
        progress: show a progress bar with simulated time and ETA.
        keep_frames: keep every frame in memory and return it.
        stop_when: optional ``f(state, times, diagnostics) -> bool`` checked after each
            chunk on the host (e.g. settling); True stops the run.
        start_carry, start_frame: resume from a saved :class:`Carry` (state, neighbour list,
            step counter) at frame ``start_frame`` (see :mod:`jaxmps.checkpoint`).
        on_chunk: optional ``f(carry, frame_index)`` called after each good chunk
            (checkpointing).
        capacity_multiplier: neighbour-list head-room at allocation (overflow beyond it
            reallocates and re-runs the chunk).
        max_dt_halvings: a chunk that breaks the Courant limit or goes non-finite is
            re-run from its start at half the time step (twice the steps per frame, so
            frames stay ``frame_dt`` apart), down to ``dt / 2**max_dt_halvings``; after each
            good chunk at a reduced step the step lengthens to where that chunk's Courant
            number would have been 60 % of ``spec.courant_max`` (a whole number of steps per
            frame, at most doubling at once, never above the scene's ``dt``). 0 (default): a
            fixed time step. Every step length runs the same compiled chunk (the step count
            is data). The (mean) time step of every frame is in ``diagnostics["dt"]``, its
            step count in ``diagnostics["steps"]``.
        adaptive_courant: with a value, every step's length is chosen from the state before it
            so that ``max|u| dt / l0`` is this number (see :func:`_advance_frame`), never above
            the scene's ``dt`` nor below ``dt / 2**max(max_dt_halvings, 4)``; below
            ``spec.courant_max``, whose breach stops the run (or, with ``max_dt_halvings``,
            re-runs the chunk at half the cap). Compiles its own chunk (the
            fixed step's stays as it was). None (default): the scene's ``dt`` (or its halvings).

    Raises:
        SimulationError: the state became non-finite or broke the Courant limit (at the
            smallest time step allowed).
    """
    spec, params = scene.spec, scene.params
    dt = float(params.dt)
    if not (math.isfinite(t_end) and t_end > 0):
        raise ValueError(f"t_end={t_end!r} s: must be a positive finite time")
    frame_dt = t_end / 50 if frame_dt is None else frame_dt
    if not (math.isfinite(frame_dt) and frame_dt > 0):
        raise ValueError(f"frame_dt={frame_dt!r} s: must be a positive finite time")
    if adaptive_courant is not None and not (0 < adaptive_courant < spec.courant_max):
        raise ValueError(f"adaptive_courant={adaptive_courant!r}: must lie in (0, spec.courant_max = "
                         f"{spec.courant_max}), the Courant number at which a step is an error")
    if not (isinstance(max_dt_halvings, int) and 0 <= max_dt_halvings <= 16):
        raise ValueError(f"max_dt_halvings={max_dt_halvings!r}: must be an integer in [0, 16] (0: a fixed time step)")
    steps_per_frame = max(1, int(round(frame_dt / dt)))
    total_frames = max(1, int(math.ceil(t_end / (steps_per_frame * dt) - 1e-9)))
    # One chunk length for the whole run: a shorter last chunk and a halved step are the same compiled
    # chunk with other step counts (see make_chunk_runner), so a run compiles once per neighbour capacity.
    fpc = max(1, min(frames_per_chunk, total_frames))

    search = _cached_search(spec, capacity_multiplier)
    state = scene.state if start_carry is None else start_carry.state
    run = _cached_runner(spec, capacity_multiplier, steps_per_frame, fpc, adaptive_courant is not None)

    most_steps = steps_per_frame << max_dt_halvings  # the smallest step allowed is dt / 2**max_dt_halvings
    # the adaptive step's own floor: dt / 2**ADAPTIVE_RANGE_HALVINGS even without re-runs, lower with them
    adaptive_steps = steps_per_frame << max(max_dt_halvings, ADAPTIVE_RANGE_HALVINGS)

    def frame_steps(n, sub):
        return np.array([sub] * n + [0] * (fpc - n), np.int32)

    def sub_params(sub):  # frames stay steps_per_frame * dt apart: sub steps of dt * steps_per_frame / sub
        return params if sub == steps_per_frame else params.replace(dt=params.dt * steps_per_frame / sub)

    if start_carry is None:
        carry = init_carry(state, search.allocate(state.position))
    else:
        carry = start_carry
    all_times, all_frames, all_diag = [], [], []
    reallocations, compile_time, wall_time, timed_steps, timed_time = 0, 0.0, 0.0, 0, 0.0
    sub, halvings = steps_per_frame, 0  # steps per frame now: the time step is dt * steps_per_frame / sub
    frame_index = start_frame
    stopped = False
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=round(total_frames * steps_per_frame * dt, 6), initial=round(start_frame * steps_per_frame * dt, 6),
                   unit="s(sim)", bar_format="{l_bar}{bar}| {n:.3f}/{total:.3f} s simulated [{elapsed}<{remaining}]{postfix}")
    try:
        while frame_index < total_frames:
            n = min(fpc, total_frames - frame_index)
            start = carry
            compiles = _first_call(run, start)
            t0 = time.perf_counter()
            new_carry, frames, diag = run(start, sub_params(sub), frame_steps(n, sub), adaptive_steps,
                                         adaptive_courant or 0.0)
            flags = int(new_carry.flags)
            elapsed = time.perf_counter() - t0
            if compiles:
                compile_time += elapsed  # compilation plus this chunk's steps
            else:
                wall_time += elapsed  # an overflowed chunk's time counts, its steps (re-run) do not
            if flags & NEIGHBOR_OVERFLOW:
                # Re-run the chunk from its saved start with a larger list (shapes change: recompiles).
                reallocations += 1
                occupancy = int(start.nbrs.idx.shape[1])
                grow = max(4, occupancy // 4)
                # at least a quarter longer than the list that overflowed: what overflowed may have come later
                # in the chunk than its start, or be the contacts' sub-list, whose width follows the list's
                fresh = int(search.allocate(start.state.position).idx.shape[1])
                nbrs = search.allocate(start.state.position, extra_capacity=max(grow, occupancy + grow - fresh))
                carry = dataclasses.replace(start, nbrs=nbrs)  # new shapes: the runner retraces
                if reallocations > 20:
                    raise SimulationError("the neighbour list kept overflowing after 20 reallocations; particles are "
                                          "clustering far beyond the lattice density - reduce dt")
                continue
            if flags and not flags & ~(COURANT | NONFINITE) and sub < most_steps:
                # Re-run the chunk from its saved start at half the time step (the same compiled chunk).
                sub, halvings = min(2 * sub, most_steps), halvings + 1
                carry = start
                continue
            if not compiles:
                timed_steps += int(new_carry.step) - int(start.step)
                timed_time += n * steps_per_frame * dt
            frames = {k: v[:n] for k, v in jax.device_get(frames).items()}  # frames past n are padding
            frame_dt_taken, frame_steps_taken = frames.pop("dt"), frames.pop("steps")
            diag = jax.tree.map(lambda v: v[:n], jax.device_get(diag))
            good = np.ones(n, bool)
            if flags:
                good = np.asarray(diag.flags) == 0
                good = np.cumprod(good).astype(bool)
            kept = {k: np.asarray(v)[good] for k, v in frames.items()}
            kept_diag = {f.name: np.asarray(getattr(diag, f.name))[good] for f in dataclasses.fields(diag)}
            kept_diag["dt"] = np.asarray(frame_dt_taken, np.float64)[good]  # the mean step of each frame
            kept_diag["steps"] = np.asarray(frame_steps_taken)[good]
            if writer is not None and good.any():
                writer.write(kept, kept_diag)
            frame_index += int(good.sum())
            all_times.append(kept["time"])
            all_diag.append(kept_diag)
            if keep_frames:
                all_frames.append({k: v for k, v in kept.items() if k != "time"})
            if flags:
                err = _error(flags, new_carry, start, frames, good, frame_dt_taken, frame_steps_taken, frame_index,
                             max_dt_halvings if sub > steps_per_frame else 0)
                err.result = _result(new_carry, all_times, all_frames, all_diag, keep_frames, wall_time,
                                     compile_time, reallocations, False, timed_steps, timed_time, halvings)
                raise err
            carry = new_carry
            if sub > steps_per_frame and adaptive_courant:
                sub = max(steps_per_frame, sub // 2)  # the cap doubles back; the adaptive step does the rest
            elif sub > steps_per_frame:
                # Lengthen the step towards the scene's as the flow allows: to where this chunk's
                # Courant number would have been 60 % of the limit, at most doubling it at once.
                courant = max(float(np.max(kept_diag["courant_max"])), 1e-12)
                sub = min(sub, max(steps_per_frame, (sub + 1) // 2, math.ceil(sub * courant / (0.6 * spec.courant_max))))
            if on_chunk is not None:
                on_chunk(carry, frame_index)
            if bar is not None:
                bar.n = round(frame_index * steps_per_frame * dt, 6)
                escaped = int(kept_diag["n_escaped"][-1]) if len(kept_diag["n_escaped"]) else 0
                bar.set_postfix_str(f"CG {float(np.mean(kept_diag['cg_iterations_mean'])):.0f} it, "
                                    f"max|u| {float(np.max(kept_diag['max_speed'])):.2f} m/s"
                                    + (f", dt {float(kept_diag['dt'][-1]):.3g} s"
                                       if len(kept_diag["dt"]) and kept_diag["dt"][-1] < dt * (1 - 1e-6) else "")
                                    + (f", {escaped} escaped" if escaped else ""))
                bar.refresh()
            if stop_when is not None and stop_when(carry.state, np.concatenate(all_times), _stack(all_diag)):
                stopped = True
                break
    finally:
        if bar is not None:
            bar.close()
    return _result(carry, all_times, all_frames, all_diag, keep_frames, wall_time, compile_time, reallocations,
                   stopped, timed_steps, timed_time, halvings)


def _result(carry, all_times, all_frames, all_diag, keep_frames, wall_time, compile_time, reallocations, stopped,
            timed_steps, timed_time, halvings):
    times = np.concatenate(all_times) if all_times else np.zeros(0)
    frames_out = None
    if keep_frames and all_frames:
        frames_out = {k: np.concatenate([f[k] for f in all_frames]) for k in all_frames[0]}
    return RunResult(state=jax.device_get(carry.state), times=times, frames=frames_out, diagnostics=_stack(all_diag),
                     n_steps=int(carry.step), wall_time=wall_time, compile_time=compile_time,
                     reallocations=reallocations, stopped_early=stopped, timed_steps=timed_steps,
                     timed_time=timed_time, dt_halvings=halvings)


def _stack(diags):
    if not diags:
        return {}
    return {k: np.concatenate([d[k] for d in diags]) for k in diags[0]}


def _error(flags, carry, start, frames, good, frame_dts, frame_steps, frames_written, halvings=0):
    """The :class:`SimulationError` of a chunk that raised ``flags``, run from ``start``; frame ``f`` took
    ``frame_steps[f]`` steps of ``frame_dts[f]``."""
    reasons = [msg for bit, msg in ERROR_MESSAGES.items() if flags & bit and bit != NEIGHBOR_OVERFLOW]
    step = int(carry.first_error_step)
    where = ""
    bad_frame = int(np.argmin(good)) if not good.all() else len(good) - 1
    steps_before = int(np.sum(frame_steps[:bad_frame]))
    dt = float(frame_dts[bad_frame])
    t = (float(start.state.time) + float(np.sum(np.asarray(frame_steps[:bad_frame]) * np.asarray(frame_dts[:bad_frame])))
         + (step - int(start.step) - steps_before) * dt)
    pos = np.asarray(frames["position"][bad_frame])
    vel = np.asarray(frames["velocity"][bad_frame])
    nonfinite = ~np.all(np.isfinite(pos), axis=1) | ~np.all(np.isfinite(vel), axis=1)
    if nonfinite.any():
        # The frozen state is the last good one: point at the fastest particle in it.
        last = np.asarray(carry.state.position)
        speed = np.linalg.norm(np.asarray(carry.state.velocity), axis=1)
        i = int(np.nanargmax(speed))
        where = f"; the fastest particle just before was {i} at {last[i].round(4).tolist()} ({speed[i]:.3g} m/s)"
    else:
        speed = np.linalg.norm(np.nan_to_num(vel), axis=1)
        i = int(np.argmax(speed))
        where = f"; the fastest particle was {i} at {pos[i].round(4).tolist()} ({speed[i]:.3g} m/s)"
    hint = " Reduce dt (or --dt), or check the scene for overlapping or escaping particles."
    if halvings:
        hint = (f" This was at dt = {dt:.4g} s, after {halvings} halving(s) of the scene's time step, the smallest "
                "max_dt_halvings allows; check the scene for overlapping or escaping particles.")
    return SimulationError(f"run stopped at t = {t:.5g} s (step {step}): {' and '.join(reasons)}{where}. "
                           f"{frames_written} good frame(s) were kept.{hint}", time=t, frames_written=frames_written)
