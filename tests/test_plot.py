"""Pictures: snapshots, snapshot grids, animations, front plots, plot_run — on tiny synthetic frames."""

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from PIL import Image

from jaxmps import plot
from jaxmps.io import TrajectoryWriter
from jaxmps.params import Params
from jaxmps.scenes import Scene
from jaxmps.spec import SolverSpec
from jaxmps.state import DUMMY, FLUID, SOLID, WALL, ParticleState

PNG = b"\x89PNG\r\n\x1a\n"


def fake_traj(dim=2, frames=5, l0=0.01):
    """A column of ``4 × 6`` (× 2 deep in 3D) fluid particles over a floor of walls and dummies, falling."""
    axes = [np.arange(4) * l0] + ([np.arange(2) * l0] if dim == 3 else []) + [np.arange(6) * l0 + l0]
    column = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, dim)
    floor_axes = [np.arange(-2, 8) * l0] + ([np.arange(2) * l0] if dim == 3 else []) + [np.array([0.0, -l0])]
    floor = np.stack(np.meshgrid(*floor_axes, indexing="ij"), -1).reshape(-1, dim)
    kind = np.concatenate([np.full(len(column), FLUID), np.where(floor[:, -1] == 0, WALL, DUMMY)]).astype(np.int32)
    kind[0] = SOLID
    t = np.arange(frames) * 0.02
    position = np.repeat(np.concatenate([column, floor])[None], frames, axis=0)
    velocity = np.zeros_like(position)
    moving = kind <= SOLID
    velocity[:, moving, 0] = 0.5 * t[:, None]
    position[:, moving, 0] += 0.25 * t[:, None] ** 2
    pressure = np.tile(1000 * 9.81 * (7 * l0 - position[0, :, -1]), (frames, 1))
    return dict(time=t, position=position, velocity=velocity, pressure=pressure, kind=kind,
                spec=dict(l0=l0), info={})


def new_ax():
    fig = Figure(figsize=(4, 3))
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot()


def assert_png(path):
    data = path.read_bytes()
    assert data[:8] == PNG and len(data) > 1000, path
    with Image.open(path) as im:
        assert im.size[0] > 100 and im.size[1] > 100


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("color_by", ["kind", "pressure", "speed"])
def test_snapshot_draws_a_frame(tmp_path, dim, color_by):
    traj = fake_traj(dim)
    fig, ax = new_ax()
    values = {"kind": None, "pressure": traj["pressure"][2], "speed": traj["velocity"][2]}[color_by]
    artist = plot.snapshot(ax, traj["position"][2], traj["kind"], values, color_by=color_by, title="t", l0=0.01)
    moving = traj["kind"] <= SOLID
    offsets = np.asarray(artist.get_offsets())
    assert len(offsets) == moving.sum()
    # 3D is projected on x-z (the vertical axis last): the drawn points are the x-z pairs.
    expected = traj["position"][2][moving][:, [0, dim - 1]]
    np.testing.assert_allclose(np.sort(offsets, axis=0), np.sort(expected, axis=0))
    assert len(fig.axes) == (1 if color_by == "kind" else 2)  # a colour bar for fields only
    assert ax.get_aspect() == 1.0
    # Markers about l0 wide: sqrt(area) in points equals l0 in points (within the 0.95 factor).
    size = np.sqrt(artist.get_sizes()[0])
    pos = ax.get_position()
    ppu = min(pos.width * 4 * 72 / np.ptp(ax.get_xlim()), pos.height * 3 * 72 / np.ptp(ax.get_ylim()))
    assert size == pytest.approx(0.95 * 0.01 * ppu, rel=1e-6)
    path = tmp_path / "s.png"
    fig.savefig(path, dpi=80)
    assert_png(path)


def test_snapshot_rejects_bad_arguments():
    traj = fake_traj()
    _, ax = new_ax()
    with pytest.raises(ValueError, match="color_by='velocity'"):
        plot.snapshot(ax, traj["position"][0], traj["kind"], color_by="velocity")
    with pytest.raises(ValueError, match="needs values"):
        plot.snapshot(ax, traj["position"][0], traj["kind"], color_by="pressure")
    with pytest.raises(ValueError, match="kind has shape"):
        plot.snapshot(ax, traj["position"][0], traj["kind"][:3])


@pytest.mark.parametrize("dim", [2, 3])
def test_save_snapshots_writes_grid_and_final(tmp_path, dim):
    paths = plot.save_snapshots(tmp_path, fake_traj(dim, frames=7), n=4)
    assert [p.name for p in paths] == ["snapshots.png", "final.png"]
    for p in paths:
        assert_png(p)


def test_save_snapshots_at_given_times(tmp_path):
    paths = plot.save_snapshots(tmp_path, fake_traj(), times=[0.0, 0.05], color_by="kind")
    for p in paths:
        assert_png(p)


def test_frame_indices_downsample_evenly():
    idx = plot._frame_indices(1000, 100)
    assert len(idx) == 100 and idx[0] == 0 and idx[-1] == 999
    assert np.all(np.diff(idx) > 0)
    assert list(plot._frame_indices(5, 100)) == [0, 1, 2, 3, 4]


@pytest.mark.parametrize("dim", [2, 3])
def test_animate_writes_a_gif(tmp_path, dim):
    path = plot.animate(fake_traj(dim, frames=12), tmp_path / "a.gif", max_frames=6, fps=10)
    assert path == tmp_path / "a.gif"
    with Image.open(path) as im:
        assert im.format == "GIF" and im.n_frames == 6


def test_animate_mp4_falls_back_to_gif_without_ffmpeg(tmp_path, monkeypatch):
    monkeypatch.setattr(plot.shutil, "which", lambda name: None)
    with pytest.warns(UserWarning, match="ffmpeg"):
        path = plot.animate(fake_traj(3), tmp_path / "a.mp4", color_by="kind", max_frames=2)
    assert path == tmp_path / "a.gif"
    with Image.open(path) as im:
        assert im.n_frames == 2


def test_animate_rejects_other_formats(tmp_path):
    with pytest.raises(ValueError, match=".gif or .mp4"):
        plot.animate(fake_traj(), tmp_path / "a.avi")


def test_front_plot_markers_for_experiments_lines_for_numerical():
    fig, ax = new_ax()
    T = np.linspace(0, 3, 20)
    line = plot.front_plot(ax, T, 1 + T, {"Koshizuka & Oka 1996 (MPS)": (T, 1 + 0.9 * T),
                                          "Martin & Moyce 1952": (T[::4], 1 + 1.1 * T[::4]),
                                          "mine": (T, T, "numerical")})
    lines = {l.get_label(): l for l in ax.get_lines()}
    assert line is lines["jaxmps"] and lines["jaxmps"].get_linestyle() == "-"
    assert lines["Martin & Moyce 1952"].get_linestyle() == "None" and lines["Martin & Moyce 1952"].get_marker() != "None"
    assert lines["Koshizuka & Oka 1996 (MPS)"].get_linestyle() == "--"
    assert lines["mine"].get_linestyle() == "--"
    with pytest.raises(ValueError, match="style"):
        plot.front_plot(ax, T, T, {"x": (T, T, "dots")})


def _write_run(out, traj):
    n, dim = traj["position"].shape[1:]
    state = ParticleState(position=traj["position"][0].astype(np.float32), velocity=np.zeros((n, dim), np.float32),
                          pressure=np.zeros(n, np.float32), kind=traj["kind"], material=np.zeros(n, np.int32),
                          time=np.zeros((), np.float32))
    spec = SolverSpec(dim=dim, l0=0.01, domain_lo=(-0.1,) * dim, domain_hi=(0.2,) * dim)
    one = np.ones((), np.float32)
    params = Params(rho=1000 * one, nu=1e-6 * one, gravity=np.zeros(dim, np.float32), dt=1e-3 * one, mu=one,
                    c_w=0.65 * one, c_x=one)
    scene = Scene(name="tiny", state=state, spec=spec, params=params, info={})
    with TrajectoryWriter(out, scene) as writer:
        writer.write({k: traj[k] for k in ("time", "position", "velocity", "pressure")},
                     {"flags": np.zeros(len(traj["time"]), np.int32)})


def test_plot_run_reads_the_folder(tmp_path):
    _write_run(tmp_path, fake_traj(frames=4))
    paths = plot.plot_run(tmp_path, color_by="speed", animation=True)
    assert sorted(p.name for p in paths) == ["animation.gif", "final.png", "snapshots.png"]
    for p in paths:
        assert p.exists() and p.stat().st_size > 1000
    with pytest.raises(FileNotFoundError, match="trajectory.h5"):
        plot.plot_run(tmp_path / "missing")


def test_pile_draws_both_fitted_flanks():
    """A lattice heap with 25° flanks: pile() fits both flanks near 25° and draws one line per flank."""
    l0, t = 0.01, np.tan(np.radians(25.0))
    pts = [((i + 0.5) * l0, (j + 0.5) * l0) for i in range(60) for j in range(int(max(0.14 - abs((i + 0.5) * l0 - 0.3) * t, 0) / l0))]
    position = np.array(pts)
    kind = np.full(len(position), SOLID)
    fig = Figure(figsize=(6, 3))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    fits = plot.pile(ax, position, kind, l0)
    assert sorted(f["side"] for f in fits) == ["left", "right"]
    assert all(abs(f["angle_deg"] - 25.0) < 2.0 for f in fits)
    assert len(ax.lines) == 2 and "25" in ax.get_title()
    with pytest.raises(ValueError, match="no moving particles"):
        plot.pile(ax, position, np.full(len(position), WALL), l0)
