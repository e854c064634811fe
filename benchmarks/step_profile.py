"""Where the dam-break step's time goes: wall time per step, the neighbour rebuild's share, and the
share of each stage (XLA profiler, by the step's named scopes).

    python benchmarks/step_profile.py            # about 2 min on 2 cores

The paper's dam break (l0 = 5 mm, 3,032 particles) run to ``--t-start`` (0.12 s: the surge is
developed, so lists are rebuilt as often as in the run), then 100 steps timed in one compiled scan
(fastest of ``--repeats``): as the solver runs them, and with the neighbour list frozen at its state
(no rebuild; the motion is then wrong, only its cost counts). Their difference is the rebuilds' cost.
One more run under ``jax.profiler`` adds the time of every compiled operation to the named scope it
was traced in (``neighbor_list``, ``pair_geometry``, ``collision``, ``pressure`` with its ``cg`` loop,
``multigrid_setup`` and ``viscosity``, ``projection``, ``shifting``, ...). The profiler adds a cost
per operation, so only these shares are reported, not its times.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import re
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

STAGES = ("neighbor_list", "pair_geometry", "collision", "cg", "multigrid_setup", "viscosity", "pressure",
          "projection", "shifting", "friction", "hard_core")


def _scope_of_ops(hlo_text: str) -> dict[str, str]:
    """``{op name: the op_name metadata of it or of its fused computation's root}`` from compiled HLO text."""
    own, calls, root, current = {}, {}, {}, None
    for line in hlo_text.splitlines():
        header = re.match(r"%?([\w.\-]+) .*\{\s*$", line)
        if header and "=" not in line.split("{")[0]:
            current = header.group(1)
        m = re.match(r"\s*(ROOT )?%?([\w.\-]+) = .*?metadata=\{[^}]*op_name=\"([^\"]+)\"", line)
        if m:
            own.setdefault(m.group(2), m.group(3))
            if m.group(1) and current:
                root[current] = m.group(3)
        c = re.match(r"\s*(?:ROOT )?%?([\w.\-]+) = .* calls=%?([\w.\-]+)", line)
        if c:
            calls[c.group(1)] = c.group(2)
    return {op: own.get(op) or root.get(calls.get(op, ""), "") for op in set(own) | set(calls)}


def _stage(scope: str) -> str:
    """The innermost of :data:`STAGES` in an op's scope path ('other' when none)."""
    parts = scope.split("/")
    for part in reversed(parts):
        if part in STAGES:
            return part
    return "other"


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--l0", type=float, default=0.005)
    ap.add_argument("--t-start", type=float, default=0.12)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--name", default="step_profile")
    args = ap.parse_args()

    import jax
    import jax.numpy as jnp

    import jaxmps
    from jaxmps.neighbors import NeighborSearch, make_neighbor_search
    from jaxmps.step import make_step

    scene = jaxmps.build_scene("dam-break", l0=args.l0)
    state = jax.device_put(jaxmps.simulate(scene, t_end=args.t_start, progress=False, keep_frames=False).state)
    spec, params = scene.spec, scene.params
    search = make_neighbor_search(spec)
    nbrs = search.allocate(state.position)
    frozen = NeighborSearch(allocate=search.allocate, update=lambda position, nbrs, axis_name=None: nbrs)

    def scan_of(step_search):
        step = make_step(spec, step_search)

        def run(state, nbrs):
            def body(carry, _):
                s, nb = carry
                reference = nb.reference_position
                s, nb, d = step(s, nb, params)
                return (s, nb), (d.cg_iterations, jnp.any(nb.reference_position != reference))
            (s, nb), (iterations, rebuilt) = jax.lax.scan(body, (state, nbrs), None, length=args.steps)
            return s, iterations, rebuilt
        # compiled once, ahead of time: the same executable is timed and its HLO text read for the scopes
        return jax.jit(run).lower(state, nbrs).compile()

    def best_of(run):
        out = run(state, nbrs)
        jax.block_until_ready(out)
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            out = run(state, nbrs)
            jax.block_until_ready(out)
            times.append(time.perf_counter() - t0)
        return 1e3 * min(times) / args.steps, 1e3 * float(np.median(times)) / args.steps, out

    as_run, frozen_run = scan_of(search), scan_of(frozen)
    ms, ms_median, (_, iterations, rebuilt) = best_of(as_run)
    ms_frozen, ms_frozen_median, _ = best_of(frozen_run)

    scopes = _scope_of_ops(as_run.as_text())
    with tempfile.TemporaryDirectory() as trace_dir:
        jax.block_until_ready(as_run(state, nbrs))
        jax.profiler.start_trace(trace_dir)
        jax.block_until_ready(as_run(state, nbrs))
        jax.profiler.stop_trace()
        trace = sorted(glob.glob(f"{trace_dir}/**/*.trace.json.gz", recursive=True))[-1]
        events = json.load(gzip.open(trace))["traceEvents"]
    per_stage = collections.Counter()
    for e in events:
        op = e.get("args", {}).get("hlo_op") if e.get("ph") == "X" else None
        if op is None or op.startswith(("while", "conditional", "call")):
            continue  # containers: their bodies' operations are counted themselves
        per_stage[_stage(scopes.get(op, ""))] += e["dur"]
    total = sum(per_stage.values())
    shares = {stage: per_stage[stage] / total for stage in sorted(per_stage, key=per_stage.get, reverse=True)}

    rows = [["step as run", round(ms, 2), round(ms_median, 2), f"{int(np.sum(rebuilt))} / {args.steps}"],
            ["list frozen (no rebuild)", round(ms_frozen, 2), round(ms_frozen_median, 2), "0"],
            ["rebuilds' cost per step", round(ms - ms_frozen, 2), round(ms_median - ms_frozen_median, 2), ""]]
    rows += [[f"share: {stage}", f"{100 * share:.1f} %", "", ""] for stage, share in shares.items()]
    n = int(state.position.shape[0])
    notes = (f"Dam break at l0 = {args.l0} m ({n} particles, list width {int(nbrs.idx.shape[1])}), "
             f"{args.steps} steps from t = {args.t_start} s in one compiled scan, fastest and median of "
             f"{args.repeats}; CG {float(np.mean(iterations)):.1f} iterations a step. Shares: XLA profiler time "
             "of every compiled operation by the innermost named scope it was traced in ('pressure' is the "
             "assembly outside its 'cg' loop, 'multigrid_setup' and 'viscosity'; 'other' the explicit "
             "prediction, escape and diagnostics). `python benchmarks/step_profile.py`.")
    common.write(args.name, dict(l0=args.l0, particles=n, list_width=int(nbrs.idx.shape[1]),
                                 ms_per_step=ms, ms_per_step_median=ms_median, ms_per_step_frozen=ms_frozen,
                                 ms_per_step_frozen_median=ms_frozen_median, rebuild_steps=int(np.sum(rebuilt)),
                                 steps=args.steps, cg_iterations_mean=float(np.mean(iterations)), shares=shares),
                 ["", "ms / step (fastest)", "ms / step (median)", "steps with a rebuild"], rows, notes)


if __name__ == "__main__":
    main()
