import json

import h5py
import numpy as np
import pytest

from jaxmps.cli import main, parse_value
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
