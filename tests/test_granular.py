"""Granular model: stacking weight, solid vs fluid collapse, settled piles, repose angle observables."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmps
from jaxmps import observables as ob
from jaxmps.neighbors import make_neighbor_search
from jaxmps.physics.friction import BINS_PER_L0, stacking_weight
from jaxmps.rollout import make_rollout, simulate

L0 = 0.01
HEAP_L0 = 0.01  # 144 particles: at 2 cm the 36-particle heap is a single layer whose lone toe particles keep jittering


def _brute_stacking(pos, has_mass, mass, g, c_x, l0, lo):
    """O(N²) stacking weight with the same binned strip: a particle j counts with the overlap fraction of
    its column bin with the strip around x_i, when it is strictly higher than i."""
    bw = l0 / BINS_PER_L0
    out = np.zeros(len(pos))
    bins = np.floor((pos[:, 0] - lo) / bw)
    for i in range(len(pos)):
        for j in range(len(pos)):
            if j == i or not has_mass[j] or not pos[j, 1] > pos[i, 1]:
                continue
            edge = lo + bins[j] * bw
            overlap = min(edge + bw, pos[i, 0] + c_x * l0) - max(edge, pos[i, 0] - c_x * l0)
            out[i] += np.clip(overlap / bw, 0, 1) * mass * g
    return out


@pytest.mark.parametrize("c_x", [0.6, 1.0, 2.3])
def test_stacking_weight_matches_brute_force_on_random_cloud(c_x):
    rng = np.random.default_rng(1)
    pos = rng.uniform([0.0, 0.0], [0.2, 0.3], (150, 2))
    has_mass = rng.uniform(size=150) < 0.8
    lo, hi = (-0.05, -0.05), (0.25, 0.35)
    got = stacking_weight(jnp.asarray(pos), jnp.asarray(has_mass), 0.1, 9.81, c_x, L0, lo, hi)
    want = _brute_stacking(pos, has_mass, 0.1, 9.81, c_x, L0, lo[0])
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-4, atol=1e-4)


def test_stacking_weight_on_lattice_counts_two_cx_columns():
    # On a lattice the strip of half-width C_x l0 covers on average 2 C_x columns (the edge columns
    # are cut): the bottom particle of a column of height k carries 2 C_x (k-1) weights. The lattice is
    # shifted by a quarter bin so no particle sits on a bin edge (there float rounding picks the bin).
    shift = 0.25 * L0 / BINS_PER_L0
    pos = np.array([((i + 0.5) * L0 + shift, (j + 0.5) * L0) for i in range(20) for j in range(30)])
    w = np.asarray(stacking_weight(jnp.asarray(pos), jnp.ones(len(pos), bool), 1.0, 1.0, 1.0, L0,
                                   (-0.05, -0.05), (0.25, 0.35)))
    interior_bottom = (np.abs(pos[:, 0] - 0.105 - shift) < 1e-6) & (pos[:, 1] < L0)
    assert np.isclose(w[interior_bottom][0], 2 * 29, atol=1e-3)
    np.testing.assert_allclose(w, _brute_stacking(pos, np.ones(len(pos), bool), 1.0, 1.0, 1.0, L0, -0.05),
                               rtol=1e-5, atol=1e-4)


def _small(material, **kw):
    kw.setdefault("granular_model", "paper")  # the paper's model unless a test names another
    return jaxmps.build_scene("dam-break", material=material, l0=0.02, width=0.1, height=0.2, tank_width=0.6,
                              tank_height=0.3, dt=0.001, **kw)


@pytest.fixture(scope="module")
def solid_and_fluid_collapse():
    t_end = 0.25
    out = {}
    for material in ("fluid", "solid"):
        scene = _small(material, **({"mu": 0.4} if material == "solid" else {}))
        r = simulate(scene, t_end=t_end, frame_dt=0.05, progress=False)
        x = np.asarray(r.state.position)
        k = np.asarray(scene.state.kind)
        out[material] = (ob.runout_m(x, k, 0.02), ob.final_height_m(x, k, 0.02))
    return out


def test_friction_slows_the_collapse(solid_and_fluid_collapse):
    """At 0.25 s, while the column collapses (the deposits: the test below)."""
    fluid_runout, fluid_h = solid_and_fluid_collapse["fluid"]
    solid_runout, solid_h = solid_and_fluid_collapse["solid"]
    # Koshizuka & Oka's MPS front, extrapolated to T = t sqrt(2g/L) = 3.5 (L = 0.1 m), is at Z ~ 4.9,
    # i.e. x ~ 0.49 m: the fluid must be past Z = 4 ...
    assert fluid_runout > 0.4
    # ... while friction (mu = 0.4) holds the solid back and keeps more of it at the back wall.
    assert solid_runout < 0.5 * fluid_runout
    assert solid_h > fluid_h and solid_h > 0.5 * 0.2


def _deposit(granular_model, cached=True):
    """The small solid column (0.1 x 0.2 m, l0 = 2 cm, mu = 0.4) after 2 s: height at the back wall,
    run-out, angle of the free flank, share of the grains still within the column's footprint, and the
    final positions. ``cached=False`` runs it again."""
    if cached and granular_model in _DEPOSITS:
        return _DEPOSITS[granular_model]
    scene = _small("solid", mu=0.4, granular_model=granular_model)
    r = simulate(scene, t_end=2.0, frame_dt=0.5, progress=False)
    x, k = np.asarray(r.state.position), np.asarray(scene.state.kind)
    solid = x[k == jaxmps.SOLID]
    d = dict(height=ob.final_height_m(x, k, 0.02), runout=ob.runout_m(x, k, 0.02),
             angle=ob.repose_angle_deg(x, k, 0.02), footprint=float(np.mean(solid[:, 0] < 0.1)), position=x)
    _DEPOSITS.setdefault(granular_model, d)
    return d


_DEPOSITS = {}


@pytest.mark.parametrize("granular_model", [
    "coulomb",
    pytest.param("paper", marks=pytest.mark.xfail(strict=True, reason=(
        "the paper model's column spreads: measured 0.072 m at the back wall, run-out 0.431 m, 7.6 deg, 34 % of "
        "the grains in the footprint (the same column at the paper's l0 = 5 mm spreads to the far wall; "
        "docs/model.md, *The paper's Fig. 4*)"))),
])
def test_solid_column_deposit_stays_against_the_wall_with_a_slope(granular_model):
    """The paper's solid dam break, qualitatively, on the settled deposit: the column stays against the
    back wall (more than half its height there, more than half its grains within its footprint) and
    sheds on the free side to a slope with a finite angle, well short of the far wall (a fluid reaches
    it: the test above). Measured with ``granular_model="coulomb"``: 0.178 m, 62 %, run-out 0.231 m,
    19.9 deg (tan^-1 0.4 = 21.8 deg)."""
    d = _deposit(granular_model)
    summary = {key: value for key, value in d.items() if key != "position"}
    assert d["height"] > 0.5 * 0.2 and d["footprint"] > 0.5, summary
    assert d["runout"] < 0.3 and 10.0 < d["angle"] < 30.0, summary


def test_coulomb_column_deposit_is_reproducible():
    """The default model for solids (coulomb) run twice from the same inputs: the same particles to the
    bit and the same angle (the issue asks for 0.1 deg on CPU): its contact sweeps are a fixed number of
    Jacobi passes."""
    first, again = _deposit("coulomb"), _deposit("coulomb", cached=False)
    np.testing.assert_array_equal(again["position"], first["position"])
    assert abs(again["angle"] - first["angle"]) < 0.1


def _synthetic_heap(theta_deg, rng):
    t = np.tan(np.radians(theta_deg))
    pts = []
    for i in range(80):
        x = (i + 0.5) * L0
        top = 0.12 - abs(x - 0.4) * t
        pts += [(x, (j + 0.5) * L0) for j in range(int(max(top, 0) / L0))]
    p = np.array(pts)
    return p + rng.normal(0, 0.1 * L0, p.shape)


@pytest.mark.parametrize("theta", [12.0, 22.0, 33.0])
def test_robust_and_soft_angles_agree_on_synthetic_heap(theta):
    p = _synthetic_heap(theta, np.random.default_rng(2))
    k = np.full(len(p), jaxmps.SOLID)
    robust = ob.repose_angle_deg(p, k, L0)
    soft = float(ob.repose_angle_soft(jnp.asarray(p, jnp.float32), k, L0, (0.0, 0.8)))
    assert abs(robust - theta) < 1.5  # lattice staircase + noise
    assert abs(robust - soft) < 1.0


def _profile_heap(top_of_x):
    pts = []
    for i in range(80):
        x = (i + 0.5) * L0
        pts += [(x, (j + 0.5) * L0) for j in range(int(max(top_of_x(x), 0) / L0))]
    return np.array(pts)


def test_a_flank_tilting_towards_the_crest_reads_zero_not_its_absolute_slope():
    """Left of the crest the top *falls* towards it (a trough before a steep crest): that side is no
    flank, and both angles count it as 0 deg instead of atan|slope|; the right flank stays 30 deg."""
    t30 = np.tan(np.radians(30.0))

    def top(x):
        if x < 0.30:
            return 0.09 - 0.2 * x          # falls towards the crest, inside the band
        if x < 0.32:
            return 0.12                    # steep step up to the crest
        return 0.12 - (x - 0.32) * t30     # a 30 deg flank

    p = _profile_heap(top)
    k = np.full(len(p), jaxmps.SOLID)
    fits = {f["side"]: f for f in ob.repose_fit(p, k, L0)}
    assert fits["left"]["wrong_tilt"] and fits["left"]["angle_deg"] == 0.0
    assert not fits["right"]["wrong_tilt"] and abs(fits["right"]["angle_deg"] - 30.0) < 1.5
    robust = ob.repose_angle_deg(p, k, L0)
    soft = float(ob.repose_angle_soft(jnp.asarray(p, jnp.float32), k, L0, (0.0, 0.8)))
    assert abs(robust - 15.0) < 1.0  # mean of 0 and 30, not of 11 and 30
    assert abs(robust - soft) < 1.0


def test_soft_angle_gradient_is_finite():
    p = jnp.asarray(_synthetic_heap(20.0, np.random.default_rng(3)), jnp.float32)
    k = np.full(p.shape[0], jaxmps.SOLID)
    g = jax.grad(lambda q: ob.repose_angle_soft(q, k, L0, (0.0, 0.8)))(p)
    assert np.all(np.isfinite(np.asarray(g))) and float(jnp.abs(g).sum()) > 0


@pytest.fixture(scope="module")
def settled_heap():
    scene = jaxmps.build_scene("repose", l0=HEAP_L0, width=0.12, height=0.12, floor_length=0.8, mu=0.4,
                               granular_model="paper")
    r = simulate(scene, t_end=1.0, frame_dt=0.05, progress=False)
    return scene, r


def test_simulated_heap_angles_agree(settled_heap):
    scene, r = settled_heap
    k = np.asarray(scene.state.kind)
    x = np.asarray(r.state.position)
    robust = ob.repose_angle_deg(x, k, HEAP_L0)
    soft = float(ob.repose_angle_soft(jnp.asarray(x), k, HEAP_L0, (0.0, 0.8)))
    assert np.isfinite(robust) and 0.5 < robust < 60
    assert abs(robust - soft) < 1.0


def test_solid_run_is_reproducible(settled_heap):
    scene, r = settled_heap
    k = np.asarray(scene.state.kind)
    robust = ob.repose_angle_deg(np.asarray(r.state.position), k, HEAP_L0)
    again = simulate(scene, t_end=1.0, frame_dt=0.05, progress=False)
    np.testing.assert_array_equal(np.asarray(again.state.position), np.asarray(r.state.position))
    assert abs(ob.repose_angle_deg(np.asarray(again.state.position), k, HEAP_L0) - robust) < 0.1


@pytest.fixture(scope="module")
def held_piles(settled_heap):
    """The heap run until it has settled, then held for 1 s more: from the scene's lattice start and
    from three starts perturbed by up to 0.05 l0 (``perturbed_positions(scene, 3, 0.05, seed=5)``).

    Settled is what the issue defines and :func:`jaxmps.observables.settled_stop` detects: the largest
    particle speed has stayed below 1 mm/s for 0.1 s (a fixed settling time is not that: at t = 1 s a
    heap can have been quiet for a single frame). Which particle moves last is chaotic, so one
    trajectory would pass or fail by luck; every run is checked.
    """
    base, _ = settled_heap
    return _settle_and_hold(base, settle_limit=4.0)


def _settle_and_hold(base, settle_limit, which=range(4)):
    """Lattice start and three perturbed starts, each run until settled (or ``settle_limit`` s), then held 1 s.

    ``which``: the starts to run (0 the lattice, 1-3 the perturbed ones; each start is the same whichever
    others run)."""
    import dataclasses

    from jaxmps.calibrate import perturbed_positions

    solid = np.asarray(base.state.kind) == jaxmps.SOLID
    starts = [base.state.position, *perturbed_positions(base, 3, 0.05, seed=5)]
    runs = []
    for start in [starts[k] for k in which]:
        scene = dataclasses.replace(base, state=base.state.replace(position=start))
        settled = simulate(scene, t_end=settle_limit, frame_dt=0.05, progress=False,
                           stop_when=ob.settled_stop(1e-3, 0.1))
        held = simulate(dataclasses.replace(scene, state=settled.state), t_end=1.0, frame_dt=0.05, progress=False,
                        keep_frames=True)
        runs.append(dict(settled=settled.stopped_early, settle_time=float(settled.times[-1]),
                         max_speed=np.asarray(held.diagnostics["max_speed"]),
                         speed=np.linalg.norm(held.frames["velocity"][:, solid], axis=-1),
                         start=np.asarray(settled.state.position)[solid],
                         position=held.frames["position"][:, solid]))
    return runs


# granular_model="coulomb" written out: pairwise Coulomb contacts + hard core + one column's load + contacts
# solved together, with static friction 1.3 times kinetic: the deposits come near tan(theta) = mu (docs/model.md)
COULOMB_HEAP = dict(friction_stage="pairwise", hard_core_ratio=0.9, gradient_correction=False, c_w=1.0, c_x=0.5,
                    friction_sweeps=60, hard_core_sweeps=10, static_friction_ratio=1.3)


def test_granular_model_coulomb_is_the_near_coulomb_option_set():
    """``granular_model="coulomb"`` builds the same spec and parameters as its options written out, an
    option given explicitly overrides the set's value, the default is coulomb for scenes with solids and
    leaves fluid-only scenes as they were, and a misspelt name is an error that suggests the right one."""
    geometry = dict(l0=0.02, width=0.1, height=0.1, floor_length=0.4)
    named = jaxmps.build_scene("repose", granular_model="coulomb", **geometry)
    written = jaxmps.build_scene("repose", **COULOMB_HEAP, **geometry)
    assert named.spec == written.spec and named.params.as_dict() == written.params.as_dict()
    assert named.info["granular_model"] == "coulomb"
    paper = jaxmps.build_scene("repose", granular_model="paper", **geometry)
    assert paper.info["granular_model"] == "paper" and paper.spec.friction_stage == "implicit"
    assert paper.params.as_dict() != named.params.as_dict()
    # the default: coulomb for a scene with solids, nothing changed (the paper's defaults) for a fluid one
    default = jaxmps.build_scene("repose", **geometry)
    assert default.info["granular_model"] == "coulomb" and default.spec == named.spec
    fluid = jaxmps.build_scene("dam-break", l0=0.02, width=0.1, height=0.2, tank_width=0.3)
    assert fluid.info["granular_model"] == "paper" and fluid.spec.gradient_correction
    assert fluid.spec == jaxmps.build_scene("dam-break", l0=0.02, width=0.1, height=0.2, tank_width=0.3,
                                            granular_model="paper").spec
    assert jaxmps.build_scene("dam-break", l0=0.02, width=0.1, height=0.2, tank_width=0.3,
                              material="solid").info["granular_model"] == "coulomb"
    override = jaxmps.build_scene("repose", granular_model="coulomb", static_friction_ratio=1.0, c_w=0.65, **geometry)
    assert override.spec.static_friction_ratio == 1.0 and float(override.params.c_w) == pytest.approx(0.65)
    assert override.spec.hard_core_ratio == 0.9
    with pytest.raises(ValueError, match="granular_model='coulom'.*Did you mean coulomb"):
        jaxmps.build_scene("repose", granular_model="coulom", **geometry)
    from jaxmps.cli import parse_sets

    assert parse_sets("dam-break", ["granular_model=coulomb"]) == {"granular_model": "coulomb"}  # --set


@pytest.mark.parametrize("start", [[0, 1], [2, 3]], ids=["lattice-perturbed1", "perturbed2-3"])
def test_coulomb_configuration_piles_hold_without_creep(start):
    """The same four heaps in the near-Coulomb configuration: every one settles (by 6 s) and then moves at
    less than 1 mm/s over a further 1 s, and no particle crosses the first wall layer (measured in
    ``benchmarks/heap_creep.py``: settled at 4.45, 3.46, 5.43 and 2.96 s, then 0.59, 0.59, 0.57 and
    0.54 mm/s; with static friction equal to kinetic the same four settled at 4.9-9.9 s and then moved at
    0.77-1.15 mm/s, two above 1 mm/s, ``results/heap_creep_column_load_contacts_settle_10s.md``).
    Two heaps a test, so that the two halves can run on both workers (181 s and 150 s in one suite run, warm
    compilation cache; the four in one test took 576 s in a cold run)."""
    base = jaxmps.build_scene("repose", l0=HEAP_L0, width=0.12, height=0.12, floor_length=0.8, mu=0.4,
                              granular_model="coulomb")
    runs = _settle_and_hold(base, settle_limit=6.0, which=start)
    times = [run["settle_time"] for run in runs]
    assert all(run["settled"] for run in runs), f"runs stopped at {times} s without settling"
    top = [float(run["max_speed"].max()) for run in runs]
    assert max(top) < 1e-3, f"max speeds {top} m/s after settling at {times} s"
    h = 0.5 * HEAP_L0
    for run in runs:
        x = run["position"].reshape(-1, 2)
        assert np.all(x[:, 1] > -h) and np.all((x[:, 0] > -h) & (x[:, 0] < 0.8 + h))


def test_settled_piles_hold_and_nothing_tunnels(held_piles):
    """In every run the bulk of a settled pile stays at rest over a further 1 s (at every frame 95 % of the
    particles slower than 1 mm/s; measured at most 0.06 mm/s), 95 % of them move less than l0 / 20
    (measured at most 0.03 mm), and no particle crosses the first layer of wall particles (centres at
    y = -l0/2 and at x = -l0/2, 0.8 + l0/2)."""
    h = 0.5 * HEAP_L0
    for run in held_piles:
        assert np.percentile(run["speed"], 95, axis=1).max() < 1e-3
        moved = np.linalg.norm(run["position"][-1] - run["start"], axis=-1)
        assert np.percentile(moved, 95) < HEAP_L0 / 20
        x = run["position"].reshape(-1, 2)
        assert np.all(x[:, 1] > -h) and np.all((x[:, 0] > -h) & (x[:, 0] < 0.8 + h))


def test_settled_pile_does_not_creep(held_piles):
    """The issue's target: every heap settles, and after settling its max speed stays below 1 mm/s over
    a further 1 s (measured: settled at 1.33, 1.33, 1.33 and 2.67 s, then 0.24, 0.21, 0.01 and
    0.01 mm/s). Before the friction sweeps were warm-started, two of the perturbed heaps never settled
    within 3 s and the third moved at 1.36 mm/s after settling."""
    times = [run["settle_time"] for run in held_piles]
    assert all(run["settled"] for run in held_piles), f"runs stopped at {times} s without settling"
    top = [float(run["max_speed"].max()) for run in held_piles]
    assert max(top) < 1e-3, f"max speeds {top} m/s after settling at {times} s"


@pytest.mark.parametrize("stage", ["implicit", "pairwise", "viscoplastic"])
def test_grad_of_short_solid_rollout_wrt_mu_is_finite(stage):
    scene = _small("solid", mu=0.4, friction_stage=stage)
    search = make_neighbor_search(scene.spec)
    nbrs = search.allocate(scene.state.position, extra_capacity=8)
    rollout = make_rollout(scene.spec, search, n_steps=15)
    solid = np.asarray(scene.state.kind) == jaxmps.SOLID

    def front(mu):
        state, _ = rollout(scene.state, nbrs, scene.params.replace(mu=mu))
        return jnp.sum(jnp.where(solid[:, None], state.position, 0.0)[:, 0])

    g = jax.grad(front)(jnp.asarray(0.4, jnp.float32))
    assert np.isfinite(float(g))


def test_settle_time_and_stop_when():
    t = np.linspace(0, 2, 41)
    ke = np.where(t < 1.0, 1.0, 1e-9)
    assert abs(ob.settle_time_s(t, ke, 1e-6, 0.3) - 1.0) < 1e-9
    assert np.isnan(ob.settle_time_s(t, np.ones_like(t), 1e-6, 0.3))
    stop = ob.settled_stop(speed=1e-3, window=0.2)
    assert stop(None, t, {"max_speed": np.where(t < 1.0, 1.0, 1e-5)})
    assert not stop(None, t, {"max_speed": np.where(t < 1.9, 1.0, 1e-5)})


def test_new_scenes_validate_options():
    with pytest.raises(ValueError, match="floor_length"):
        jaxmps.build_scene("granular-collapse", width=0.2, floor_length=0.1)
    s = jaxmps.build_scene("granular-collapse", l0=0.02, mu=0.2, c_w=0.5, c_x=1.5)
    assert float(s.params.mu) == pytest.approx(0.2) and s.spec.friction == "stacking"
    assert s.info["default_t_end"] > 0 and "repose" in jaxmps.SCENES


def _repose_pair_geometry():
    from jaxmps.neighbors import pair_geometry
    from jaxmps.operators import pair_weights

    scene = jaxmps.build_scene("repose", l0=0.02, width=0.12, height=0.12, floor_length=0.8, granular_model="paper")
    spec = scene.spec
    search = make_neighbor_search(spec)
    nbrs = search.allocate(scene.state.position)
    rows = scene.state.position.shape[0] - spec.n_dummy
    geometry = pair_geometry(scene.state.position, nbrs.idx, 2 * spec.cutoff + spec.l0, rows)
    carries = np.asarray(scene.state.kind) != jaxmps.DUMMY
    w = pair_weights(geometry, spec.re_laplacian * spec.l0, jnp.asarray(carries)[geometry.idx])
    solid = jnp.asarray(np.asarray(scene.state.kind) == jaxmps.SOLID)
    return scene, geometry, w, solid, rows


@pytest.mark.parametrize("budget_scale", [0.0, 0.05, 1e3])
def test_implicit_friction_respects_its_budget_and_locks_to_walls(budget_scale):
    from jaxmps.physics.friction import implicit_friction

    scene, geometry, w, solid, rows = _repose_pair_geometry()
    n = scene.state.position.shape[0]
    rng = np.random.default_rng(0)
    u = jnp.where(solid[:, None], jnp.asarray(rng.normal(0, 0.1, (n, 2)), jnp.float32), 0.0)
    budget = jnp.full(rows, budget_scale, jnp.float32)
    du = np.asarray(implicit_friction(u, solid, geometry, w, budget, sweeps=200))
    s = np.asarray(solid)[:rows]
    mag = np.linalg.norm(du, axis=-1)
    assert np.all(mag[~s] == 0)  # walls are not moved
    assert np.all(mag <= budget_scale * (1 + 1e-5) + 1e-9)  # static friction never exceeds mu N dt / m
    if budget_scale == 0.0:
        assert np.all(mag == 0)
    if budget_scale > 1:
        # enough friction everywhere: the block moves with the wall that holds it, i.e. comes to rest
        final = np.asarray(u)[:rows][s] + du[s]
        assert np.abs(final).max() < 1e-3 * np.abs(np.asarray(u)).max()


def _contact_setup(free_floating):
    """Repose column at l0 = 2 cm: pair geometry, contact weights and its static/solid masks."""
    from jaxmps.operators import pair_weights

    scene, geometry, _, solid, rows = _repose_pair_geometry()
    kind = np.asarray(scene.state.kind)
    static = jnp.asarray((kind == jaxmps.WALL) | (kind == jaxmps.DUMMY))
    pairs = np.asarray(solid)[:rows, None] & (np.asarray(solid)[np.asarray(geometry.idx)]
                                              | (~free_floating & np.asarray(static)[np.asarray(geometry.idx)]))
    w = jnp.where(jnp.asarray(pairs), pair_weights(geometry, scene.spec.re_density * scene.spec.l0), 0.0)
    return scene, geometry, w, solid, static, rows


@pytest.mark.parametrize("capacity_scale", [0.0, 0.01, 1e3])
def test_pairwise_friction_is_equal_and_opposite_and_capped(capacity_scale):
    """Between solids alone the pair impulses cancel (momentum is kept); no pair exceeds its capacity."""
    from jaxmps.physics.friction import pairwise_friction

    scene, geometry, w, solid, static, rows = _contact_setup(free_floating=True)
    n = scene.state.position.shape[0]
    rng = np.random.default_rng(1)
    u = jnp.where(solid[:, None], jnp.asarray(rng.normal(0, 0.1, (n, 2)), jnp.float32), 0.0)
    capacity = jnp.where(w > 0, capacity_scale, 0.0)
    du = np.asarray(pairwise_friction(u, solid, static, geometry, w, capacity, sweeps=100))
    s = np.asarray(solid)[:rows]
    assert np.all(du[~s] == 0)
    assert np.abs(du[s].sum(axis=0)).max() < 1e-4 * max(1.0, np.abs(du).sum())  # Σ Δu = 0: no net force
    contacts = (np.asarray(w) > 0).sum(axis=1)
    assert np.all(np.linalg.norm(du, axis=1) <= capacity_scale * contacts * (1 + 1e-4) + 1e-9)
    if capacity_scale == 0.0:
        assert np.all(du == 0)
    if capacity_scale > 1:
        # unlimited friction: the relative tangential slip of every contact pair is (nearly) gone
        v = np.asarray(u)[:rows] + du
        idx, disp = np.asarray(geometry.idx), np.asarray(geometry.displacement)
        unit = disp / np.maximum(np.linalg.norm(disp, axis=-1, keepdims=True), 1e-12)
        v_full = np.concatenate([v, np.zeros((n - rows, 2))])
        rel = v[:, None, :] - v_full[idx]
        slip = rel - np.sum(rel * unit, axis=-1, keepdims=True) * unit
        before = np.asarray(u)[:rows][:, None, :] - np.asarray(u)[idx]
        before = before - np.sum(before * unit, axis=-1, keepdims=True) * unit
        on = np.asarray(w) > 0
        assert np.abs(slip[on]).mean() < 0.05 * np.abs(before[on]).mean()


def test_pairwise_friction_on_the_contact_sub_list_equals_the_full_list():
    """The step runs the friction sweeps on the contacts alone (``compact_slots``): on the repose column
    with random velocities and capacities that cap some pairs, the result equals the sweeps over the
    whole list to float32 round-off, and a sub-list narrower than a row's contacts reports it."""
    from jaxmps.neighbors import compact_slots, take_slots
    from jaxmps.physics.friction import pairwise_friction

    scene, geometry, w, solid, static, rows = _contact_setup(free_floating=False)
    n = scene.state.position.shape[0]
    rng = np.random.default_rng(4)
    u = jnp.where(solid[:, None], jnp.asarray(rng.normal(0, 0.1, (n, 2)), jnp.float32), 0.0)
    # symmetric in (i, j), as the step's capacities are: a function of the unordered pair's distance
    capacity = jnp.where(w > 0, 0.02 * (1.0 + jnp.cos(400.0 * geometry.distance)), 0.0)
    full = np.asarray(pairwise_friction(u, solid, static, geometry, w, capacity, sweeps=40))
    contacts = int((np.asarray(w) > 0).sum(axis=1).max())
    assert 0 < contacts < geometry.idx.shape[1] // 2  # the sub-list is much narrower than the list
    far = 2.0 * scene.spec.cutoff + scene.spec.l0
    sub, order, overflow = compact_slots(geometry, w > 0, contacts, far)
    assert sub.idx.shape[1] == contacts and not bool(overflow)
    compact = np.asarray(pairwise_friction(u, solid, static, sub, take_slots(w, order), take_slots(capacity, order),
                                           sweeps=40))
    assert np.abs(full).max() > 1e-3  # friction acts
    np.testing.assert_allclose(compact, full, rtol=0, atol=1e-6 * np.abs(full).max())
    assert bool(compact_slots(geometry, w > 0, contacts - 1, far)[2])  # one slot short: an overflow


def test_a_contact_sub_list_too_narrow_reallocates_and_gives_the_same_run(monkeypatch):
    """With the sub-list's head-room cut from 1.3 to 0.6, the contacts overflow it: the driver reallocates a
    longer list (a wider sub-list) and re-runs the chunk, ending where the run at the default width ends."""
    import jaxmps.step as step_module

    def run():
        scene = jaxmps.build_scene("repose", l0=0.02, width=0.12, height=0.12, floor_length=0.4, mu=0.4)
        return simulate(scene, t_end=0.1, frame_dt=0.05, progress=False)

    from jaxmps import rollout

    reference = run()
    monkeypatch.setattr(step_module, "CONTACT_HEADROOM", 0.6)
    rollout._cached_runner.cache_clear()  # the step is traced again, with the narrow sub-list
    try:
        narrow = run()
    finally:
        rollout._cached_runner.cache_clear()  # later runs on this worker get the default width back
    assert reference.reallocations == 0 and narrow.reallocations > 0
    np.testing.assert_allclose(np.asarray(narrow.state.position), np.asarray(reference.state.position), atol=1e-5)


def _slope_run(slope_deg, mu, stage, t_end=0.5):
    scene = jaxmps.build_scene("slope", l0=HEAP_L0, slope_deg=slope_deg, height=0.08, mu=mu, friction_stage=stage,
                               granular_model="paper")
    search = make_neighbor_search(scene.spec)
    nbrs = search.allocate(scene.state.position, extra_capacity=16)
    rollout = jax.jit(make_rollout(scene.spec, search, int(round(t_end / float(scene.params.dt)))))
    final, flags = rollout(scene.state, nbrs, scene.params)
    assert int(flags) == 0
    kind = np.asarray(scene.state.kind)
    m = ob.moving_mask(kind)
    moved = np.linalg.norm(np.asarray(final.position)[m] - np.asarray(scene.state.position)[m], axis=1)
    return moved, ob.repose_angle_deg(np.asarray(final.position), kind, HEAP_L0)


def test_pairwise_friction_holds_a_slope_coulomb_holds():
    """tan 15° = 0.27 < μ = 0.4: Coulomb friction at the contacts keeps the pre-formed slope at rest."""
    moved, angle = _slope_run(15.0, 0.4, "pairwise")
    assert np.mean(moved > 0.5 * HEAP_L0) < 0.05, f"{np.mean(moved > 0.5 * HEAP_L0):.1%} of the heap moved"
    assert abs(angle - 15.0) < 2.0


def test_pairwise_friction_lets_a_steep_slope_slump():
    """tan 35° = 0.70 > μ = 0.2: the slope cannot stand and slumps well below its starting angle."""
    moved, angle = _slope_run(35.0, 0.2, "pairwise")
    assert np.mean(moved > 0.5 * HEAP_L0) > 0.3
    assert angle < 25.0


def test_slope_scene_validates():
    with pytest.raises(ValueError, match="slope_deg"):
        jaxmps.build_scene("slope", slope_deg=95.0)
    with pytest.raises(ValueError, match="floor_length"):
        jaxmps.build_scene("slope", slope_deg=5.0, height=0.12, floor_length=0.5)
    with pytest.raises(ValueError, match="friction_stage"):
        jaxmps.build_scene("slope", friction_stage="pairwize")


def _viscoplastic_setup(floating):
    """Repose column at l0 = 2 cm with random solid velocities: the inputs of viscoplastic_friction."""
    from jaxmps.operators import pair_weights

    scene, geometry, w_lap, solid, rows = _repose_pair_geometry()
    spec = scene.spec
    kind = np.asarray(scene.state.kind)
    n = len(kind)
    carries = jnp.asarray(kind != jaxmps.DUMMY) & (solid if floating else True)
    w_lap = pair_weights(geometry, spec.re_laplacian * spec.l0, carries[geometry.idx])
    w_grad = pair_weights(geometry, spec.re_gradient * spec.l0, carries[geometry.idx])
    moving_j = jnp.asarray(kind <= jaxmps.SOLID)[geometry.idx]
    rng = np.random.default_rng(3)
    u = jnp.where(solid[:, None], jnp.asarray(rng.normal(0, 0.1, (n, 2)), jnp.float32), 0.0)
    stress = jnp.full(rows, 1000.0 * 9.81 * 0.05, jnp.float32)  # ρ g h at h = 5 cm
    return scene, geometry, w_lap, w_grad, moving_j, solid, rows, u, stress


def _viscoplastic(mu, floating, nu_max=50.0):
    from jaxmps.physics.friction import viscoplastic_friction

    scene, geometry, w_lap, w_grad, moving_j, solid, rows, u, stress = _viscoplastic_setup(floating)
    spec = scene.spec
    du = viscoplastic_friction(u, solid, moving_j, geometry, w_lap, w_grad, stress, jnp.float32(mu),
                               jnp.float32(1000.0), scene.params.dt, spec.n0_laplacian, spec.lambda_laplacian,
                               spec.n0_gradient, nu_max, 1e-6, 2000)
    return np.asarray(u)[:rows], np.asarray(du), np.asarray(solid)[:rows]


def test_viscoplastic_friction_is_zero_without_friction_and_keeps_momentum_between_free_solids():
    u, du, s = _viscoplastic(0.0, floating=True)
    assert np.all(du == 0)
    u, du, s = _viscoplastic(0.4, floating=True)
    assert np.all(du[~s] == 0)  # walls are not moved
    assert np.abs(du[s]).max() > 1e-3  # friction acted ...
    assert np.abs(du[s].sum(axis=0)).max() < 1e-3 * np.abs(du).sum()  # ... as internal stresses: Σ Δu = 0
    # a dissipative update: the kinetic energy falls
    assert np.sum((u + du)[s] ** 2) < np.sum(u[s] ** 2)


def test_viscoplastic_friction_locks_a_block_to_its_walls_at_the_viscosity_cap():
    """μ σ / (ρ |D'|) far above the cap: the block is a fluid of viscosity ν_max = 1e4 m²/s held by the walls."""
    u, du, s = _viscoplastic(1e6, floating=False, nu_max=1e4)
    final = (u + du)[s]
    assert np.abs(final).max() < 0.02 * np.abs(u[s]).max()


def test_viscoplastic_sliding_layer_decelerates_at_the_coulomb_rate():
    """A layer of R rows sliding at U over a floor stops as a block under Coulomb friction.

    The basal shear stress is μ σ_base with the stacking stress σ_base = C_w (W + m g) / l0 of the bottom row,
    W = 2 C_x (R - 1) m g (the binned strip counts 2 C_x columns), so the layer of mass ρ R l0 per unit
    area decelerates at a = μ C_w g (2 C_x (R - 1) + 1) / R while its bottom row slides. The paper's
    neighbour-mean condition (``implicit``) offers no resistance to the uniform shear above the floor and
    decelerates at less than half this rate (2.25 against 4.68 m/s², measured), so this test separates the two.
    """
    rows, mu, U = 6, 0.4, 0.5
    scene = jaxmps.build_scene("granular-collapse", l0=L0, width=0.4, height=rows * L0, floor_length=1.2, mu=mu,
                               friction_stage="viscoplastic", granular_model="paper")
    solid = np.asarray(scene.state.kind) == jaxmps.SOLID
    velocity = np.asarray(scene.state.velocity).copy()
    velocity[solid, 0] = U
    import dataclasses

    scene = dataclasses.replace(scene, state=scene.state.replace(velocity=jnp.asarray(velocity)))
    r = simulate(scene, t_end=0.1, frame_dt=0.01, progress=False)
    t = np.asarray(r.times)
    u = np.asarray(r.frames["velocity"])[:, solid, 0]
    start = np.asarray(scene.state.position)[solid]
    bottom_mid = (start[:, 1] < L0) & (start[:, 0] > 0.1) & (start[:, 0] < 0.3)
    # fit the layer's mean velocity once the shear zone has formed, while the bottom row still slides
    fit = (t > 0.015) & (u[:, bottom_mid].mean(axis=1) > 0.1 * U)
    assert fit.sum() >= 5
    decel = -np.polyfit(t[fit], u[fit].mean(axis=1), 1)[0]
    want = mu * float(scene.params.c_w) * 9.81 * (2 * float(scene.params.c_x) * (rows - 1) + 1) / rows
    assert abs(decel / want - 1) < 0.10, f"deceleration {decel:.2f} m/s², Coulomb {want:.2f} m/s²"
