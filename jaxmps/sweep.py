"""Parameter sweeps: many parameter sets of one scene as one vmapped, sharded rollout.

>>> table = jaxmps.sweep("dam-break", {"nu": [1e-6, 1e-3, 1e-2]}, t_end=0.2, l0=0.02)

Only traced parameters (:class:`~jaxmps.params.Params` fields except ``dt``, which
sets the number of steps) can vary within a sweep: they are stacked into a
batch axis and the rollout is ``vmap``-ped over it, so the whole batch runs as
one compiled program. The batch axis is sharded over every available device
with a ``jax.sharding`` mesh, so the same call uses one CPU, several GPUs, or a
multi-host setup (every process making the same call after ``jax.distributed.initialize``;
results are all-gathered, so each process returns every member, and process 0 writes the
files) without code changes.

Members share one neighbour-list capacity; when any member overflows, the list
is reallocated larger for the whole batch and the batch is re-run. By default
every member runs to ``t_end``; with ``settle_speed`` each member stops once at
rest (members one after another each at their own time; a lockstep group when
its last member stops).

Each device runs its own block of the batch (``shard_map``): members are
independent, so the devices never wait for each other. Within a device, on
CPUs the members run one after another inside the compiled program (``lax.map``,
see :func:`jaxmps.rollout.default_vmap_width`): there a wide ``vmap`` is slower
than a loop; elsewhere the device's whole block is ``vmap``-ped.

A CPU is one JAX device unless told otherwise: ``jaxmps sweep`` starts JAX with
one host device per usable core (``--host-devices``); from Python, set
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` in the environment before
importing jaxmps (importing jax-md starts the JAX backend). On 2 cores that runs a sweep at
1.5-1.7x a serial loop's throughput, and vmapped in lockstep groups of 2 per device
(``vmap_width=4``) at 1.1-1.6x (``benchmarks/sweep_throughput.py``). Members run in
parameter order, so a lockstep group holds neighbouring parameter sets.
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import math
from collections.abc import Mapping
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from . import observables as obs
from .neighbors import make_neighbor_search
from .params import Params, check_parameter
from .rollout import (batch_mesh, default_vmap_width, make_batch_runner, make_rollout, make_settling_rollout,
                      shard_over_batch)
from .scenes import build_scene
from .step import NEIGHBOR_OVERFLOW

SWEEPABLE = ("rho", "nu", "mu", "c_w", "c_x")


def final_observables(scene, position, velocity) -> dict:
    """Observables of one member's final state (host numpy), named as in ``summary.json``."""
    kind = np.asarray(scene.state.kind)
    l0 = scene.spec.l0
    moving = obs.moving_mask(kind)
    # a fluid has no pile: its members skip the angle's fit
    out = obs.deposit_observables(position, kind, l0, angle=scene.spec.has_solid)
    out["max_speed_final"] = float(np.linalg.norm(velocity[moving], axis=-1).max())
    if "tank_size" in scene.info:
        out["surge_front_final_m"] = float(obs.surge_front(position, kind, l0, x_max=scene.info["tank_size"][0]))
    return out


def parse_grid(text: str) -> tuple[str, list[float]]:
    """``"mu=0.1:0.8:8"`` (start:stop:count) or ``"c_w=0.5,0.65,0.8"`` → ``(name, values)``."""
    if "=" not in text:
        raise ValueError(f"--grid {text!r}: write name=start:stop:count or name=v1,v2,...")
    name, spec = text.split("=", 1)
    name = name.strip()
    try:
        if ":" in spec:
            start, stop, count = spec.split(":")
            count = int(count)
            if count < 1:
                raise ValueError
            values = np.linspace(float(start), float(stop), count).tolist()
        else:
            values = [float(v) for v in spec.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"--grid {text!r}: values must be start:stop:count (count >= 1) or a comma list of "
                         f"numbers") from None
    if not values:
        raise ValueError(f"--grid {text!r}: no values")
    return name, values


def _members(grid_or_samples) -> tuple[list[str], list[dict]]:
    """``{name: [values]}`` (every combination) or ``[{name: value}, ...]`` (one member each) →
    ``(names, members)``."""
    if isinstance(grid_or_samples, Mapping):
        names = list(grid_or_samples)
        members = [dict(zip(names, combo)) for combo in itertools.product(*(grid_or_samples[n] for n in names))]
    else:
        members = [dict(m) for m in grid_or_samples]
        names = list(members[0]) if members else []
        for i, m in enumerate(members):
            if set(m) != set(names):
                raise ValueError(f"sample {i} sets {sorted(m)}, sample 0 sets {sorted(names)}: every sample must "
                                 f"give the same parameters")
    if not members:
        raise ValueError("the sweep has no members: give at least one value for each parameter")
    for name in names:
        if name not in SWEEPABLE:
            raise ValueError(f"cannot sweep {name!r}: only the traced parameters {SWEEPABLE} vary inside one compiled "
                             f"batch (geometry, l0 and dt change the program; run separate sweeps for those)")
    members = [{n: float(m[n]) for n in names} for m in members]
    for i, member in enumerate(members):  # here, not as a NaN row after the batch has run
        for name, value in member.items():
            try:
                check_parameter(name, value)
            except ValueError as e:
                raise ValueError(f"sweep member {i} {member}: {e}") from None
    return names, members


MEMORY_FRACTION = 0.5  # of a device's free memory that one compiled batch may use
SETTLE_CHECK_S = 0.05  # simulated time between a settling sweep's rest checks (s)


def available_bytes_per_device(devices) -> int | None:
    """Free memory of each device (bytes): the accelerator's own, or on CPUs the host's available
    memory shared by its host devices; None where it cannot be read."""
    stats = devices[0].memory_stats() if hasattr(devices[0], "memory_stats") else None
    if stats and "bytes_limit" in stats:
        return int(stats["bytes_limit"] - stats.get("bytes_in_use", 0))
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024 // len(devices)
    except OSError:
        pass
    return None


def compiled_bytes(compiled) -> int | None:
    """Memory one device needs to run ``compiled`` (temporaries, arguments, outputs), from XLA's own
    analysis; None where the backend gives none."""
    try:
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 - not every backend implements it
        return None
    if m is None:
        return None
    return int(m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes)


def fetch(tree):
    """Host numpy copies of a pytree of arrays, on every process.

    With several processes (``jax.distributed``) an output sharded over the batch lies partly on
    other hosts' devices: it is all-gathered first, so every process sees every member.
    """
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        tree = multihost_utils.process_allgather(tree, tiled=True)
    return jax.tree.map(np.asarray, tree)


def _batched_params(base: Params, members: list[dict]) -> Params:
    fields = {}
    for f in dataclasses.fields(Params):
        value = getattr(base, f.name)
        stacked = [jnp.asarray(m.get(f.name, value), value.dtype) for m in members]
        fields[f.name] = jnp.stack([jnp.broadcast_to(v, value.shape) for v in stacked])
    return Params(**fields)


def batch_runner(spec, search, n_steps: int, state, nbrs, width: int, settle: tuple | None = None):
    """``run(params [size, ...]) -> (final, flags)`` in groups of ``width`` lockstep members (jit it).

    ``settle=(check_every, speed)``: each member stops once at rest
    (:func:`jaxmps.rollout.make_settling_rollout`), and ``run`` returns ``(final, flags, steps)``.
    """

    def make_member(axis_name):
        if settle is None:
            rollout = make_rollout(spec, search, n_steps, axis_name=axis_name)
        else:
            rollout = make_settling_rollout(spec, search, n_steps, settle[0], settle[1], axis_name=axis_name)
        return lambda p: rollout(state, nbrs, p)

    return make_batch_runner(make_member, width)


def sharded_batch_runner(spec, search, n_steps: int, state, nbrs, width: int, mesh: Mesh,
                         settle: tuple | None = None):
    """:func:`batch_runner` with the batch split over ``mesh``'s ``"batch"`` axis (jit it).

    Each device runs its own block of ``size / devices`` members (``shard_map``), in groups of
    ``width / devices`` lockstep members. Members are independent, so the devices never talk
    to each other: one rebuild decision per group within a device, each device's CG loop ending
    with its own slowest member. Under a plain ``jit`` of the vmapped batch sharded over the
    devices, every step's rebuild decision and every CG iteration's convergence test became a
    collective across them; on 2 CPU host devices that made a sweep of 8 members 0.75x a
    serial loop, this 1.5-1.7x (``benchmarks/sweep_throughput.py``).
    """
    local = batch_runner(spec, search, n_steps, state, nbrs, max(1, width // mesh.size), settle)
    return shard_over_batch(local, mesh)


def sweep(scene_name: str, grid, t_end: float, *, observables=None, out_dir=None, batch_size: int | None = None,
          shard: bool = True, vmap_width: int | None | str = "auto", settle_speed: float | None = None,
          **scene_options) -> list[dict]:
    """Runs every member of ``grid`` (scene ``scene_name``) to ``t_end``.

    Args:
        scene_name: a registered scene.
        grid: ``{parameter: [values]}`` (every combination is one member) or samples
            ``[{parameter: value}, ...]`` (each one member, e.g. drawn at random).
        t_end: simulated time of every member (s).
        observables: names of the final-state observables to report (see
            :func:`final_observables`); default all of them.
        out_dir: if given, writes ``sweep.csv`` (a row per member: a column per parameter and
            per observable) and ``sweep.h5`` (the same columns as datasets), and
            resumes: members already in ``sweep.csv`` are not run again.
        batch_size: members per compiled batch (default: all, rounded up to the device count).
            Either way a batch whose compiled program needs more than ``MEMORY_FRACTION`` of a
            device's free memory (XLA's own memory analysis) is halved until it fits.
        shard: shard each batch over all devices along the batch axis.
        vmap_width: members stepped in lockstep under ``vmap``; a batch runs as ``lax.map`` over
            groups of this many (a multiple of the device count). ``None``: the whole batch at
            once; ``"auto"`` (default): :func:`default_vmap_width` (one member per device on
            CPUs, where a wide vmap is slower than a loop; the whole batch on GPUs).
        settle_speed: with a speed (m/s), each member stops once every moving particle has been
            slower than it at three checks in a row, ``SETTLE_CHECK_S`` apart, instead of running
            to ``t_end``; the column ``settled_at_s`` gives when it stopped, at the third quiet check
            (NaN: not at rest by ``t_end``).
            Members one after another (the CPU default) each stop at their own time; a
            lockstep group runs until its last member stops.
        **scene_options: options of the scene (``l0``, geometry, spec settings, base parameters).

    Returns:
        A list of dicts, one per member: its parameters and observables.
    """
    if not (math.isfinite(t_end) and t_end > 0):
        raise ValueError(f"t_end={t_end!r} s: must be a positive finite time")
    if settle_speed is not None and not (math.isfinite(settle_speed) and settle_speed > 0):
        raise ValueError(f"settle_speed={settle_speed!r} m/s: give a positive speed below which a member is at "
                         f"rest (e.g. 1e-3), or None to run every member to t_end")
    scene = build_scene(scene_name, **scene_options)
    names, members = _members(grid)
    if observables is not None:
        known = list(final_observables(scene, np.asarray(scene.state.position), np.asarray(scene.state.velocity)))
        unknown = [o for o in observables if o not in known]
        if unknown:
            raise ValueError(f"observables {unknown}: not reported for scene {scene_name!r}; choose from {known}")
    done: list[dict] = []
    csv_path = Path(out_dir) / "sweep.csv" if out_dir else None
    if out_dir and jax.process_index() == 0:  # the one process that writes (see below) makes its folder now
        from .io import prepare_output_folder  # h5py only where outputs are written

        prepare_output_folder(out_dir)
    if csv_path is not None and csv_path.exists():
        with open(csv_path) as fh:
            done = [{k: float(v) for k, v in row.items()} for row in csv.DictReader(fh)]
    key = lambda m: tuple(round(float(m[n]), 12) for n in names)  # noqa: E731
    finished = {key(d) for d in done}
    # in parameter order, so that a batch's lockstep groups (and each device's block) hold
    # neighbouring parameter sets: they take the most similar CG counts and neighbour rebuilds
    todo = sorted((m for m in members if key(m) not in finished), key=key)
    grid_order = {key(m): i for i, m in enumerate(members)}
    n_steps = max(1, int(round(t_end / float(scene.params.dt))))
    search = make_neighbor_search(scene.spec)
    # a batch smaller than the devices runs on one: padding it would only slow its members down
    n_dev = len(jax.devices()) if shard and len(todo) >= len(jax.devices()) else 1
    size = batch_size or len(todo) or 1
    size = int(math.ceil(size / n_dev) * n_dev)
    width = default_vmap_width(n_dev) if vmap_width == "auto" else vmap_width
    width = size if width is None else int(width)
    if width < 1 or width % n_dev or size % width:
        if vmap_width != "auto":
            raise ValueError(f"vmap_width={vmap_width!r}: must be a positive multiple of the device count ({n_dev}) "
                             f"that divides the batch size ({size}); or None for the whole batch")
        width = size
    mesh = batch_mesh() if n_dev > 1 else None
    dt = float(scene.params.dt)
    settle = None if settle_speed is None else (max(1, int(round(SETTLE_CHECK_S / dt))), float(settle_speed))

    def put(batch):
        padded = batch + [batch[-1]] * (size - len(batch))  # pad to the batch size
        params = _batched_params(scene.params, padded)
        return params if mesh is None else jax.device_put(params, NamedSharding(mesh, PartitionSpec("batch")))

    def compile_batch(nbrs, params):
        if mesh is None:
            runner = batch_runner(scene.spec, search, n_steps, scene.state, nbrs, width, settle)
        else:
            runner = sharded_batch_runner(scene.spec, search, n_steps, scene.state, nbrs, width, mesh, settle)
        return jax.jit(runner).lower(params).compile()

    # this process's own devices: another host's cannot be asked (the batch is split evenly anyway)
    local = [d for d in jax.devices()[:n_dev] if d.process_index == jax.process_index()] or jax.local_devices()
    extra, run, free = 8, None, available_bytes_per_device(local)
    results = list(done)
    while todo:
        batch = todo[:size]
        params = put(batch)
        if run is None:
            nbrs = search.allocate(scene.state.position, extra_capacity=extra)
            run = compile_batch(nbrs, params)
            need = compiled_bytes(run)
            if need is not None and free is not None and need > MEMORY_FRACTION * free and size > n_dev:
                # lockstep members multiply the memory (each device's whole block under vmap): halve the batch
                size = max(n_dev, size // 2 // n_dev * n_dev)
                width = min(width, size)
                while size % width:
                    width -= n_dev
                run = None
                continue
        final, flags, *steps = fetch(run(params))
        if np.any(flags & NEIGHBOR_OVERFLOW):
            extra += max(8, nbrs.idx.shape[1] // 4)
            run = None  # reallocate larger and re-run this batch
            continue
        todo = todo[len(batch):]
        pos, vel = final.position, final.velocity
        for i, member in enumerate(batch):
            values = final_observables(scene, pos[i], vel[i])
            if observables is not None:
                values = {o: values[o] for o in observables}
            if settle is not None:
                taken = int(steps[0][i])
                values["settled_at_s"] = taken * dt if taken < n_steps else float("nan")
            results.append(dict(member, **values, flags=int(flags[i])))
        results.sort(key=lambda r: grid_order.get(key(r), len(members)))  # rows in the order they were given
        if out_dir is not None and jax.process_index() == 0:  # one writer when several processes run the sweep
            _write(out_dir, grid, results, scene, n_dev, size)
    return results


def _write(out_dir, grid, rows, scene, n_devices: int = 1, batch_size: int | None = None):
    import h5py

    from .io import _dumps, atomic_file

    out = Path(out_dir)
    columns = list(rows[0].keys())
    with atomic_file(out / "sweep.csv") as tmp, open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=columns)
        w.writeheader()
        w.writerows(rows)
    with atomic_file(out / "sweep.h5") as tmp, h5py.File(tmp, "w") as f:
        for c in columns:
            f[c] = np.asarray([r[c] for r in rows], float)
        f.attrs["scene"] = scene.name
        # the scene every member was built from, before its own parameters (as in trajectory.h5)
        f.attrs["spec"] = _dumps(dataclasses.asdict(scene.spec))
        f.attrs["params"] = _dumps(scene.params.as_dict())
        f.attrs["info"] = _dumps(scene.info)
        if isinstance(grid, Mapping):
            f.attrs["grid"] = str({k: list(v) for k, v in grid.items()})
        else:
            f.attrs["samples"] = len(grid)
        f.attrs["devices"] = n_devices
        f.attrs["batch_size"] = batch_size or len(rows)
        f.attrs["platform"] = jax.default_backend()


def plot_sweep(out_dir, rows: list[dict], parameters: list[str], observable: str | None = None) -> Path:
    """``sweep.png``: an observable against the first parameter, one line per value of the second
    (``tan θ = μ`` drawn for reference when plotting a repose angle against ``mu``), and beside it
    a heatmap over the first two parameters when the members fill their grid. Members that do not
    (samples) are drawn as points, coloured by the second parameter."""
    from matplotlib.figure import Figure

    columns = [c for c in rows[0] if c not in parameters and c != "flags"]
    if observable is None:
        observable = next((c for c in ("repose_angle_deg", "runout_m") if c in columns), columns[0])
    first = parameters[0]
    second = parameters[1] if len(parameters) > 1 else None
    xs = sorted({r[first] for r in rows})
    ys = sorted({r[second] for r in rows}) if second else [None]
    full_grid = second is not None and len(rows) == len(xs) * len(ys) and len(xs) > 1 and len(ys) > 1
    lines = second is None or full_grid or len(ys) <= 8
    fig = Figure(figsize=(11, 4) if full_grid else (6, 4))
    axes = fig.subplots(1, 2 if full_grid else 1, squeeze=False)[0]
    ax = axes[0]
    if lines:
        for g in ys:
            sel = sorted((r for r in rows if g is None or r[second] == g), key=lambda r: r[first])
            label = None if g is None else f"{second} = {g:g}"
            ax.plot([r[first] for r in sel], [r[observable] for r in sel], "o-", label=label)
    else:
        points = ax.scatter([r[first] for r in rows], [r[observable] for r in rows], c=[r[second] for r in rows])
        fig.colorbar(points, ax=ax, label=second)
    if observable == "repose_angle_deg" and first == "mu":
        mu = np.linspace(min(xs), max(xs), 50)
        ax.plot(mu, np.degrees(np.arctan(mu)), "k--", label="tan θ = μ (Glover 1995)")
    ax.set_xlabel(first)
    ax.set_ylabel(observable)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    if full_grid:
        table = np.full((len(ys), len(xs)), np.nan)
        for r in rows:
            table[ys.index(r[second]), xs.index(r[first])] = r[observable]
        heat = axes[1]
        image = heat.imshow(table, origin="lower", aspect="auto", cmap="viridis")
        heat.set_xticks(range(len(xs)), [f"{x:.3g}" for x in xs], rotation=45)
        heat.set_yticks(range(len(ys)), [f"{y:.3g}" for y in ys])
        heat.set_xlabel(first)
        heat.set_ylabel(second)
        fig.colorbar(image, ax=heat, label=observable)
    path = Path(out_dir) / "sweep.png"
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return path
