"""Scenes: plain functions returning an initial state, a static spec and parameters.

Every scene takes its sizes as keyword arguments; :func:`build_scene` takes a
scene name and options (``--set name=value`` on the command line), sends each
option to the scene, the parameters or the spec, and rejects unknown names.
"""

from __future__ import annotations

import dataclasses
import difflib
import inspect
import math
from typing import Any, Callable

import jax.numpy as jnp
import numpy as np

from . import geometry
from .kernels import lattice_geometry
from .params import Params, free_fall_speed, make_params
from .spec import SolverSpec
from .state import DUMMY, FLUID, SOLID, ParticleState, make_state

MATERIALS = ("fluid", "solid")


@dataclasses.dataclass(frozen=True)
class Scene:
    """A ready-to-run scene.

    Attributes:
        name: scene name.
        state: initial :class:`ParticleState`.
        spec: static :class:`SolverSpec`.
        params: traced :class:`Params`.
        info: plain-Python description (geometry, reference lengths, defaults) that
            observables and the driver use; JSON-serialisable.
    """

    name: str
    state: ParticleState
    spec: SolverSpec
    params: Params
    info: dict


def _layers(re_max: float, wall_layers: int = 2) -> tuple[int, int]:
    total = int(math.ceil(re_max))
    return wall_layers, max(total - wall_layers, 0)


def default_dt(l0: float, speed: float, nu: float = 0.0, courant: float = 0.2) -> float:
    """Courant-limited time step ``C l0 / u`` with ``C = 0.2``, also within the viscous limit ``0.2 l0²/ν``."""
    dt = courant * l0 / max(speed, 1e-6)
    if nu > 0:
        dt = min(dt, 0.2 * l0**2 / nu)
    return float(f"{dt:.3g}")


def _assemble(name, l0, dim, moving_position, moving_kind, tank_size, material, nu, dt, speed_scale, info,
              spec_options, param_options, dtype):
    spec_options = dict(spec_options)
    re_max = max(spec_options.get("re_density", 2.1), spec_options.get("re_gradient", 2.1),
                 spec_options.get("re_laplacian", 3.1))
    wall_layers, dummy_layers = _layers(re_max)
    wall_position, wall_kind = geometry.tank(tank_size, l0, wall_layers, dummy_layers, _lattice(spec_options))
    order = np.argsort(wall_kind, kind="stable")  # walls, then dummies last (see SolverSpec.n_dummy)
    wall_position, wall_kind = wall_position[order], wall_kind[order]
    position = np.concatenate([moving_position, wall_position])
    kind = np.concatenate([moving_kind, wall_kind])
    layers = wall_layers + dummy_layers
    margin = (layers + 2) * l0
    lo = tuple(float(-margin) for _ in range(dim))
    hi = tuple(float(s + margin) for s in tank_size[:-1]) + (float(2.0 * tank_size[-1] + margin),)
    solid = material == "solid"
    spec_defaults = dict(
        dim=dim, l0=l0, domain_lo=lo, domain_hi=hi,
        # Solids: gradient on the Laplacian's radius. The stacking friction locks deep particles while
        # the P = 0 surface particles above fall onto them; pairs close to ~0.57 l0, where the 2.1 l0
        # gradient's w/r² is ~4x stiffer than the PPE Laplacian assumes, and the projection then
        # overshoots with growing, sign-alternating pressure (15 -> 36 -> 108 kPa in three steps at
        # l0 = 0.01, mu = 0.4). One radius for div(grad) and the Laplacian keeps the projection from
        # overshooting.
        **({"re_gradient": spec_options.get("re_laplacian", 3.1)} if material == "solid" else {}),
        viscosity=not solid, has_fluid=not solid, has_solid=solid,
        friction="stacking" if solid else "none", n_dummy=int((wall_kind == DUMMY).sum()),
    )
    spec_defaults.update(spec_options)
    spec = SolverSpec(**spec_defaults)
    if dt is None:
        dt = default_dt(l0, speed_scale, 0.0 if solid else nu)
    params = make_params(dim, nu=nu, dt=dt, **param_options, dtype=dtype)
    from .validation import validate_scene

    state = make_state(position, kind, dtype=dtype)
    info = dict(info, scene=name, l0=l0, dim=dim, material=material, tank_size=list(tank_size),
                wall_layers=wall_layers, dummy_layers=dummy_layers, speed_scale=speed_scale)
    scene = Scene(name=name, state=state, spec=spec, params=params, info=info)
    validate_scene(scene)
    return scene


def _lattice(spec_options) -> str:
    """The arrangement the scene lays its particles out on: the spec's ``lattice`` (default square)."""
    return (spec_options or {}).get("lattice", "square")


def dam_break(*, l0: float = 0.005, width: float = 0.15, height: float = 0.30, tank_width: float = 0.60,
              tank_height: float = 0.45, depth: float = 0.1, dim: int = 2, material: str = "fluid",
              nu: float = 1e-6, dt: float | None = None, dtype=None, spec_options=None,
              param_options=None) -> Scene:
    """Dam break (Koshizuka & Oka 1996; the paper's §5 test).

    A column ``width × height`` (× ``depth`` in 3D) stands against the left wall of a
    tank ``tank_width`` wide; at t = 0 it is released. At the defaults (l0 = 5 mm)
    the column holds 30 × 60 = 1,800 particles.

    Args:
        l0: particle spacing (m).
        width, height: column size (m); ``width`` is the reference length L of the front Z = x/L.
        tank_width, tank_height: tank inner size (m).
        depth: column and tank extent along the second axis in 3D (m).
        dim: 2 or 3.
        material: ``"fluid"`` or ``"solid"`` (granular, friction instead of viscosity).
        nu: kinematic viscosity of the fluid (m²/s).
        dt: time step (s); default Courant 0.2 at the free-fall speed ``sqrt(2 g H)``.
    """
    _check_choice("material", material, MATERIALS)
    _check_dim(dim)
    _check_l0(l0)
    if dim == 2:
        column, tank_size = (width, height), (tank_width, tank_height)
    else:
        column, tank_size = (width, depth, height), (tank_width, depth, tank_height)
    if width > tank_width:
        raise ValueError(f"width={width} m exceeds tank_width={tank_width} m; the column must fit in the tank")
    if height > tank_height * 2:
        raise ValueError(f"height={height} m is over twice tank_height={tank_height} m; raise tank_height")
    moving = geometry.block((0.0,) * dim, column, l0, "column", _lattice(spec_options))
    kind = np.full(len(moving), SOLID if material == "solid" else FLUID, np.int32)
    info = dict(column_width=width, column_height=height, default_t_end=1.0 if material == "fluid" else 1.5)
    return _assemble("dam-break", l0, dim, moving, kind, tank_size, material, nu, dt, free_fall_speed(height), info,
                     spec_options or {}, param_options or {}, dtype)


def hydrostatic(*, l0: float = 0.01, width: float = 0.2, height: float = 0.2, tank_height: float | None = None,
                depth: float = 0.1, dim: int = 2, nu: float = 1e-6, dt: float | None = None, dtype=None,
                spec_options=None, param_options=None) -> Scene:
    """Still water of depth ``height`` in a tank ``width`` wide (hydrostatic pressure test).

    Args:
        l0: particle spacing (m).
        width, height: water extent (m); the tank is as wide as the water.
        tank_height: wall height (m), default ``height + 4 l0``.
        depth: extent along the second axis in 3D (m).
        dim: 2 or 3.
        nu: kinematic viscosity (m²/s).
        dt: time step (s); default Courant 0.2 at ``sqrt(2 g H)``.
    """
    _check_dim(dim)
    _check_l0(l0)
    tank_height = height + 4 * l0 if tank_height is None else tank_height
    water = (width, height) if dim == 2 else (width, depth, height)
    tank_size = (width, tank_height) if dim == 2 else (width, depth, tank_height)
    lattice = _lattice(spec_options)
    moving = geometry.block((0.0,) * dim, water, l0, "water", lattice)
    kind = np.full(len(moving), FLUID, np.int32)
    if lattice != "square":  # whole rows: the water's surface is half a row above the top one
        height = float(moving[:, -1].max() + 0.5 * l0 * lattice_geometry(dim, lattice)[1])
    info = dict(water_depth=height, default_t_end=5.0)
    return _assemble("hydrostatic", l0, dim, moving, kind, tank_size, "fluid", nu, dt, free_fall_speed(height), info,
                     spec_options or {}, param_options or {}, dtype)


def granular_collapse(*, l0: float = 0.01, width: float = 0.15, height: float = 0.30, floor_length: float = 0.9,
                      dim: int = 2, dt: float | None = None, dtype=None, spec_options=None,
                      param_options=None) -> Scene:
    """Granular column collapse: a solid column against a back wall released onto a long floor.

    The column ``width × height`` stands against the wall at x = 0; the floor runs to the far wall at
    ``x = floor_length``, which should stay out of reach (run-out is measured from the back wall).
    Friction parameters ``mu``, ``c_w``, ``c_x`` go through ``param_options`` (traced).

    Args:
        l0: particle spacing (m).
        width, height: column size (m).
        floor_length: floor length from the back wall to the far wall (m); must exceed ``width``.
        dim: 2 only (the 3D variant is not set up).
        dt: time step (s); default Courant 0.2 at ``sqrt(2 g H)``.
    """
    info = dict(column_width=width, column_height=height, floor_length=floor_length, back_wall_x=0.0,
                default_t_end=2.0)
    return _solid_column("granular-collapse", l0, dim, width, height, floor_length, 0.0, info, dt, dtype,
                         spec_options, param_options)


def _solid_column(name, l0, dim, width, height, floor_length, x0, info, dt, dtype, spec_options, param_options):
    """A solid column ``width × height`` at ``x = x0`` on a floor of ``floor_length`` (the granular scenes)."""
    _check_l0(l0)
    if dim != 2:
        raise ValueError(f"dim={dim!r}: {name} is set up in 2D only; use dam-break with material='solid' in 3D")
    if not floor_length > width:
        raise ValueError(f"floor_length={floor_length} m must exceed width={width} m: the column must fit on the floor")
    moving = geometry.block((x0, 0.0), (width, height), l0, "column", _lattice(spec_options))
    kind = np.full(len(moving), SOLID, np.int32)
    tank_size = (floor_length, max(height + 4 * l0, 0.1))
    return _assemble(name, l0, dim, moving, kind, tank_size, "solid", 0.0, dt, free_fall_speed(height), info,
                     spec_options or {}, param_options or {}, dtype)


def repose(*, l0: float = 0.01, width: float = 0.12, height: float = 0.12, floor_length: float = 0.8,
           dim: int = 2, dt: float | None = None, dtype=None, spec_options=None, param_options=None) -> Scene:
    """Heap on a free floor: a solid column in the middle of a wide floor collapses into a heap with two flanks.

    The walls stand ``(floor_length - width) / 2`` from either side of the column, far enough that the
    heap's toes do not reach them; the repose angle is measured on both flanks
    (:func:`jaxmps.observables.repose_angle_deg`).

    Args:
        l0: particle spacing (m).
        width, height: the released column (m).
        floor_length: tank width (m); must exceed ``width``.
        dim: 2 only.
        dt: time step (s); default Courant 0.2 at ``sqrt(2 g H)``.
    """
    _check_l0(l0)  # before l0 divides
    x0 = l0 * round((floor_length - width) / 2 / l0)
    info = dict(column_width=width, column_height=height, floor_length=floor_length, column_x0=x0,
                default_t_end=2.0)
    return _solid_column("repose", l0, dim, width, height, floor_length, x0, info, dt, dtype, spec_options,
                         param_options)


def slope(*, l0: float = 0.01, slope_deg: float = 20.0, height: float = 0.12, floor_length: float | None = None,
          dim: int = 2, dt: float | None = None, dtype=None, spec_options=None, param_options=None) -> Scene:
    """A pre-formed heap at rest: does a slope of ``slope_deg`` stand, or does it slump?

    The particles of a lattice under the triangle (or, cut at ``height``, trapezoid) of flank angle
    ``slope_deg`` centred on a floor ``floor_length`` wide start at rest. Where the friction holds
    the slope, nothing moves; where it cannot, the flanks slump to the angle it does hold
    (measure it with :func:`jaxmps.observables.repose_angle_deg`).

    Args:
        l0: particle spacing (m).
        slope_deg: flank angle (degrees), in (0, 90).
        height: crest height (m).
        floor_length: tank width (m); the heap's base must fit on it. Default: the base plus 20 %
            (at least 0.4 m), so slumping flanks have room.
        dim: 2 only.
        dt: time step (s); default Courant 0.2 at ``sqrt(2 g H)``.
    """
    _check_l0(l0)
    if dim != 2:
        raise ValueError(f"dim={dim!r}: slope is set up in 2D only")
    if not (isinstance(slope_deg, (int, float)) and 0 < slope_deg < 90):
        raise ValueError(f"slope_deg={slope_deg!r}: the flank angle must lie strictly between 0 and 90 degrees")
    if not (math.isfinite(height) and height >= 3 * l0):
        raise ValueError(f"height={height!r} m: the heap needs at least three particle rows (>= {3 * l0:g} m)")
    half_base = height / math.tan(math.radians(slope_deg))
    if floor_length is None:
        floor_length = max(0.4, 2.4 * half_base)
    if not 2 * half_base < floor_length:
        raise ValueError(f"slope_deg={slope_deg}, height={height} m: the heap's base ({2 * half_base:.3g} m) does "
                         f"not fit on floor_length={floor_length} m; lengthen the floor or steepen the slope")
    lattice = geometry.block((0.0, 0.0), (floor_length, height), l0, "heap", _lattice(spec_options))
    half_row = 0.5 * l0 * lattice_geometry(dim, _lattice(spec_options))[1]
    centre = 0.5 * floor_length
    inside = lattice[:, 1] + half_row <= height - np.abs(lattice[:, 0] - centre) * math.tan(math.radians(slope_deg))
    moving = lattice[inside]
    kind = np.full(len(moving), SOLID, np.int32)
    info = dict(slope_deg=slope_deg, heap_height=height, floor_length=floor_length,
                default_t_end=1.0)
    return _assemble("slope", l0, dim, moving, kind, (floor_length, max(height + 4 * l0, 0.1)), "solid", 0.0, dt,
                     free_fall_speed(height), info, spec_options or {}, param_options or {}, dtype)


SCENES: dict[str, Callable[..., Scene]] = {
    "dam-break": dam_break,
    "hydrostatic": hydrostatic,
    "granular-collapse": granular_collapse,
    "repose": repose,
    "slope": slope,
}


def _check_choice(name, value, choices):
    if value not in choices:
        raise ValueError(f"{name}={value!r} is not one of {choices}")


def _check_l0(l0):
    if not (isinstance(l0, (int, float)) and math.isfinite(l0) and l0 > 0):
        raise ValueError(f"l0={l0!r} m: the particle spacing must be a positive finite length, e.g. 0.005")


def _check_dim(dim):
    if dim not in (2, 3):
        raise ValueError(f"dim={dim!r}: only 2 and 3 dimensions are supported")


def _suggest(name, candidates):
    close = difflib.get_close_matches(name, candidates, n=3)
    return f" Did you mean {', '.join(close)}?" if close else ""


def scene_options(name: str) -> dict[str, Any]:
    """Every option a scene accepts, with its default: the scene's own, the parameters and the spec's."""
    fn = _scene_fn(name)
    opts = {k: p.default for k, p in inspect.signature(fn).parameters.items()
            if k not in ("spec_options", "param_options", "dtype")}
    for f in dataclasses.fields(Params):
        if f.name not in opts and f.name not in ("dt", "nu"):
            opts[f.name] = inspect.signature(make_params).parameters[f.name].default
    for f in dataclasses.fields(SolverSpec):
        if f.name not in ("dim", "l0", "domain_lo", "domain_hi", "n_dummy"):
            opts.setdefault(f.name, f.default)
    opts["granular_model"] = "auto"
    return opts


def _scene_fn(name):
    if name not in SCENES:
        raise ValueError(f"unknown scene {name!r}; choose one of {sorted(SCENES)}.{_suggest(name, list(SCENES))}")
    return SCENES[name]


ADAPTIVE_COURANT = 0.3
"""Courant number of ``jaxmps run``'s adaptive step, and of its cap at the scene's speed scale."""
ADAPTIVE_MAX_DT_HALVINGS = 4
"""Halvings allowed to ``jaxmps run``'s adaptive step (a chunk that breaks the limit re-runs at half the cap)."""
ADAPTIVE_SCENES = frozenset({"dam-break"})
"""Scenes that ``jaxmps run`` steps adaptively when they hold no solids (see :func:`prefers_adaptive_step`)."""


def prefers_adaptive_step(scene: Scene) -> bool:
    """Whether ``jaxmps run`` steps ``scene`` adaptively by default.

    True for the fluid dam break: there the adaptive step (Courant 0.3 every step, under a cap at
    Courant 0.3 of the free-fall speed) is both faster and closer to Koshizuka & Oka's front than the
    fixed Courant-0.2 step (``benchmarks/results/accuracy_cost_ladders.md``, ``peers_repeats.md``).
    False for scenes with solids and for still water, whose tables were all measured at the fixed step
    (in still water there is no flow for the step to follow; one 6 s run at the Courant-0.3 cap gave
    a max spurious speed of 5.6 % of sqrt(gH) against 3.9 % at the fixed step).
    """
    return scene.name in ADAPTIVE_SCENES and not scene.spec.has_solid


def adaptive_stepping(scene: Scene, courant: float = ADAPTIVE_COURANT,
                      max_dt_halvings: int = ADAPTIVE_MAX_DT_HALVINGS, dt_cap: float | None = None
                      ) -> tuple[Scene, dict]:
    """``scene`` with its time step raised to the adaptive step's cap, and the driver settings for it.

    The cap is ``courant · l0 / u`` at the scene's speed scale ``u`` (the free-fall speed
    ``sqrt(2 g H)`` of a dam break; :func:`default_dt`, so also within the viscous limit), or
    ``dt_cap``. The returned scene is for the host driver, which chooses every step below the cap
    from the state: its ``params.dt`` is the cap, not a step to run at fixed (the fixed step at
    Courant 0.3 trips the Courant guard at the dam break's far-wall impact). Differentiate, sweep
    or calibrate the scene as built, at its own ``dt``.

    Returns:
        ``(scene, settings)``: pass ``settings`` (``adaptive_courant``, ``max_dt_halvings``) to
        :func:`jaxmps.rollout.simulate` or :func:`jaxmps.record.run_and_record`.
    """
    from .validation import validate_scene

    if dt_cap is None:
        nu = float(np.max(np.asarray(scene.params.nu))) if scene.spec.viscosity else 0.0
        dt_cap = default_dt(scene.spec.l0, scene.info["speed_scale"], nu, courant=courant)
    capped = dataclasses.replace(scene, params=scene.params.replace(dt=jnp.asarray(dt_cap, scene.params.dt.dtype)))
    validate_scene(capped)
    return capped, dict(adaptive_courant=courant, max_dt_halvings=max_dt_halvings)


GRANULAR_MODELS: dict[str, dict[str, Any]] = {
    "paper": {},
    "coulomb": dict(friction_stage="pairwise", hard_core_ratio=0.9, gradient_correction=False, c_w=1.0, c_x=0.5,
                    friction_sweeps=60, hard_core_sweeps=10, static_friction_ratio=1.3),
}
"""Option sets that ``granular_model`` names (docs/model.md, *Granular friction*).

``"coulomb"`` (beyond the paper; what :func:`build_scene` gives a scene with solids unless told
otherwise): friction between contact pairs (``friction_stage="pairwise"``, 60 sweeps), a hard core at
0.9 l0 solved with the contacts (10 sweeps), no gradient correction, one column's load as the normal
force (``C_w = 1``, ``C_x = 0.5``) and static friction 1.3 times kinetic. Its μ = 0.4 column stands against
the back wall with a slope near tan⁻¹ μ, its deposits come near tan θ = μ (18.5°, 34.0°, 42.1° at μ = 0.4,
0.6, 0.8 at the paper's spacing) and its settled heaps move below 1 mm/s. A step costs about twice the
paper model's.
``"paper"``: the paper's friction with the stacking weight, ``C_w = 0.65``, under the implicit
static-friction condition (the solver's own defaults; what the scene functions build). Its piles come to
rest, but its columns spread and its deposits lie far below tan θ = μ.
"""

GRANULAR_MODEL_DEFAULT = "auto"
"""``granular_model`` when none is given: ``"coulomb"`` for a scene with solids, ``"paper"`` (no option
changed) for a fluid-only one, whose fluid the coulomb set would change (it turns the gradient correction off)."""


def build_scene(name: str, dtype=None, **options) -> Scene:
    """Builds scene ``name`` with ``options`` routed to the scene, the parameters or the spec.

    ``granular_model`` (``"coulomb"``, ``"paper"`` or ``"auto"``, see :data:`GRANULAR_MODELS`) sets a
    group of friction options at once; an option given explicitly overrides the group's value. ``"auto"``
    (the default) is ``"coulomb"`` when the scene holds solid particles and ``"paper"`` otherwise; the
    scene's ``info["granular_model"]`` records which.

    Raises:
        ValueError: for an unknown scene or option name (with suggestions), or a bad value.
    """
    fn = _scene_fn(name)
    model = options.pop("granular_model", GRANULAR_MODEL_DEFAULT)
    names = [GRANULAR_MODEL_DEFAULT, *GRANULAR_MODELS]
    if model not in names:
        raise ValueError(f"granular_model={model!r}: choose one of {names} ('coulomb': pairwise Coulomb contacts "
                         f"with a hard core; 'paper': the paper's friction; 'auto', the default: 'coulomb' when "
                         f"the scene holds solids).{_suggest(str(model), names)}")
    if model == GRANULAR_MODEL_DEFAULT:
        # built without the friction options first (a pairwise-only one would fail the paper's build); a
        # fluid-only scene built so is final, a scene with solids is built again in the coulomb model
        probe_options = {k: v for k, v in options.items() if k not in GRANULAR_MODELS["coulomb"]}
        probe = _build(name, fn, dtype, probe_options)
        model = "coulomb" if probe.spec.has_solid else "paper"
        if model == "paper" and len(probe_options) == len(options):
            return dataclasses.replace(probe, info=dict(probe.info, granular_model=model))
    scene = _build(name, fn, dtype, {**GRANULAR_MODELS[model], **options})
    return dataclasses.replace(scene, info=dict(scene.info, granular_model=model))


def _build(name, fn, dtype, options) -> Scene:
    scene_args = set(inspect.signature(fn).parameters) - {"spec_options", "param_options", "dtype"}
    param_names = {f.name for f in dataclasses.fields(Params)} - {"dt", "nu"}
    spec_names = {f.name for f in dataclasses.fields(SolverSpec)} - {"dim", "l0", "domain_lo", "domain_hi", "n_dummy"}
    kwargs, spec_options, param_options = {}, {}, {}
    for key, value in options.items():
        if key in scene_args:
            kwargs[key] = value
        elif key in param_names:
            param_options[key] = value
        elif key in spec_names:
            spec_options[key] = value
        else:
            known = sorted(scene_args | param_names | spec_names | {"granular_model"})
            raise ValueError(f"unknown option {key!r} for scene {name!r}.{_suggest(key, known)} "
                             f"Known options: {', '.join(known)}")
    return fn(**kwargs, spec_options=spec_options, param_options=param_options, dtype=dtype)
