"""Pictures of runs: particle snapshots, snapshot grids, animations, surge-front curves.

Everything draws on :class:`matplotlib.figure.Figure` objects with the Agg canvas,
never through ``pyplot``'s global state, so this module works headless and does not
change the backend of a notebook that imports it. :func:`snapshot` and
:func:`front_plot` draw on any ``Axes`` (a notebook's included).

Frames are shown in the vertical plane: x–y in 2D, x–z in 3D (the last axis is
vertical; 3D particles are projected along y, nearest drawn last, and only the walls
within the moving particles' depth are drawn, so the front and back walls do not hide
the flow). Walls and dummies are grey, moving particles coloured by kind, pressure or
speed.
"""

from __future__ import annotations

import math
import shutil
import warnings
from pathlib import Path

import numpy as np
from matplotlib import animation as mpl_animation
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .state import DUMMY, FLUID, SOLID, WALL

COLOR_BY = ("kind", "pressure", "speed")
KIND_COLORS = {FLUID: "#1f77b4", SOLID: "#c4873b", WALL: "#7f7f7f", DUMMY: "#c7c7c7"}
FIELD_CMAPS = {"pressure": "viridis", "speed": "plasma"}
FIELD_LABELS = {"pressure": "pressure (Pa)", "speed": "speed (m/s)"}
MAX_ANIMATION_FRAMES = 100


def _new_figure(figsize) -> Figure:
    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig


def _check_color_by(color_by):
    if color_by not in COLOR_BY:
        raise ValueError(f"color_by={color_by!r} is not one of {COLOR_BY}")


def _plane(position: np.ndarray) -> np.ndarray:
    """``[N, 2]`` in-plane coordinates: x–y in 2D, x–z in 3D."""
    return position if position.shape[1] == 2 else position[:, [0, 2]]


def _depth_order(position: np.ndarray) -> np.ndarray:
    """Draw order: in 3D, particles farther along y first so the nearest end on top."""
    if position.shape[1] == 2:
        return np.arange(position.shape[0])
    return np.argsort(-position[:, 1], kind="stable")


def _field(values, color_by, n) -> np.ndarray | None:
    if color_by == "kind":
        return None
    if values is None:
        need = "[N] pressures" if color_by == "pressure" else "[N] speeds or [N, d] velocities"
        raise ValueError(f"color_by={color_by!r} needs values ({need})")
    values = np.asarray(values, np.float64)
    if color_by == "speed" and values.ndim == 2:
        values = np.linalg.norm(values, axis=1)
    if values.shape != (n,):
        raise ValueError(f"values has shape {values.shape}; expected [{n}] for color_by={color_by!r} "
                         + ("(or [N, d] velocities)" if color_by == "speed" else ""))
    return values


def _estimate_l0(plane: np.ndarray, dim: int) -> float:
    """Spacing guess from the bounding box of the drawn particles (area or volume per particle)."""
    n = max(plane.shape[0], 1)
    extent = np.ptp(plane, axis=0) if plane.size else np.ones(2)
    extent = np.where(extent > 0, extent, extent.max() if extent.max() > 0 else 1.0)
    if dim == 3:
        # Projected particles overlap about (N)^(1/3) deep: spacing ~ (area / N^(2/3))^(1/2).
        return float(math.sqrt(extent[0] * extent[1] / n ** (2 / 3)))
    return float(math.sqrt(extent[0] * extent[1] / n))


def _limits(planes: list[np.ndarray], l0: float):
    lo = np.min([p.min(axis=0) for p in planes if p.size], axis=0) - 1.5 * l0
    hi = np.max([p.max(axis=0) for p in planes if p.size], axis=0) + 1.5 * l0
    return (float(lo[0]), float(hi[0])), (float(lo[1]), float(hi[1]))


def _marker_area(ax, l0: float) -> float:
    """Marker area (points²) whose diameter is ``l0`` in data units on an equal-aspect ``ax``."""
    fig = ax.figure
    pos = ax.get_position()
    width_pt = pos.width * fig.get_figwidth() * 72.0
    height_pt = pos.height * fig.get_figheight() * 72.0
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    points_per_unit = min(width_pt / abs(x1 - x0), height_pt / abs(y1 - y0))
    return max((0.95 * l0 * points_per_unit) ** 2, 0.05)


def snapshot(ax, position, kind, values=None, color_by: str = "kind", title: str | None = None,
             l0: float | None = None, *, vmin: float | None = None, vmax: float | None = None,
             limits=None, colorbar: bool = True):
    """Scatter of one frame on ``ax``, particles drawn about ``l0`` wide.

    Args:
        ax: a matplotlib ``Axes``.
        position: ``[N, d]`` positions, d = 2 or 3 (3D is projected on x–z, showing the
            fixed particles within the moving particles' y range).
        kind: ``[N]`` kind codes; walls and dummies are grey, fluid and solid coloured.
        values: ``[N]`` pressures for ``color_by="pressure"``; ``[N]`` speeds or
            ``[N, d]`` velocities for ``"speed"``; unused for ``"kind"``.
        color_by: ``"kind"``, ``"pressure"`` or ``"speed"``.
        title: axes title.
        l0: particle spacing (m), sets the marker size; default estimated from the
            particle count and bounding box.
        vmin, vmax: colour range of the field (default the moving particles' range).
        limits: ``((x0, x1), (y0, y1))`` axis limits (default the particles' box plus a
            margin); give common limits to compare frames.
        colorbar: add a colour bar when colouring by a field.

    Returns:
        The ``PathCollection`` of the moving particles (of the fixed ones when there
        are no moving particles).

    Raises:
        ValueError: for an unknown ``color_by``, missing ``values`` or mismatched shapes.
    """
    _check_color_by(color_by)
    position = np.asarray(position, np.float64)
    kind = np.asarray(kind)
    if position.ndim != 2 or position.shape[1] not in (2, 3):
        raise ValueError(f"position has shape {position.shape}; expected [N, 2] or [N, 3]")
    n, dim = position.shape
    if kind.shape != (n,):
        raise ValueError(f"kind has shape {kind.shape}; expected [{n}] to match position")
    field = _field(values, color_by, n)
    order = _depth_order(position)
    plane = _plane(position)
    moving = kind[order] <= SOLID
    fixed_idx, moving_idx = order[~moving], order[moving]
    if l0 is None:
        l0 = _estimate_l0(plane, dim)
    if dim == 3 and len(moving_idx):
        # Walls in front of and behind the moving particles would cover the picture:
        # keep the fixed particles within the moving particles' depth (the x-z cut).
        y = position[moving_idx, 1]
        fy = position[fixed_idx, 1]
        fixed_idx = fixed_idx[(fy >= y.min() - 0.5 * l0) & (fy <= y.max() + 0.5 * l0)]
    xlim, ylim = limits if limits is not None else _limits([plane], l0)
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)" if dim == 3 else "y (m)")
    fixed = ax.scatter(plane[fixed_idx, 0], plane[fixed_idx, 1], s=1.0, linewidths=0,
                       c=[KIND_COLORS.get(int(k), "#7f7f7f") for k in kind[fixed_idx]] or None, zorder=1)
    if field is None:
        colors = [KIND_COLORS.get(int(k), "#1f77b4") for k in kind[moving_idx]]
        artist = ax.scatter(plane[moving_idx, 0], plane[moving_idx, 1], s=1.0, linewidths=0, c=colors or None,
                            zorder=2)
    else:
        f = field[moving_idx]
        finite = f[np.isfinite(f)]
        lo = vmin if vmin is not None else (float(finite.min()) if finite.size else 0.0)
        hi = vmax if vmax is not None else (float(finite.max()) if finite.size else 1.0)
        if hi <= lo:
            hi = lo + (abs(lo) * 1e-3 or 1.0)
        artist = ax.scatter(plane[moving_idx, 0], plane[moving_idx, 1], s=1.0, linewidths=0, c=f,
                            cmap=FIELD_CMAPS[color_by], vmin=lo, vmax=hi, zorder=2)
        if colorbar:
            ax.figure.colorbar(artist, ax=ax, label=FIELD_LABELS[color_by], shrink=0.85)
    # The colour bar shrinks the axes, so size the markers after it.
    area = _marker_area(ax, l0)
    fixed.set_sizes([area])
    artist.set_sizes([area])
    if title is not None:
        ax.set_title(title)
    return artist if len(moving_idx) or not len(fixed_idx) else fixed


def pile(ax, position, kind, l0: float, *, band=(0.2, 0.8), title: str | None = None, limits=None):
    """A settled pile with its fitted flanks drawn on it (the robust repose-angle fit).

    Args:
        ax: a matplotlib ``Axes``.
        position: ``[N, 2]`` final positions.
        kind: ``[N]`` kind codes.
        l0: particle spacing (m).
        band: fraction of the pile height each flank's fit uses
            (:func:`jaxmps.observables.repose_fit`).
        title: axes title; default the fitted angle(s).
        limits: axis limits (default: the moving particles with a margin of 5 l0).

    Returns:
        the list of flank fits (dicts with ``side``, ``angle_deg``, ``slope``, ``intercept``, ``x_range``).
    """
    from .observables import moving_mask, repose_fit

    position = np.asarray(position, np.float64)
    kind = np.asarray(kind)
    if position.ndim != 2 or position.shape[1] != 2:
        raise ValueError(f"position has shape {position.shape}; pile() draws 2D piles, [N, 2]")
    moving = moving_mask(kind)
    if not moving.any():
        raise ValueError("no moving particles: there is no pile to draw")
    if limits is None:
        p = position[moving]
        limits = ((p[:, 0].min() - 5 * l0, p[:, 0].max() + 5 * l0), (-3 * l0, p[:, 1].max() + 5 * l0))
    snapshot(ax, position, kind, color_by="kind", l0=l0, limits=limits)
    fits = repose_fit(position, kind, l0, band=band)
    for fit in fits:
        x0, x1 = fit["x_range"]
        xs = np.array([x0 - 2 * l0, x1 + 2 * l0])
        ax.plot(xs, fit["slope"] * xs + fit["intercept"], "r-", lw=1.5, zorder=3)
        ax.annotate(f"{fit['angle_deg']:.1f}°", (xs.mean(), fit["slope"] * xs.mean() + fit["intercept"]),
                    textcoords="offset points", xytext=(8 if fit["side"] == "right" else -30, 6), color="r")
    if title is None:
        title = ("repose angle " + ", ".join(f"{f['side']} {f['angle_deg']:.1f}°" for f in fits)) if fits else \
            "no flank to fit"
    ax.set_title(title)
    return fits


# --------------------------------------------------------------------------- trajectories


def _l0_of(traj) -> float | None:
    spec = traj.get("spec") or {}
    info = traj.get("info") or {}
    l0 = spec.get("l0", info.get("l0"))
    return float(l0) if l0 else None


def _values(traj, i, color_by):
    if color_by == "pressure":
        return np.asarray(traj["pressure"][i])
    if color_by == "speed":
        return np.asarray(traj["velocity"][i])
    return None


def _range(traj, indices, color_by):
    """Common colour range of the moving particles over ``indices`` (robust to a few outliers)."""
    if color_by == "kind":
        return None, None
    moving = np.asarray(traj["kind"]) <= SOLID
    vals = []
    for i in indices:
        v = _field(_values(traj, i, color_by), color_by, len(moving))[moving]
        vals.append(v[np.isfinite(v)])
    v = np.concatenate(vals) if vals else np.zeros(0)
    if not v.size:
        return 0.0, 1.0
    lo, hi = np.percentile(v, [0.5, 99.5]) if v.size > 200 else (v.min(), v.max())
    if color_by == "speed":
        lo = 0.0
    return float(lo), float(max(hi, lo + 1e-12))


def _common_limits(traj, indices, l0):
    return _limits([_plane(np.asarray(traj["position"][i], np.float64)) for i in indices], l0)


def _panel_size(limits, width=4.0):
    (x0, x1), (y0, y1) = limits
    aspect = (y1 - y0) / max(x1 - x0, 1e-12)
    return width, float(np.clip(width * aspect, 1.2, 2.5 * width))


def _check_traj(traj):
    for key in ("time", "position", "kind"):
        if key not in traj:
            raise ValueError(f"traj lacks {key!r}; pass the dict of jaxmps.io.read_trajectory")
    if len(traj["time"]) == 0:
        raise ValueError("traj holds no frames; nothing to draw")


def _frame_indices(n_frames: int, n: int) -> np.ndarray:
    """At most ``n`` frame indices spread evenly over ``n_frames``, first and last included."""
    n = max(1, min(int(n), n_frames))
    return np.unique(np.linspace(0, n_frames - 1, n).round().astype(int))


def save_snapshots(out_dir, traj: dict, times=None, color_by: str = "pressure", n: int = 6) -> list[Path]:
    """Writes ``snapshots.png`` (a grid of frames) and ``final.png`` (the last frame) into ``out_dir``.

    Every panel shares the axis limits and the colour range, so frames compare.

    Args:
        out_dir: destination folder (created if missing).
        traj: a trajectory dict as returned by :func:`jaxmps.io.read_trajectory`
            (``time``, ``position``, ``velocity``, ``pressure``, ``kind``; ``spec``
            for l0).
        times: simulated times (s) to show; each picks the nearest frame. Default
            ``n`` frames evenly spaced from the first to the last.
        color_by: ``"pressure"``, ``"speed"`` or ``"kind"``.
        n: number of panels when ``times`` is None.

    Returns:
        ``[snapshots.png, final.png]`` paths.

    Raises:
        ValueError: for an empty trajectory or an unknown ``color_by``.
    """
    _check_color_by(color_by)
    _check_traj(traj)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = np.asarray(traj["time"], np.float64)
    if times is None:
        indices = _frame_indices(len(t), n)
    else:
        times = np.atleast_1d(np.asarray(times, np.float64))
        indices = np.array([int(np.argmin(np.abs(t - x))) for x in times])
    kind = np.asarray(traj["kind"])
    l0 = _l0_of(traj)
    if l0 is None:
        l0 = _estimate_l0(_plane(np.asarray(traj["position"][0], np.float64)), np.shape(traj["position"])[-1])
    limits = _common_limits(traj, np.unique(np.append(indices, len(t) - 1)), l0)
    vmin, vmax = _range(traj, np.unique(np.append(indices, len(t) - 1)), color_by)

    ncols = min(3, len(indices))
    nrows = math.ceil(len(indices) / ncols)
    pw, ph = _panel_size(limits)
    field = color_by != "kind"
    fig = _new_figure((pw * ncols + (1.4 if field else 0.2), ph * nrows + 0.4 * nrows))
    right = 1.0 - (1.3 / fig.get_figwidth() if field else 0.02)
    grid = fig.add_gridspec(nrows, ncols, left=0.6 / fig.get_figwidth(), right=right - 0.02, wspace=0.3,
                            hspace=0.35, bottom=0.5 / fig.get_figheight(), top=1 - 0.35 / fig.get_figheight())
    artist = None
    for p, i in enumerate(indices):
        ax = fig.add_subplot(grid[p // ncols, p % ncols])
        artist = snapshot(ax, traj["position"][i], kind, _values(traj, i, color_by), color_by,
                          title=f"t = {t[i]:.3f} s", l0=l0, vmin=vmin, vmax=vmax, limits=limits, colorbar=False)
    if field and artist is not None:
        cax = fig.add_axes([right + 0.1 / fig.get_figwidth(), 0.15, 0.18 / fig.get_figwidth(), 0.7])
        fig.colorbar(artist, cax=cax, label=FIELD_LABELS[color_by])
    snap_path = out / "snapshots.png"
    fig.savefig(snap_path, dpi=110, bbox_inches="tight")

    last = len(t) - 1
    fig = _new_figure((pw + (1.2 if field else 0.4), ph + 0.6))
    ax = fig.add_subplot()
    snapshot(ax, traj["position"][last], kind, _values(traj, last, color_by), color_by,
             title=f"t = {t[last]:.3f} s", l0=l0, vmin=vmin, vmax=vmax, limits=limits)
    final_path = out / "final.png"
    fig.savefig(final_path, dpi=130, bbox_inches="tight")
    return [snap_path, final_path]


def animate(traj: dict, path, color_by: str = "speed", fps: int = 20, *,
            max_frames: int = MAX_ANIMATION_FRAMES, dpi: int = 80) -> Path:
    """Writes an animation of a trajectory: GIF (Pillow), or MP4 when ffmpeg is installed.

    Long runs are downsampled to at most ``max_frames`` frames, evenly spread.

    Args:
        traj: a trajectory dict as returned by :func:`jaxmps.io.read_trajectory`.
        path: ``.gif`` or ``.mp4`` file. Without ffmpeg an ``.mp4`` request writes a
            ``.gif`` next to it instead (with a warning).
        color_by: ``"speed"``, ``"pressure"`` or ``"kind"``.
        fps: frames per second of the animation.
        max_frames: most frames drawn.
        dpi: resolution.

    Returns:
        The path written.

    Raises:
        ValueError: for an empty trajectory, an unknown ``color_by`` or a suffix other
            than ``.gif``/``.mp4``.
    """
    _check_color_by(color_by)
    _check_traj(traj)
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise ValueError(f"animation path {path} must end in .gif or .mp4")
    if suffix == ".mp4" and shutil.which("ffmpeg") is None:
        path = path.with_suffix(".gif")
        warnings.warn(f"ffmpeg is not installed; writing a GIF to {path} instead of an MP4", stacklevel=2)
        suffix = ".gif"
    path.parent.mkdir(parents=True, exist_ok=True)
    t = np.asarray(traj["time"], np.float64)
    indices = _frame_indices(len(t), max_frames)
    kind = np.asarray(traj["kind"])
    l0 = _l0_of(traj)
    first = np.asarray(traj["position"][indices[0]], np.float64)
    if l0 is None:
        l0 = _estimate_l0(_plane(first), first.shape[1])
    limits = _common_limits(traj, indices, l0)
    vmin, vmax = _range(traj, indices, color_by)
    pw, ph = _panel_size(limits, width=5.0)
    fig = _new_figure((pw + (1.2 if color_by != "kind" else 0.3), ph + 0.7))
    fig.subplots_adjust(left=0.8 / fig.get_figwidth(), bottom=0.55 / fig.get_figheight(), right=0.97,
                        top=1 - 0.35 / fig.get_figheight())
    ax = fig.add_subplot()
    artist = snapshot(ax, first, kind, _values(traj, indices[0], color_by), color_by,
                      title=f"t = {t[indices[0]]:.3f} s", l0=l0, vmin=vmin, vmax=vmax, limits=limits)
    moving_sel = kind <= SOLID

    def update(i):
        pos = np.asarray(traj["position"][i], np.float64)
        order = _depth_order(pos)
        order = order[moving_sel[order]]
        artist.set_offsets(_plane(pos)[order])
        if color_by != "kind":
            artist.set_array(_field(_values(traj, i, color_by), color_by, len(kind))[order])
        elif pos.shape[1] == 3:  # the depth order changes: recolour in the new order
            artist.set_facecolor([KIND_COLORS.get(int(k), "#1f77b4") for k in kind[order]])
        ax.set_title(f"t = {t[i]:.3f} s")

    writer = (mpl_animation.FFMpegWriter(fps=fps) if suffix == ".mp4" else mpl_animation.PillowWriter(fps=fps))
    with writer.saving(fig, str(path), dpi):
        for i in indices:
            if moving_sel.any():
                update(i)
            writer.grab_frame()
    return path


def _is_numerical(name: str) -> bool:
    lowered = name.lower()
    return any(word in lowered for word in ("mps", "sph", "numerical", "simulation", "simulated", "model"))


def front_plot(ax, T, Z, reference: dict | None = None, label: str = "jaxmps"):
    """Surge-front curve ``Z(T)`` against reference curves.

    Args:
        ax: a matplotlib ``Axes``.
        T: ``[F]`` dimensionless times ``t sqrt(2 g / L)``.
        Z: ``[F]`` dimensionless front positions ``x / L``.
        reference: ``{name: (T, Z)}`` or ``{name: (T, Z, style)}`` with style
            ``"experiment"`` (drawn as markers) or ``"numerical"`` (a dashed line).
            Without a style, names mentioning MPS, SPH, numerical or simulation are
            numerical and the rest experiments.
        label: legend label of this run's curve.

    Returns:
        The ``Line2D`` of this run's curve.
    """
    markers = iter("osD^v<>p*h")
    for name, curve in (reference or {}).items():
        if len(curve) == 3:
            rt, rz, style = curve
            if style not in ("experiment", "numerical"):
                raise ValueError(f"reference[{name!r}] style={style!r}: use 'experiment' or 'numerical'")
        elif len(curve) == 2:
            rt, rz = curve
            style = "numerical" if _is_numerical(name) else "experiment"
        else:
            raise ValueError(f"reference[{name!r}] must be (T, Z) or (T, Z, style), got {len(curve)} items")
        if style == "experiment":
            ax.plot(rt, rz, linestyle="none", marker=next(markers, "o"), markersize=5, fillstyle="none", label=name)
        else:
            ax.plot(rt, rz, linestyle="--", linewidth=1.3, label=name)
    (line,) = ax.plot(np.asarray(T), np.asarray(Z), color="black", linewidth=2.0, label=label, zorder=3)
    ax.set_xlabel(r"$T = t\,\sqrt{2g/L}$")
    ax.set_ylabel(r"$Z = x_\mathrm{front}/L$")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    return line


def plot_run(out_dir, color_by: str = "pressure", animation: bool = True) -> list[Path]:
    """Pictures of a run folder: ``snapshots.png``, ``final.png`` and ``animation.gif``.

    Reads at most :data:`MAX_ANIMATION_FRAMES` evenly spread frames of
    ``out_dir/trajectory.h5`` (the command ``jaxmps plot DIR``).

    Args:
        out_dir: a run folder holding ``trajectory.h5``.
        color_by: ``"pressure"``, ``"speed"`` or ``"kind"`` (the animation uses the same).
        animation: also write ``animation.gif``.

    Returns:
        The paths written.

    Raises:
        FileNotFoundError: no ``trajectory.h5`` in ``out_dir``.
        ValueError: the trajectory holds no frames.
    """
    from . import io

    _check_color_by(color_by)
    out = Path(out_dir)
    h5 = io._h5_path(out)
    with io._open_read(h5) as f:
        complete = io._frames_complete(f)
    if complete == 0:
        raise ValueError(f"{h5} holds no complete frames; nothing to plot")
    traj = io.read_trajectory(h5, frames=_frame_indices(complete, MAX_ANIMATION_FRAMES))
    paths = save_snapshots(out, traj, color_by=color_by)
    if animation:
        paths.append(animate(traj, out / "animation.gif", color_by=color_by))
    return paths
