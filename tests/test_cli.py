import json
import re

import h5py
import numpy as np
import pytest

from jaxmps.cli import main, parse_sets, parse_value
from jaxmps.io import validate_xdmf


def test_run_writes_every_output(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["run", "hydrostatic", "--l0", "0.02", "--t-end", "0.1", "--frame-dt", "0.02", "--out", str(out),
               "--no-progress", "--set", "width=0.16"])
    assert rc == 0
    for name in ("trajectory.h5", "trajectory.xdmf", "summary.json", "snapshots.png", "final.png"):
        assert (out / name).stat().st_size > 0, name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "finished"
    assert summary["particles"]["fluid"] == 8 * 10
    assert summary["frames"] == 5 and summary["steps"] > 0
    assert "bottom_pressure_ratio" in summary["observables"]
    # the auto settings as run: a fluid scene's CG tolerance, density-term relaxation time, ghost pressures
    assert summary["spec"]["cg_tol"] is None and summary["spec_resolved"]["cg_tol"] == 3e-4
    assert summary["spec_resolved"]["source_time"] > 0 and summary["spec_resolved"]["virtual_pressure"] == "ghost"
    assert validate_xdmf(out / "trajectory.xdmf") == []
    with h5py.File(out / "trajectory.h5", "r", libver="latest", swmr=True) as f:
        assert f["position"].shape[0] == 5 and f["position"].shape[2] == 2
        assert f["pressure"].shape == f["position"].shape[:2]
        assert set(np.unique(f["kind"][:])) == {0, 2, 3}
        assert "spec" in f.attrs and "params" in f.attrs
        assert np.all(np.diff(f["time"][:]) > 0)


def test_typo_in_set_is_an_error_with_a_suggestion(tmp_path, capsys):
    rc = main(["run", "dam-break", "--l0", "0.02", "--out", str(tmp_path), "--set", "tank_widht=0.5"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "tank_widht" in err and "tank_width" in err


def test_bad_value_is_an_error(tmp_path, capsys):
    rc = main(["run", "dam-break", "--l0", "-0.01", "--out", str(tmp_path)])
    assert rc == 2
    assert "l0=-0.01" in capsys.readouterr().err


def test_help_lists_scenes(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    out = capsys.readouterr().out
    assert "dam-break" in out and "hydrostatic" in out and "--set" in out


def test_scenes_lists_options_and_what_auto_defaults_resolve_to(capsys):
    assert main(["scenes"]) == 0
    out = capsys.readouterr().out
    assert "dam-break:" in out and "    mu = " in out
    assert "    cg_tol = None  # 0.0003 without solids, 1e-05 with them" in out
    assert "    virtual_pressure = 'auto'  # 'ghost' without solids" in out


def test_parse_value_types():
    assert parse_value("true", False) is True
    assert parse_value("3", 1) == 3
    assert parse_value("0.5", 1.0) == 0.5
    assert parse_value("solid", "fluid") == "solid"
    with pytest.raises(ValueError):
        parse_value("maybe", True)


@pytest.mark.parametrize("extra, adaptive, halvings, courant_of_dt", [
    ([], 0.3, 4, 0.3),                                        # the fluid dam break's default: adaptive under the C0.3 cap
    (["--max-dt-halvings", "2"], 0.3, 2, 0.3),
    (["--fixed-step"], None, 0, 0.2),                         # the scene's own fixed step
    (["--dt", "1e-3"], None, 0, None),                        # an explicit dt is a fixed step
    (["--dt", "1e-3", "--adaptive-courant", "0.25"], 0.25, 0, None),  # ... or the cap of an asked-for adaptive step
    (["--set", "material=solid"], None, 0, 0.2),              # solids: fixed, as every granular table was measured
])
def test_run_chooses_the_adaptive_step_only_for_the_fluid_dam_break(extra, adaptive, halvings, courant_of_dt):
    from jaxmps.cli import build_parser, run_stepping
    from jaxmps.scenes import build_scene

    args = build_parser().parse_args(["run", "dam-break", "--l0", "0.02", *extra])
    options = parse_sets("dam-break", args.set) | {"l0": 0.02} | ({"dt": args.dt} if args.dt else {})
    scene = build_scene("dam-break", **options)
    stepped, got_adaptive, got_halvings = run_stepping(scene, args)
    assert (got_adaptive, got_halvings) == (adaptive, halvings)
    dt, speed = float(stepped.params.dt), stepped.info["speed_scale"]
    if courant_of_dt is None:
        assert dt == pytest.approx(args.dt)
    else:
        assert speed * dt / 0.02 == pytest.approx(courant_of_dt, rel=0.01)
    assert stepped.params.nu == scene.params.nu and stepped.state is scene.state


def test_hydrostatic_keeps_its_fixed_step():
    from jaxmps.cli import build_parser, run_stepping
    from jaxmps.scenes import build_scene

    scene = build_scene("hydrostatic", l0=0.02)
    stepped, adaptive, halvings = run_stepping(scene, build_parser().parse_args(["run", "hydrostatic"]))
    assert stepped is scene and adaptive is None and halvings == 0


def test_fixed_step_and_adaptive_courant_together_is_an_error(tmp_path, capsys):
    rc = main(["run", "dam-break", "--l0", "0.02", "--out", str(tmp_path), "--fixed-step", "--adaptive-courant", "0.3"])
    assert rc == 2 and "--fixed-step" in capsys.readouterr().err


def test_an_output_folder_that_cannot_be_made_is_an_error_before_the_run(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    rc = main(["run", "dam-break", "--l0", "0.02", "--t-end", "0.01", "--out", str(blocker / "run")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "output folder" in err and "a_file" in err and "choose a folder you can write to" in err


SMALL_DAM_BREAK = ["--l0", "0.02", "--set", "width=0.1", "--set", "height=0.2", "--set", "tank_width=0.3", "--set",
                   "tank_height=0.3", "--frame-dt", "0.02", "--no-progress", "--no-pictures"]


def test_default_dam_break_run_records_its_adaptive_step(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["run", "dam-break", *SMALL_DAM_BREAK, "--t-end", "0.2", "--out", str(out)])
    assert rc == 0
    assert re.search(r"surge front vs Koshizuka & Oka MPS: mean \|dZ\| = \d\.\d{3} L over \d+ of its points",
                     capsys.readouterr().out)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["adaptive_courant"] == 0.3 and summary["max_dt_halvings"] == 4
    assert summary["dt"] == pytest.approx(0.3 * 0.02 / summary["info"]["speed_scale"], rel=0.01)
    with h5py.File(out / "trajectory.h5", "r") as f:
        frame_dt = f["diagnostics/dt"][:]
    # the column starts at rest, stepping at the cap; the accelerating front shortens the step below it
    assert frame_dt[0] == pytest.approx(summary["dt"], rel=1e-5)
    assert frame_dt.min() < 0.8 * summary["dt"]
    assert summary["diagnostics"]["courant_max"] <= 0.3 * 1.05


def test_a_dam_break_too_short_for_the_front_comparison_says_so(tmp_path, capsys):
    # T = t sqrt(2g/L) reaches the comparison's first point, 0.4, at t = 0.029 s for L = 0.1 m
    assert main(["run", "dam-break", *SMALL_DAM_BREAK, "--t-end", "0.02", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "no figure, the run ends before T = t sqrt(2g/L) reaches 0.4" in out and "nan" not in out


def test_adaptive_stepping_raises_the_cap_and_leaves_the_scene_as_built():
    from jaxmps.scenes import adaptive_stepping, build_scene

    scene = build_scene("dam-break", l0=0.02)
    capped, settings = adaptive_stepping(scene)
    assert settings == dict(adaptive_courant=0.3, max_dt_halvings=4)
    assert float(capped.params.dt) == pytest.approx(0.3 * 0.02 / scene.info["speed_scale"], rel=2e-3)
    assert float(scene.params.dt) == pytest.approx(0.2 * 0.02 / scene.info["speed_scale"], rel=2e-3)
    assert capped.params.dt.dtype == scene.params.dt.dtype
    assert float(adaptive_stepping(scene, dt_cap=1e-3)[0].params.dt) == pytest.approx(1e-3)
    with pytest.raises(ValueError, match="Courant number"):  # a cap past the input check's Courant 0.4
        adaptive_stepping(scene, dt_cap=0.01)


def test_commands_keep_compiled_rollouts_in_a_user_cache(tmp_path, monkeypatch):
    """``jaxmps run`` stores its compiled executables under ``$XDG_CACHE_HOME/jaxmps`` unless
    ``JAX_COMPILATION_CACHE_DIR`` is set; an empty value switches the cache off."""
    import os
    import subprocess
    import sys

    import jax

    from jaxmps.cli import use_compilation_cache

    command = [sys.executable, "-m", "jaxmps.cli", "run", "hydrostatic", "--l0", "0.02", "--t-end", "0.02",
               "--no-progress", "--no-pictures", "--set", "width=0.16", "--out", str(tmp_path / "run")]
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_PERSISTENT") and k != "JAX_COMPILATION_CACHE_DIR"}
    env.update(XDG_CACHE_HOME=str(tmp_path / "cache"), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    run = subprocess.run(command, capture_output=True, text=True, env=env, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    assert list((tmp_path / "cache" / "jaxmps" / "jax-compilation").glob("*"))
    # switched off: the folder is '' and JAX's setting is left as it was
    before = jax.config.jax_compilation_cache_dir
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", "")
    assert use_compilation_cache() == "" and jax.config.jax_compilation_cache_dir == before


def test_solid_run_reports_granular_observables_and_stops_once_settled(tmp_path, capsys):
    """A run with solids writes the angle of repose with its flanks, run-out, height at the back wall and
    settle time into ``summary.json`` and draws the fitted pile; ``--settle-speed`` ends it once settled
    (a pre-formed 20° heap at μ = 0.8, which holds, in the default coulomb model)."""
    out = tmp_path / "slope"
    rc = main(["run", "slope", "--l0", "0.02", "--t-end", "2.0", "--set", "mu=0.8", "--set", "slope_deg=20",
               "--settle-speed", "2e-3", "--out", str(out), "--no-progress"])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    seen = summary["observables"]
    assert summary["stopped_settled"] and summary["t_reached"] < 2.0
    assert summary["info"]["granular_model"] == "coulomb"  # the default for a scene with solids
    printed = capsys.readouterr().out
    assert "granular model coulomb" in printed
    assert 10.0 < seen["repose_angle_deg"] < 25.0 and {f["side"] for f in seen["repose_flanks"]} == {"left", "right"}
    assert seen["settle_time_s"] is not None and seen["settle_time_s"] <= summary["t_reached"]
    assert seen["runout_m"] > 0 and "surge_front" not in seen
    assert (out / "pile.png").stat().st_size > 0 and "angle of repose" in printed
    assert main(["run", "slope", "--l0", "0.02", "--settle-speed", "-1", "--out", str(tmp_path / "bad")]) == 2
    assert "settle_speed=-1.0" in capsys.readouterr().err
