import math

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import jaxmps
from jaxmps.cli import parse_sets
from jaxmps.params import make_params
from jaxmps.scenes import Scene
from jaxmps.spec import SolverSpec
from jaxmps.state import make_state
from jaxmps.validation import validate_scene


def test_unknown_scene_suggests():
    with pytest.raises(ValueError, match="dam-break"):
        jaxmps.build_scene("dambreak")


def test_option_typo_is_an_error_with_suggestion():
    with pytest.raises(ValueError, match="Did you mean tank_width"):
        jaxmps.build_scene("dam-break", tank_widht=0.5)
    with pytest.raises(ValueError, match="unknown option"):
        parse_sets("dam-break", ["mu_typo=0.3"])
    with pytest.raises(ValueError, match="expected a number"):
        parse_sets("dam-break", ["mu=abc"])


@pytest.mark.parametrize("name,value,match", [
    ("rho", float("nan"), "rho=nan is not finite"),
    ("rho", -1.0, "rho=-1.0 is out of range"),
    ("nu", float("inf"), "nu=inf is not finite"),
    ("c_w", 1.5, "c_w=1.5 is out of range"),
    ("mu", -0.1, "mu=-0.1 is out of range"),
])
def test_non_finite_or_out_of_range_parameters(name, value, match):
    with pytest.raises(ValueError, match=match):
        make_params(2, **{name: value})


def test_time_step_over_courant_limit():
    with pytest.raises(ValueError, match=r"dt=0.01 s gives a Courant number .* use dt <="):
        jaxmps.build_scene("dam-break", l0=0.01, dt=0.01)


def test_viscous_time_step_limit():
    with pytest.raises(ValueError, match="viscous limit"):
        jaxmps.build_scene("dam-break", l0=0.01, nu=1.0, dt=5e-4)


def test_particles_outside_domain():
    scene = jaxmps.build_scene("hydrostatic", l0=0.02)
    pos = np.asarray(scene.state.position).copy()
    pos[3] = [5.0, 5.0]
    bad = Scene("x", make_state(pos, scene.state.kind), scene.spec, scene.params, scene.info)
    with pytest.raises(ValueError, match=r"outside the domain .* particle 3"):
        validate_scene(bad)


def test_overlapping_particles():
    scene = jaxmps.build_scene("hydrostatic", l0=0.02)
    pos = np.asarray(scene.state.position).copy()
    pos[5] = pos[4] + 0.001
    bad = Scene("x", make_state(pos, scene.state.kind), scene.spec, scene.params, scene.info)
    with pytest.raises(ValueError, match="particles 4 and 5 overlap|particles 5 and 4 overlap"):
        validate_scene(bad)


def test_coincident_particles_overlap_and_a_pair_beyond_half_a_spacing_does_not():
    scene = jaxmps.build_scene("hydrostatic", l0=0.02)
    for offset, overlaps in [(0.0, True), (0.49, True), (0.51, False)]:
        pos = np.asarray(scene.state.position).copy()
        pos[7] = [0.05, 0.35]  # a pair above the water, away from every other particle
        pos[8] = pos[7] + [offset * 0.02, 0.0]
        bad = Scene("x", make_state(pos, scene.state.kind), scene.spec, scene.params, scene.info)
        if overlaps:
            with pytest.raises(ValueError, match="particles 7 and 8 overlap"):
                validate_scene(bad)
        else:
            validate_scene(bad)


def test_spec_rejects_bad_choices():
    with pytest.raises(ValueError, match="pressure_source"):
        SolverSpec(dim=2, l0=0.01, domain_lo=(0, 0), domain_hi=(1, 1), pressure_source="mixd")
    with pytest.raises(ValueError, match="dim"):
        SolverSpec(dim=4, l0=0.01, domain_lo=(0,) * 4, domain_hi=(1,) * 4)
    with pytest.raises(ValueError, match="virtual_pressure.*free_surface='virtual'"):
        SolverSpec(dim=2, l0=0.01, domain_lo=(0, 0), domain_hi=(1, 1), free_surface="dirichlet",
                   virtual_pressure="ghost")
    with pytest.raises(ValueError, match="virtual_pressure"):
        SolverSpec(dim=2, l0=0.01, domain_lo=(0, 0), domain_hi=(1, 1), virtual_pressure="extrapolated")


@pytest.mark.parametrize("name, value, match", [
    ("friction_sweeps", 60.0, r"friction_sweeps=60.0: must be an integer.*friction_sweeps=60"),
    ("cg_max_iter", 2.5, r"cg_max_iter=2.5: must be an integer"),
    ("friction_sweeps", True, r"friction_sweeps=True: must be an integer"),
    ("viscosity", "false", r"viscosity='false': must be True or False"),
    ("gradient_correction", 0, r"gradient_correction=0: must be True or False"),
    ("gradient", 1, r"gradient=1: must be one of the option names"),
    ("cg_tol", "1e-5", r"cg_tol='1e-5': must be a real number"),
])
def test_spec_rejects_values_of_the_wrong_type(name, value, match):
    """A float count would fail inside tracing (``fori_loop`` bounds), a string switch would be truthy."""
    with pytest.raises(ValueError, match=match):
        jaxmps.build_scene("repose", l0=0.02, **{name: value})


def test_spec_takes_numpy_integers_as_python_ints():
    scene = jaxmps.build_scene("repose", l0=0.02, friction_sweeps=np.int64(12), viscosity=np.bool_(False))
    assert type(scene.spec.friction_sweeps) is int and scene.spec.friction_sweeps == 12
    assert scene.spec.viscosity is False


@settings(max_examples=25, deadline=None)
@given(width=st.one_of(st.floats(-1, 0), st.just(float("nan")), st.just(0.0), st.floats(1e-5, 1e-3)),
       l0=st.sampled_from([0.01, 0.02]))
def test_fuzz_bad_sizes_give_value_errors(width, l0):
    with pytest.raises(ValueError):
        jaxmps.build_scene("dam-break", l0=l0, width=width)


@settings(max_examples=15, deadline=None)
@given(l0=st.one_of(st.floats(-1, 0), st.just(float("nan")), st.just(float("inf")), st.floats(0.7, 5.0)))
def test_fuzz_bad_l0(l0):
    with pytest.raises(ValueError):
        jaxmps.build_scene("hydrostatic", l0=l0)


@pytest.mark.parametrize("l0", [2e-5, 1e-9, 1e-320])
def test_a_spacing_that_would_build_too_many_particles_is_an_error_before_anything_is_allocated(l0):
    # 2e-5: each side fits, the column's 1.1e8 particles do not; 1e-9: one side alone is too long;
    # 1e-320: the side over l0 overflows to infinity
    with pytest.raises(ValueError, match=r"l0=.* at most 50,000,000 particles; use a larger l0"):
        jaxmps.build_scene("dam-break", l0=l0)


def test_a_tank_too_large_for_its_spacing_is_an_error_not_an_endless_loop():
    from jaxmps import geometry
    with pytest.raises(ValueError, match="tank .* gives 1,000,00.* particles"):
        geometry.tank((1e4, 1e4), 0.01, wall_layers=1, dummy_layers=2)


@pytest.mark.parametrize("command", ["run", "sweep", "calibrate"])
def test_an_output_folder_that_cannot_be_made_is_an_error_before_any_work(tmp_path, command):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    out = blocker / "out"  # under a file: no folder can be made there
    start = {
        "run": lambda: jaxmps.run_and_record(jaxmps.build_scene("hydrostatic", l0=0.02), out, t_end=0.01,
                                             progress=False),
        "sweep": lambda: jaxmps.sweep("hydrostatic", {"nu": [1e-6]}, t_end=0.01, l0=0.02, out_dir=out),
        "calibrate": lambda: jaxmps.calibrate("repose", {"repose_angle_deg": 25.0}, fit=["mu"], t_end=0.01,
                                              l0=0.02, out_dir=out, progress=False),
    }[command]
    with pytest.raises(ValueError, match="output folder .*a_file.*cannot create it"):
        start()


@settings(max_examples=20, deadline=None)
@given(slope_deg=st.one_of(st.floats(-90, 0), st.floats(90, 1e3), st.just(float("nan")), st.just(float("inf"))),
       height=st.one_of(st.just(0.12), st.floats(-1, 0.02), st.just(float("nan"))))
def test_fuzz_bad_slope_scene(slope_deg, height):
    with pytest.raises(ValueError):
        jaxmps.build_scene("slope", slope_deg=slope_deg, height=height)
