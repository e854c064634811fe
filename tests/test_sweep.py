import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

import jaxmps
from jaxmps.neighbors import make_neighbor_search
from jaxmps.rollout import make_rollout
from jaxmps.sweep import parse_grid, sweep

SCENE = dict(l0=0.02, width=0.1, height=0.2, tank_width=0.3, tank_height=0.3)
GRID = {"nu": [1e-6, 2e-3, 5e-3, 1e-2]}


@pytest.mark.parametrize("vmap_width", ["auto", None, 2])
def test_vmapped_sweep_equals_a_serial_loop(vmap_width):
    """Whole batch vmapped (None), two lockstep groups of two (2), or the CPU default (one member at a time)."""
    rows = sweep("dam-break", GRID, t_end=0.06, shard=False, vmap_width=vmap_width, **SCENE)
    scene = jaxmps.build_scene("dam-break", **SCENE)
    search = make_neighbor_search(scene.spec)
    nbrs = search.allocate(scene.state.position, extra_capacity=8)
    n_steps = int(round(0.06 / float(scene.params.dt)))
    rollout = jax.jit(make_rollout(scene.spec, search, n_steps))
    from jaxmps.sweep import final_observables

    for row in rows:
        final, flags = rollout(scene.state, nbrs, scene.params.replace(nu=jax.numpy.asarray(row["nu"])))
        serial = final_observables(scene, np.asarray(final.position), np.asarray(final.velocity))
        for key, value in serial.items():
            assert row[key] == pytest.approx(value, rel=1e-5, abs=1e-6), key
    # the viscosities do change the flow
    assert len({round(r["max_speed_final"], 6) for r in rows}) == len(rows)


def assert_equal_one_device_sweep(sweeps):
    """Each of ``sweeps`` (lists of rows of GRID to t = 0.04 s) equals the sweep on one device."""
    plain = sweep("dam-break", GRID, t_end=0.04, shard=False, **SCENE)
    for rows in sweeps:
        assert len(rows) == len(plain)
        for a, b in zip(rows, plain):
            for key in b:
                assert a[key] == pytest.approx(b[key], rel=1e-5, abs=1e-6), key


def test_sharded_over_four_host_devices_equals_unsharded(tmp_path):
    """Each device runs its block of the batch: one member at a time (the CPU default) or its whole block
    vmapped (``vmap_width=None``, what a GPU runs)."""
    code = ("import json, jaxmps; from jaxmps.sweep import sweep; import jax; assert len(jax.devices()) == 4; "
            f"print(json.dumps([sweep('dam-break', {GRID!r}, t_end=0.04, shard=True, vmap_width=w, **{SCENE!r}) "
            "for w in ('auto', None)]))")
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    by_width = json.loads(out.stdout.strip().splitlines()[-1])
    assert_equal_one_device_sweep(by_width)


MULTI_PROCESS = """
import json, sys
import jax
jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU collectives across processes
jax.distributed.initialize(coordinator_address=sys.argv[1], num_processes=2, process_id=int(sys.argv[2]))
from jaxmps.sweep import sweep
assert jax.process_count() == 2 and len(jax.devices()) == 2 and len(jax.local_devices()) == 1
rows = sweep("dam-break", {grid!r}, t_end=0.04, out_dir=sys.argv[3], **{scene!r})
print("ROWS " + json.dumps(rows))
"""


def test_two_processes_through_jax_distributed_equal_one(tmp_path):
    """A multi-host sweep as two processes on this machine (``jax.distributed``, one CPU device each): the
    same call, every process gets every member's result, and only the first writes the files."""
    import socket

    import h5py

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        address = f"127.0.0.1:{s.getsockname()[1]}"
    code = MULTI_PROCESS.format(grid=GRID, scene=SCENE)
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    procs = [subprocess.Popen([sys.executable, "-c", code, address, str(i), str(tmp_path / f"out{i}")],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env) for i in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err[-2000:]
    by_process = [json.loads(next(line for line in out.splitlines() if line.startswith("ROWS "))[5:])
                  for out, _ in outs]
    assert_equal_one_device_sweep(by_process)
    with h5py.File(tmp_path / "out0" / "sweep.h5") as f:
        assert int(f.attrs["devices"]) == 2 and len(f["nu"]) == len(GRID["nu"])
    assert not (tmp_path / "out1").exists()


def test_sweep_command_starts_one_host_device_per_core(tmp_path):
    """``jaxmps sweep`` as typed re-starts JAX with a CPU device per usable core (the count is read when
    JAX starts); ``--host-devices 1`` keeps one."""
    import h5py

    from jaxmps.cli import usable_cores

    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    geometry = ["--l0", "0.02", "--set", "width=0.1", "--set", "height=0.2", "--set", "tank_width=0.3",
                "--set", "tank_height=0.3"]
    for option, expected in (([], usable_cores()), (["--host-devices", "1"], 1)):
        out = tmp_path / f"devices{expected}"
        run = subprocess.run([sys.executable, "-m", "jaxmps.cli", "sweep", "dam-break", "--grid", "nu=1e-6,1e-2",
                              "--t-end", "0.01", "--out", str(out), *geometry, *option],
                             capture_output=True, text=True, env=env, timeout=600)
        assert run.returncode == 0, run.stderr[-2000:]
        assert f"on {expected} cpu device" in run.stdout
        with h5py.File(out / "sweep.h5") as f:
            assert int(f.attrs["devices"]) == expected and len(f["nu"]) == 2


def test_sweep_writes_csv_and_resumes_without_rerunning(tmp_path):
    grid = {"nu": [1e-6, 1e-2]}
    rows = sweep("dam-break", grid, t_end=0.02, out_dir=tmp_path, shard=False, **SCENE)
    text = (tmp_path / "sweep.csv").read_text().splitlines()
    assert text[0].startswith("nu,") and "runout_m" in text[0] and len(text) == 3
    import h5py

    with h5py.File(tmp_path / "sweep.h5") as f:  # the scene the members were built from, as in trajectory.h5
        assert json.loads(f.attrs["spec"])["l0"] == SCENE["l0"] and "nu" in json.loads(f.attrs["params"])
        assert json.loads(f.attrs["info"])["granular_model"] == "paper"
    bigger = {"nu": [1e-6, 1e-2, 5e-3]}
    rows2 = sweep("dam-break", bigger, t_end=0.02, out_dir=tmp_path, shard=False, **SCENE)
    assert len(rows2) == 3 and rows2[:2] == [{k: float(v) for k, v in r.items()} for r in rows]


def test_lockstep_groups_are_contiguous_members():
    """A lockstep group holds neighbouring members (a sweep sorts them by parameter): members 0-1, 2-3, ..."""
    from jaxmps.rollout import grouped_runner

    seen = grouped_runner(lambda group: group - group.min(), 2)(jax.numpy.arange(8.0))
    np.testing.assert_array_equal(np.asarray(seen), [0, 1] * 4)


def test_vmap_width_must_divide_the_batch():
    with pytest.raises(ValueError, match="vmap_width=3"):
        sweep("dam-break", GRID, t_end=0.01, shard=False, vmap_width=3, **SCENE)


def test_grid_parsing_and_errors():
    assert parse_grid("mu=0.1:0.4:4") == ("mu", pytest.approx([0.1, 0.2, 0.3, 0.4]))
    assert parse_grid("c_w=0.5,0.65") == ("c_w", [0.5, 0.65])
    with pytest.raises(ValueError, match="start:stop:count"):
        parse_grid("mu=a:b")
    with pytest.raises(ValueError, match="cannot sweep 'dt'"):
        sweep("dam-break", {"dt": [1e-3]}, t_end=0.01, **SCENE)
    # a value no run can take is an error before the batch, not a NaN row after it
    with pytest.raises(ValueError, match=r"sweep member 1 \{'nu': nan\}: parameter nu=nan is not finite"):
        sweep("dam-break", {"nu": [1e-6, float("nan")]}, t_end=0.01, **SCENE)
    with pytest.raises(ValueError, match=r"sweep member 0 \{'nu': -0.001\}: parameter nu=-0.001 is out of range"):
        sweep("dam-break", [{"nu": -1e-3}], t_end=0.01, **SCENE)


def test_sweep_command_line(tmp_path, capsys):
    from jaxmps.cli import main

    rc = main(["sweep", "dam-break", "--grid", "nu=1e-6,1e-2", "--t-end", "0.02", "--out", str(tmp_path),
               "--l0", "0.02", "--set", "width=0.1", "--set", "height=0.2", "--set", "tank_width=0.3",
               "--set", "tank_height=0.3"])
    assert rc == 0
    assert (tmp_path / "sweep.png").stat().st_size > 0
    assert len((tmp_path / "sweep.csv").read_text().splitlines()) == 3
    assert main(["sweep", "dam-break", "--grid", "dt=1e-3", "--t-end", "0.02", "--out", str(tmp_path)]) == 2


def test_samples_and_a_choice_of_observables(tmp_path):
    """Members given one by one (e.g. drawn at random) run as the grid's do; ``observables`` picks columns."""
    samples = [{"nu": 2e-3}, {"nu": 1e-6}]
    rows = sweep("dam-break", samples, t_end=0.02, observables=["runout_m"], shard=False, out_dir=tmp_path, **SCENE)
    grid_rows = sweep("dam-break", {"nu": [1e-6, 2e-3]}, t_end=0.02, shard=False, **SCENE)
    assert [set(r) for r in rows] == [{"nu", "runout_m", "flags"}] * 2
    # run in parameter order (lockstep groups of neighbours), reported in the order given
    assert [r["nu"] for r in rows] == [2e-3, 1e-6]
    assert [float(line.split(",")[0]) for line in (tmp_path / "sweep.csv").read_text().splitlines()[1:]] == [2e-3, 1e-6]
    by_nu = {r["nu"]: r for r in grid_rows}
    for r in rows:
        assert r["runout_m"] == pytest.approx(by_nu[r["nu"]]["runout_m"], rel=1e-6)
    with pytest.raises(ValueError, match="repose_angle_deg"):
        sweep("dam-break", samples, t_end=0.02, observables=["repose_angle_deg"], **SCENE)
    with pytest.raises(ValueError, match="same parameters"):
        sweep("dam-break", [{"nu": 1e-6}, {"mu": 0.3}], t_end=0.02, **SCENE)


def test_a_batch_too_big_for_memory_is_split(tmp_path, monkeypatch):
    """With almost no free memory reported, the whole-batch vmap (memory grows with its width) is halved
    down to one member a batch; the members' results do not change."""
    import importlib

    import h5py

    sweep_module = importlib.import_module("jaxmps.sweep")  # the attribute jaxmps.sweep is the function
    whole = sweep("dam-break", GRID, t_end=0.02, shard=False, vmap_width=None, out_dir=tmp_path / "whole", **SCENE)
    monkeypatch.setattr(sweep_module, "available_bytes_per_device", lambda devices: 1000)
    split = sweep("dam-break", GRID, t_end=0.02, shard=False, vmap_width=None, out_dir=tmp_path / "split", **SCENE)
    for name, expected in (("whole", len(GRID["nu"])), ("split", 1)):
        with h5py.File(tmp_path / name / "sweep.h5") as f:
            assert int(f.attrs["batch_size"]) == expected
    for a, b in zip(split, whole):
        for key in b:
            assert a[key] == pytest.approx(b[key], rel=1e-5, abs=1e-6), key


def test_sweep_command_line_with_samples_and_observables(tmp_path):
    from jaxmps.cli import main

    samples = tmp_path / "samples.csv"
    samples.write_text("nu\n1e-6\n5e-3\n")
    out = tmp_path / "out"
    rc = main(["sweep", "dam-break", "--samples", str(samples), "--observable", "final_height_m", "--t-end", "0.02",
               "--out", str(out), "--l0", "0.02", "--set", "width=0.1", "--set", "height=0.2",
               "--set", "tank_width=0.3", "--set", "tank_height=0.3"])
    assert rc == 0
    lines = (out / "sweep.csv").read_text().splitlines()
    assert lines[0] == "nu,final_height_m,flags" and len(lines) == 3
    assert main(["sweep", "dam-break", "--samples", str(samples), "--grid", "nu=1e-6", "--t-end", "0.02"]) == 2


def test_sweep_plot_draws_a_heatmap_for_a_full_two_parameter_grid(tmp_path):
    import matplotlib.image

    from jaxmps.sweep import plot_sweep

    grid = [dict(mu=m, c_w=c, repose_angle_deg=30 * m * c, flags=0) for m in (0.1, 0.3, 0.5) for c in (0.5, 0.65)]
    rng = np.random.default_rng(0)
    samples = [dict(mu=float(a), c_w=float(b), runout_m=float(a + b), flags=0) for a, b in rng.uniform(0.1, 0.8, (20, 2))]
    widths = []
    for rows in (grid, samples):
        path = plot_sweep(tmp_path, rows, ["mu", "c_w"])
        widths.append(matplotlib.image.imread(path).shape[1])
    assert widths[0] > 1.5 * widths[1]  # the grid's figure has the heatmap beside the lines


def test_settling_members_stop_early_with_the_same_deposit():
    """``settle_speed``: each member stops at rest; its deposit is the one a run to t_end leaves."""
    small = dict(l0=0.02, width=0.1, height=0.2, floor_length=0.6, granular_model="paper")  # measured in it
    grid = {"mu": [0.4, 0.8]}
    early = sweep("granular-collapse", grid, t_end=1.5, shard=False, settle_speed=2e-3, **small)
    full = sweep("granular-collapse", grid, t_end=1.5, shard=False, **small)
    settled = [r["settled_at_s"] for r in early]
    assert all(0.2 < t < 1.5 for t in settled), settled
    assert settled[1] < settled[0]  # the rougher pile comes to rest sooner
    for e, f in zip(early, full):
        assert e["max_speed_final"] < 2e-3 and "settled_at_s" not in f
        for key in ("runout_m", "final_height_m"):
            assert abs(e[key] - f[key]) < 0.05 * small["l0"], (key, e[key], f[key])
    with pytest.raises(ValueError, match="settle_speed"):
        sweep("granular-collapse", grid, t_end=1.5, settle_speed=0.0, **small)
