"""Checkpoint and restart: a run killed halfway and resumed equals an uninterrupted run, bit for bit."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from jaxmps.io import read_trajectory, validate_xdmf

ARGS = ["run", "dam-break", "--l0", "0.02", "--set", "width=0.1", "--set", "height=0.2", "--set", "tank_width=0.3",
        "--set", "tank_height=0.3", "--t-end", "0.3", "--frame-dt", "0.01", "--no-progress", "--no-pictures"]


def _jaxmps(args, env=None):
    cmd = [sys.executable, "-c", "import sys; from jaxmps.cli import main; sys.exit(main(sys.argv[1:]))", *args]
    return subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, **(env or {})}, timeout=600)


@pytest.mark.parametrize("stepping, frames", [(["--fixed-step"], 30), ([], 34)], ids=["fixed", "adaptive"])
def test_killed_run_resumes_to_the_same_trajectory(tmp_path, stepping, frames):
    # frames: 0.3 s at frame_dt 0.01 rounded to whole steps of the fixed dt (5 steps of 2.02 ms) or of the
    # adaptive step's cap (3 steps of 3.03 ms; the default of the fluid dam break)
    args = ARGS + stepping
    full, broken = tmp_path / "full", tmp_path / "broken"
    assert _jaxmps(args + ["--out", str(full)]).returncode == 0
    # Die abruptly (os._exit, like kill -9) after the second of the chunks of 10 frames.
    crashed = _jaxmps(args + ["--out", str(broken)], env={"JAXMPS_TEST_CRASH_AFTER_CHUNKS": "2"})
    assert crashed.returncode == 9
    half = read_trajectory(broken)
    assert half["frames_complete"] == 20  # the frames written before the kill are all there
    resumed = _jaxmps(args + ["--out", str(broken), "--resume"])
    assert resumed.returncode == 0, resumed.stderr
    a, b = read_trajectory(full), read_trajectory(broken)
    assert a["frames_complete"] == b["frames_complete"] == frames
    for key in ("time", "position", "velocity", "pressure"):
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert validate_xdmf(broken / "trajectory.xdmf") == []
    summary = json.loads((broken / "summary.json").read_text())
    assert summary["status"] == "finished" and summary["resumed_from_frame"] == 20


def test_resume_refuses_other_settings(tmp_path):
    out = tmp_path / "run"
    crashed = _jaxmps(ARGS + ["--out", str(out)], env={"JAXMPS_TEST_CRASH_AFTER_CHUNKS": "1"})
    assert crashed.returncode == 9
    other = _jaxmps(ARGS + ["--out", str(out), "--resume", "--set", "mu=0.3"])
    assert other.returncode == 2 and "other settings" in other.stderr
    # the adaptive default and a fixed step at the same dt cap are other settings too
    cap = json.loads((out / "summary.json").read_text())["dt"]
    fixed = _jaxmps(ARGS + ["--out", str(out), "--resume", "--dt", str(cap)])
    assert fixed.returncode == 2 and "other settings" in fixed.stderr


def test_resume_without_checkpoint_is_an_error(tmp_path):
    r = _jaxmps(ARGS + ["--out", str(tmp_path / "none"), "--resume"])
    assert r.returncode == 2 and "nothing to resume" in r.stderr
