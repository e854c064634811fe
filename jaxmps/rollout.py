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
from .step import COURANT, ERROR_MESSAGES, NEIGHBOR_OVERFLOW, NONFINITE, StepDiagnostics, make_step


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


def _advance(step_fn, carry: Carry, params, n_steps):
    def body(c: Carry, _):
        state, nbrs, d = step_fn(c.state, c.nbrs, params)
        first = jnp.where((c.first_error_step < 0) & (d.flags != 0), c.step, c.first_error_step)
        # Once a bit is raised, freeze the state: later frames repeat the last good one.
        bad = c.flags != 0
        state = jax.tree.map(lambda new, old: jnp.where(bad, old, new), state, c.state)
        return Carry(state, nbrs, c.flags | d.flags, c.step + 1, first), d

    return jax.lax.scan(body, carry, None, length=n_steps)


def _summarise(d: StepDiagnostics) -> FrameDiagnostics:
    return FrameDiagnostics(
        cg_iterations_mean=jnp.mean(d.cg_iterations.astype(jnp.float32)),
        cg_iterations_max=jnp.max(d.cg_iterations),
        cg_residual_max=jnp.max(d.cg_residual),
        max_speed=jnp.max(d.max_speed),
        courant_max=jnp.max(d.courant),
        max_pressure=jnp.max(d.max_pressure),
        n_surface=d.n_surface[-1],
        flags=jnp.bitwise_or.reduce(d.flags),
        n_escaped=d.n_escaped[-1],
    )


def make_chunk_runner(spec, search: NeighborSearch, steps_per_frame: int, frames_per_chunk: int) -> Callable:
    """``run(carry, params) -> (carry, frames, FrameDiagnostics)``, jitted.

    ``frames`` holds ``position [F, n, dim]``, ``velocity [F, n, dim]``,
    ``pressure [F, n]`` and ``time [F]`` after every ``steps_per_frame`` steps.
    """
    step_fn = make_step(spec, search)

    def run(carry: Carry, params):
        def frame(c, _):
            c, d = _advance(step_fn, c, params, steps_per_frame)
            s = c.state
            out = dict(position=s.position, velocity=s.velocity, pressure=s.pressure, time=s.time)
            return c, (out, _summarise(d))

        carry, (frames, diag) = jax.lax.scan(frame, carry, None, length=frames_per_chunk)
        return carry, frames, diag

    return jax.jit(run)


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
    Member ``i`` of the group ``g`` is batch member ``i * groups + g``, so a batch sharded in
    contiguous blocks over the devices keeps each group's members spread over all of them.
    """

    def run(batch):
        size = jax.tree.leaves(batch)[0].shape[0]
        if width is None or width >= size:
            return run_group(batch)
        groups = size // width

        def to_groups(x):
            return jnp.swapaxes(x.reshape((width, groups) + x.shape[1:]), 0, 1)

        def from_groups(x):
            return jnp.swapaxes(x, 0, 1).reshape((size,) + x.shape[2:])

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


@functools.lru_cache(maxsize=32)
def _cached_search(spec, capacity_multiplier: float) -> NeighborSearch:
    # One search per (spec, head-room): its functions are static fields of every list it allocates,
    # so reusing it lets a second run of the same scene reuse the compiled chunks.
    return make_neighbor_search(spec, capacity_multiplier)


@functools.lru_cache(maxsize=64)
def _cached_runner(spec, capacity_multiplier: float, steps_per_frame: int, frames_per_chunk: int) -> Callable:
    return make_chunk_runner(spec, _cached_search(spec, capacity_multiplier), steps_per_frame, frames_per_chunk)


def _chunking(total_frames: int, target: int) -> int:
    target = max(1, min(target, total_frames))
    for size in range(target, max(1, target // 2) - 1, -1):
        if total_frames % size == 0:
            return size
    return target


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
        compile_time: seconds of the chunks that compiled first (the first chunk, a shorter last
            chunk, a chunk re-run after a neighbour reallocation): compilation plus their steps.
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


def simulate(scene, t_end: float, frame_dt: float | None = None, *, frames_per_chunk: int = 10, writer=None,
             progress: bool = True, keep_frames: bool = True, stop_when: Callable | None = None,
             start_carry: Carry | None = None, start_frame: int = 0, on_chunk: Callable | None = None,
             capacity_multiplier: float = 1.3, max_dt_halvings: int = 0) -> RunResult:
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
            frames stay ``frame_dt`` apart), down to ``dt / 2**max_dt_halvings``; after a
            chunk whose Courant number stayed under 40 % of ``spec.courant_max`` the step
            doubles again, never above the scene's ``dt``. 0 (default): a fixed time step.
            Each time step compiles its own chunk once. The time step of every frame is
            in ``diagnostics["dt"]``.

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
    if not (isinstance(max_dt_halvings, int) and 0 <= max_dt_halvings <= 16):
        raise ValueError(f"max_dt_halvings={max_dt_halvings!r}: must be an integer in [0, 16] (0: a fixed time step)")
    steps_per_frame = max(1, int(round(frame_dt / dt)))
    total_frames = max(1, int(math.ceil(t_end / (steps_per_frame * dt) - 1e-9)))
    fpc = _chunking(total_frames - start_frame, frames_per_chunk) if total_frames > start_frame else 1

    search = _cached_search(spec, capacity_multiplier)
    state = scene.state if start_carry is None else start_carry.state
    def runner(n, level):
        return _cached_runner(spec, capacity_multiplier, steps_per_frame << level, n)

    def level_params(level):
        return params if level == 0 else params.replace(dt=params.dt / 2**level)

    if start_carry is None:
        carry = init_carry(state, search.allocate(state.position))
    else:
        carry = start_carry
    all_times, all_frames, all_diag = [], [], []
    reallocations, compile_time, wall_time, timed_steps, timed_time = 0, 0.0, 0.0, 0, 0.0
    level, halvings = 0, 0  # the time step is dt / 2**level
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
            run = runner(n, level)
            start = carry
            compiles = _first_call(run, start)
            t0 = time.perf_counter()
            new_carry, frames, diag = run(start, level_params(level))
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
                nbrs = search.allocate(start.state.position, extra_capacity=max(4, occupancy // 4))
                carry = dataclasses.replace(start, nbrs=nbrs)  # new shapes: the runner retraces
                if reallocations > 20:
                    raise SimulationError("the neighbour list kept overflowing after 20 reallocations; particles are "
                                          "clustering far beyond the lattice density - reduce dt")
                continue
            if flags and not flags & ~(COURANT | NONFINITE) and level < max_dt_halvings:
                # Re-run the chunk from its saved start at half the time step (a new chunk shape).
                level, halvings = level + 1, halvings + 1
                carry = start
                continue
            if not compiles:
                timed_steps += int(new_carry.step) - int(start.step)
                timed_time += n * steps_per_frame * dt
            frames = jax.device_get(frames)
            diag = jax.device_get(diag)
            good = np.ones(n, bool)
            if flags:
                good = np.asarray(diag.flags) == 0
                good = np.cumprod(good).astype(bool)
            kept = {k: np.asarray(v)[good] for k, v in frames.items()}
            kept_diag = {f.name: np.asarray(getattr(diag, f.name))[good] for f in dataclasses.fields(diag)}
            kept_diag["dt"] = np.full(int(good.sum()), dt / 2**level)
            if writer is not None and good.any():
                writer.write(kept, kept_diag)
            frame_index += int(good.sum())
            all_times.append(kept["time"])
            all_diag.append(kept_diag)
            if keep_frames:
                all_frames.append({k: v for k, v in kept.items() if k != "time"})
            if flags:
                err = _error(flags, new_carry, start, frames, good, dt / 2**level, frame_index, level)
                err.result = _result(new_carry, all_times, all_frames, all_diag, keep_frames, wall_time,
                                     compile_time, reallocations, False, timed_steps, timed_time, halvings)
                raise err
            carry = new_carry
            if level > 0 and float(np.max(kept_diag["courant_max"])) <= 0.4 * spec.courant_max:
                level -= 1  # doubling the step keeps this chunk's Courant number under 80 % of the limit
            if on_chunk is not None:
                on_chunk(carry, frame_index)
            if bar is not None:
                bar.n = round(frame_index * steps_per_frame * dt, 6)
                escaped = int(kept_diag["n_escaped"][-1]) if len(kept_diag["n_escaped"]) else 0
                bar.set_postfix_str(f"CG {float(np.mean(kept_diag['cg_iterations_mean'])):.0f} it, "
                                    f"max|u| {float(np.max(kept_diag['max_speed'])):.2f} m/s"
                                    + (f", dt/{2**level}" if level else "")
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


def _error(flags, carry, start, frames, good, dt, frames_written, level=0):
    """The :class:`SimulationError` of a chunk that raised ``flags``, run from ``start`` at time step ``dt``."""
    reasons = [msg for bit, msg in ERROR_MESSAGES.items() if flags & bit and bit != NEIGHBOR_OVERFLOW]
    step = int(carry.first_error_step)
    t = float(start.state.time) + (step - int(start.step)) * dt
    where = ""
    bad_frame = int(np.argmin(good)) if not good.all() else len(good) - 1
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
    if level:
        hint = (f" This was at dt = {dt:.4g} s, after {level} halving(s) of the scene's time step (max_dt_halvings);"
                " check the scene for overlapping or escaping particles.")
    return SimulationError(f"run stopped at t = {t:.5g} s (step {step}): {' and '.join(reasons)}{where}. "
                           f"{frames_written} good frame(s) were kept.{hint}", time=t, frames_written=frames_written)
