"""The pairwise friction's sweeps over the contacts alone against over the whole neighbour list.

    python benchmarks/contact_sublist.py [--rounds 5] [--steps 100]

The coulomb model (the default for solids) solves its contacts by 60 projected Jacobi sweeps per
step. Its contacts (solid pairs within the number-density radius 2.1 l0) are about a third of the
list's slots (the list covers 3.1 l0 plus the skin), so the step moves them to the front of each row
and sweeps a sub-list as wide as the list times the contact radius's share of its volume, with 30 %
head-room (``jaxmps.neighbors.compact_slots``, ``jaxmps.step.CONTACT_HEADROOM``). This script times a
rollout of ``--steps`` steps both ways in one process: the sub-list as the step builds it, and the
sub-list widened to the whole list (``CONTACT_HEADROOM`` large, so the sweeps run over every slot as
before; the sort that picks the contacts stays, so the row slightly understates the gain). Two
scenes: the test suite's repose heap (0.12 m column, l0 = 1 cm, μ = 0.4) after 2 s of settling,
and the paper's solid dam break (l0 = 5 mm, 3,032 particles) from rest. Rounds interleave the two
ways; medians and ranges of the time per step, and the largest position difference between the two
after the steps (round-off: the sums run over the same pairs in another order).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

WIDE = 1e6  # CONTACT_HEADROOM that makes the sub-list as wide as the list


def scenes():
    import jaxmps
    from jaxmps.rollout import simulate

    heap = jaxmps.build_scene("repose", l0=0.01, width=0.12, height=0.12, floor_length=0.8, mu=0.4)
    settled = simulate(heap, t_end=2.0, frame_dt=0.5, progress=False).state
    dam = jaxmps.build_scene("dam-break", material="solid", l0=0.005, mu=0.4)
    return {"repose heap, l0 = 1 cm, settled 2 s": (heap, settled), "solid dam break, l0 = 5 mm, from rest":
            (dam, dam.state)}


def build(scene, state, headroom, steps):
    """``(call, compile seconds, final positions, list width)`` of a rollout traced at ``headroom``."""
    import jax

    import jaxmps.step as step_module
    from jaxmps.neighbors import make_neighbor_search
    from jaxmps.rollout import make_rollout

    old = step_module.CONTACT_HEADROOM
    step_module.CONTACT_HEADROOM = headroom  # read when the step is traced: at the first call below
    try:
        search = make_neighbor_search(scene.spec)
        rollout = jax.jit(make_rollout(scene.spec, search, n_steps=steps))
        nbrs = search.allocate(state.position, extra_capacity=8)
        t0 = time.perf_counter()
        out = jax.block_until_ready(rollout(state, nbrs, scene.params))
        compile_s = time.perf_counter() - t0
    finally:
        step_module.CONTACT_HEADROOM = old
    return (lambda: jax.block_until_ready(rollout(state, nbrs, scene.params)), compile_s,
            np.asarray(out[0].position), int(nbrs.idx.shape[1]))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=100)
    args = ap.parse_args()
    import jaxmps.step as step_module

    rows, table = [], []
    for name, (scene, state) in scenes().items():
        runs = {}
        for way, headroom in (("sub-list", step_module.CONTACT_HEADROOM), ("whole list", WIDE)):
            call, compile_s, position, width = build(scene, state, headroom, args.steps)
            runs[way] = dict(call=call, compile_s=compile_s, times=[], position=position, width=width)
        for _ in range(args.rounds):
            for way, run in runs.items():
                t0 = time.perf_counter()
                run["call"]()
                run["times"].append((time.perf_counter() - t0) / args.steps)
        ms = {way: 1e3 * np.asarray(run["times"]) for way, run in runs.items()}
        diff = float(np.abs(runs["sub-list"]["position"] - runs["whole list"]["position"]).max())
        row = dict(scene=name, particles=int(state.position.shape[0]), list_width=runs["sub-list"]["width"],
                   **{f"{way}_ms_median": float(np.median(v)) for way, v in ms.items()},
                   **{f"{way}_ms_range": [float(v.min()), float(v.max())] for way, v in ms.items()},
                   speedup=float(np.median(ms["whole list"]) / np.median(ms["sub-list"])),
                   max_position_difference_m=diff, rounds=args.rounds, steps=args.steps)
        rows.append(row)
        table.append([name, row["particles"], row["list_width"],
                      f"{row['sub-list_ms_median']:.1f} ({ms['sub-list'].min():.1f}-{ms['sub-list'].max():.1f})",
                      f"{row['whole list_ms_median']:.1f} ({ms['whole list'].min():.1f}-{ms['whole list'].max():.1f})",
                      f"{row['speedup']:.2f}x", f"{diff:.1e}"])
        print(row, flush=True)
    common.write("contact_sublist", dict(rows=rows),
                 ["scene (coulomb model)", "particles", "list slots", "ms per step, contacts' sub-list (range)",
                  "ms per step, whole list (range)", "speed-up", "max position difference (m)"], table,
                 notes=f"{args.steps}-step rollouts, {args.rounds} interleaved rounds, medians; 60 friction sweeps "
                       "and 10 hard-core sweeps a step (the coulomb model). The sub-list is "
                       f"{step_module.CONTACT_HEADROOM} times the list's share of the contact radius's volume.")


if __name__ == "__main__":
    main()
