"""What trace-time skipping saves: per-step time with only the terms a scene needs, against all traced.

    python benchmarks/scene_skipping.py           # about 3 min on 2 cores

The paper's dam break (l0 = 5 mm, 3,032 particles), fluid and solid. For each, the step as the scene
builds it, and the step with the other material's term traced too but switched off by its parameter
(fluid + stacking friction with μ = 0; solid + viscosity with ν = 0), so the two compute the same
motion. Also the neighbour-list skin: the default (0.6 l0, lists survive several steps) against
0 (a rebuild every step). Timed over 40 steps from the start of the collapse, after compilation.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402


def time_steps(scene, steps=40):
    import jax

    from jaxmps.neighbors import make_neighbor_search
    from jaxmps.physics import traced_terms
    from jaxmps.rollout import init_carry, make_chunk_runner

    traced_terms.clear()
    search = make_neighbor_search(scene.spec)
    nbrs = search.allocate(scene.state.position, extra_capacity=8)
    run = make_chunk_runner(scene.spec, search, steps_per_frame=steps // 2, frames_per_chunk=2)
    carry = init_carry(scene.state, nbrs)
    out = run(carry, scene.params)
    jax.block_until_ready(out)
    terms = sorted(traced_terms)
    t0 = time.perf_counter()
    carry2, _, _ = run(carry, scene.params)
    jax.block_until_ready(carry2)
    return dict(ms_per_step=1e3 * (time.perf_counter() - t0) / steps, traced=terms, flags=int(carry2.flags),
                max_position_difference=None, final=np.asarray(carry2.state.position))


def main():
    import argparse

    argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter).parse_args()
    import jaxmps

    cases = [
        ("fluid", "as built (no friction traced)", dict(material="fluid"), {}),
        ("fluid", "+ stacking friction traced, μ = 0", dict(material="fluid", mu=0.0),
         dict(has_solid=True, friction="stacking")),
        ("fluid", "neighbour skin 0 (rebuild every step)", dict(material="fluid", neighbor_skin=0.0), {}),
        ("solid", "as built (no viscosity traced)", dict(material="solid"), {}),
        ("solid", "+ viscosity traced, ν = 0", dict(material="solid", nu=0.0), dict(viscosity=True, has_fluid=True)),
    ]
    rows, reference = [], {}
    for material, label, options, forced in cases:
        scene = jaxmps.build_scene("dam-break", l0=0.005, granular_model="paper", **options)
        if forced:  # trace a term the scene does not need (the scene validation would refuse it)
            scene = dataclasses.replace(scene, spec=dataclasses.replace(scene.spec, **forced))
        r = time_steps(scene)
        if material not in reference:
            reference[material] = r
        r["max_position_difference_m"] = float(np.abs(r.pop("final") - reference[material]["final"]).max()) \
            if r is not reference[material] else 0.0
        r.update(material=material, case=label, ratio=r["ms_per_step"] / reference[material]["ms_per_step"])
        rows.append(r)
        print({k: v for k, v in r.items() if k != "final"}, flush=True)
    for r in rows:
        r.pop("final", None)
        r.pop("max_position_difference", None)
    table = [[r["material"], r["case"], f"{r['ms_per_step']:.1f}", f"{r['ratio']:.2f}", ", ".join(r["traced"]) or "—",
              f"{r['max_position_difference_m']:.2e}"] for r in rows]
    common.write("scene_skipping", dict(rows=rows),
                 ["scene", "case", "ms / step", "× as built", "physics terms traced", "max |Δx| vs as built (m)"],
                 table, notes="Paper dam break, l0 = 5 mm (3,032 particles), 40 steps from rest, after compilation.")


if __name__ == "__main__":
    main()
