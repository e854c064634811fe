"""Roofline-style check: achieved memory bandwidth of the matrix-free pressure operator.

    python benchmarks/roofline.py [--quick]

The operator ``A v = diagonal * v - sum_k off[i, k] v[idx[i, k]]`` (jaxmps.pressure.apply) is
built from the dam break's own neighbour list (the paper's geometry at l0 = 5 mm, scaled up as in
scaling.py) and applied ``REPEATS`` times inside one jitted loop. Bytes per application are the
compulsory traffic: ``idx`` (int32) and ``off`` once (n k values each), ``diagonal``, ``v`` and
the result once (n values each); gathered ``v[idx]`` entries are counted once (they are cache hits
when ``v`` fits in cache, which it does at every size here), so the figure is a lower bound on the
traffic and the fraction an upper bound on how well the kernel uses memory.

The machine's bandwidth is a STREAM-like copy in numpy (``b[:] = a``: read + write), for a
400 MB array (main memory) and for an array the size of the operator's working set (the cache
level that working set lives in). Writes results/roofline.json and .md.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

REPEATS = 200


def stream_copy(nbytes: int, trials: int = 7) -> float:
    """Best copy bandwidth ``2 * nbytes / time`` (GB/s) of ``b[:] = a`` over ``trials``."""
    n = max(nbytes // 8, 1)
    a, b = np.random.default_rng(0).random(n), np.empty(n)
    reps = max(1, int(2e8 // max(nbytes, 1)))  # ~0.2 GB per trial so small copies are timed well
    best = np.inf
    for _ in range(trials):
        t0 = time.perf_counter()
        for _ in range(reps):
            np.copyto(b, a)
        best = min(best, (time.perf_counter() - t0) / reps)
    return 2 * n * 8 / best / 1e9


def operator_bandwidth(scale: float) -> dict:
    import jax
    import jax.numpy as jnp

    import jaxmps
    from jaxmps import pressure
    from jaxmps.neighbors import make_neighbor_search

    scene = jaxmps.build_scene("dam-break", l0=0.005, width=0.15 * scale, height=0.30 * scale,
                               tank_width=0.60 * scale, tank_height=0.45 * scale)
    spec = scene.spec
    nbrs = make_neighbor_search(spec).allocate(scene.state.position)
    rows = scene.state.n_particles - spec.n_dummy
    idx = nbrs.idx[:rows]
    valid = idx < rows
    # weights of the real neighbour pattern (values do not change the traffic)
    rng = np.random.default_rng(1)
    off = jnp.where(valid, jnp.asarray(rng.random(idx.shape), jnp.float32), 0.0)
    system = pressure.PressureSystem(idx=jnp.where(valid, idx, 0).astype(jnp.int32), off=off,
                                     diagonal=jnp.sum(off, axis=1) + 1.0)
    v0 = jnp.asarray(rng.random(rows), jnp.float32)

    @jax.jit
    def many(system, v):
        def body(_, v):
            w = pressure.apply(system, v)
            return w / (jnp.max(jnp.abs(w)) + 1.0)  # keep values bounded; one extra read/write of n values

        return jax.lax.fori_loop(0, REPEATS, body, v)

    jax.block_until_ready(many(system, v0))
    best = np.inf
    for _ in range(5):
        t0 = time.perf_counter()
        jax.block_until_ready(many(system, v0))
        best = min(best, (time.perf_counter() - t0) / REPEATS)
    n, k = idx.shape
    nbytes = 4 * (2 * n * k + 3 * n) + 4 * 2 * n  # operator + the normalisation's read and write
    return dict(scale=scale, particles=int(scene.state.n_particles), rows=int(n), slots=int(k),
                filled_slots_mean=float(np.asarray(valid).sum(1).mean()), us_per_apply=best * 1e6,
                bytes_per_apply=int(nbytes), achieved_gb_s=nbytes / best / 1e9, working_set_bytes=int(nbytes))


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    scales = [1.0, 3.0] if args.quick else [1.0, 2.0, 3.0, 4.8]
    dram = stream_copy(400_000_000)
    print(f"STREAM-like copy, 400 MB: {dram:.1f} GB/s", flush=True)
    rows, results = [], []
    for s in scales:
        r = operator_bandwidth(s)
        r["stream_same_size_gb_s"] = stream_copy(r["working_set_bytes"])
        r["fraction_of_main_memory"] = r["achieved_gb_s"] / dram
        r["fraction_of_same_size_copy"] = r["achieved_gb_s"] / r["stream_same_size_gb_s"]
        results.append(r)
        rows.append([r["particles"], r["slots"], f"{r['filled_slots_mean']:.1f}", r["us_per_apply"],
                     r["bytes_per_apply"] / 1e6, r["achieved_gb_s"], r["stream_same_size_gb_s"],
                     r["fraction_of_same_size_copy"], r["fraction_of_main_memory"]])
        print(rows[-1], flush=True)
    notes = (f"Main-memory copy bandwidth (numpy, 400 MB, read + write): {dram:.1f} GB/s. Operator traffic counted "
             "as compulsory bytes (idx and off once, diagonal, v, result; gathered v[idx] as cache hits), float32, "
             f"best of 5 x {REPEATS} applications in one jitted loop. The padded slots (jax-md's dense list holds "
             "capacity, not occupancy) are moved and multiplied like filled ones.")
    common.write("roofline", dict(main_memory_copy_gb_s=dram, sizes=results, repeats=REPEATS),
                 ["particles", "slots k", "filled slots", "us/apply", "MB/apply", "achieved GB/s",
                  "copy GB/s (same size)", "fraction of same-size copy", "fraction of main memory"], rows, notes)


if __name__ == "__main__":
    main()
