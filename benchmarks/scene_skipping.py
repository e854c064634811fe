"""What trace-time skipping saves: per-step time with only the terms a scene needs, against all traced.

    python benchmarks/scene_skipping.py           # about 3 min on 2 cores

The paper's dam break (l0 = 5 mm, 3,032 particles), fluid and solid. For each, the step as the scene
builds it, and the step with the other material's term traced too but switched off by its parameter
(fluid + stacking friction with μ = 0; solid + viscosity with ν = 0), so the two compute the same
motion. Also the neighbour-list skin: the default (0.6 l0, lists survive several steps) against
0 (a rebuild every step). And the dummy particles' rows: by default the trailing dummy particles, which
only complete their neighbours' number densities, own no row of the pair arrays and are skipped by the
list's rebuild (``spec.n_dummy``); the case "dummies given rows" sets ``n_dummy = 0``, so every pair
term and the rebuild run over them too (they stay fixed and carry no pressure, so the motion is the
same). Timed over 40 steps from the start of the collapse, after compilation; every case is compiled
first and then timed in 5 interleaved rounds (fastest).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402


def compiled_steps(scene, steps=40):
    """``(timed, info)``: ``timed()`` runs ``steps`` steps from the scene's start and returns the wall time;
    ``info`` the traced terms, error flags and final positions. Compiled here, timed by the caller."""
    import jax

    from jaxmps.neighbors import make_neighbor_search
    from jaxmps.physics import traced_terms
    from jaxmps.rollout import init_carry, make_chunk_runner

    traced_terms.clear()
    search = make_neighbor_search(scene.spec)
    nbrs = search.allocate(scene.state.position, extra_capacity=8)
    run = make_chunk_runner(scene.spec, search, steps_per_frame=steps // 2, frames_per_chunk=2)
    carry = init_carry(scene.state, nbrs)
    out, _, _ = run(carry, scene.params)
    jax.block_until_ready(out)

    def timed():
        t0 = time.perf_counter()
        jax.block_until_ready(run(carry, scene.params))
        return time.perf_counter() - t0

    return timed, dict(traced=sorted(traced_terms), flags=int(out.flags), final=np.asarray(out.state.position))


def main():
    import argparse

    argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter).parse_args()
    import jaxmps

    cases = [
        ("fluid", "as built (no friction traced)", dict(material="fluid"), {}),
        # has_solid also resolves the CG tolerance, the virtual pressure and the source's relaxation time to
        # the granular scenes' (spec.cg_tol_model, ...), and has_fluid traces the shifting: all held at the
        # scene's own, so only the other material's term is added
        ("fluid", "+ stacking friction traced, μ = 0", dict(material="fluid", mu=0.0), "friction"),
        ("fluid", "neighbour skin 0 (rebuild every step)", dict(material="fluid", neighbor_skin=0.0), {}),
        ("fluid", "dummies given rows (n_dummy = 0)", dict(material="fluid"), dict(n_dummy=0)),
        ("solid", "as built (no viscosity traced)", dict(material="solid"), {}),
        ("solid", "+ viscosity traced, ν = 0", dict(material="solid", nu=0.0),
         dict(viscosity=True, has_fluid=True, shifting=0.0)),
    ]
    steps, rounds = 40, 5
    rows, reference, timers = [], {}, []
    for material, label, options, forced in cases:
        scene = jaxmps.build_scene("dam-break", l0=0.005, granular_model="paper", **options)
        if forced == "friction":
            s = scene.spec
            forced = dict(has_solid=True, friction="stacking", cg_tol=s.cg_tol_model,
                          virtual_pressure=s.virtual_pressure_model, source_time=s.source_time_model or 0.0)
        if forced:  # trace a term the scene does not need (the scene validation would refuse it)
            scene = dataclasses.replace(scene, spec=dataclasses.replace(scene.spec, **forced))
        timed, r = compiled_steps(scene, steps)
        timers.append(timed)
        if material not in reference:
            reference[material] = r
        r["max_position_difference_m"] = float(np.abs(r.pop("final") - reference[material]["final"]).max()) \
            if r is not reference[material] else 0.0
        r.update(material=material, case=label)
        rows.append(r)
    # every case compiled first, then timed in interleaved rounds (each case once a round), fastest of the rounds
    times = [[] for _ in timers]
    for _ in range(rounds):
        for i, timed in enumerate(timers):
            times[i].append(timed())
    for r, t_case in zip(rows, times):
        r["ms_per_step"] = 1e3 * min(t_case) / steps
    for r in rows:
        r["ratio"] = r["ms_per_step"] / reference[r["material"]]["ms_per_step"]
        print({k: v for k, v in r.items() if k != "final"}, flush=True)
    for r in rows:
        r.pop("final", None)
    table = [[r["material"], r["case"], f"{r['ms_per_step']:.1f}", f"{r['ratio']:.2f}", ", ".join(r["traced"]) or "—",
              f"{r['max_position_difference_m']:.2e}"] for r in rows]
    common.write("scene_skipping", dict(rows=rows),
                 ["scene", "case", "ms / step", "× as built", "physics terms traced", "max |Δx| vs as built (m)"],
                 table, notes="Paper dam break, l0 = 5 mm (3,032 particles, 624 of them dummies), 40 steps from rest, after "
                       "compilation, fastest of 5 interleaved rounds. `python benchmarks/scene_skipping.py`.")


if __name__ == "__main__":
    main()
