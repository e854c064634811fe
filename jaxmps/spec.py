"""Static solver specification: everything that changes the traced graph.

The spec is a frozen, hashable dataclass; two equal specs share one compiled
step. Numbers that can be differentiated or vmapped live in
:class:`jaxmps.params.Params` instead.
"""

from __future__ import annotations

import dataclasses
import math
import numbers

import numpy as np

from .kernels import LATTICES, lattice_constants

PRESSURE_SOURCES = ("mixed", "original")
GRADIENTS = ("min", "cmps")
PROJECTIONS = ("mps", "exact")
FLUID_SOURCE_TIME_COEFFICIENT = 0.32
"""In scenes without solids the mixed source's density term relaxes over ``τ = 0.32 sqrt(l0 / g_n)``
(``g_n`` = 9.81 m/s², a fixed constant): 10.2 ms at l0 = 1 cm, what the customary per-step γ = 0.01 gives
there at dt = 1 ms, and 7.2 ms at 5 mm, where γ = 0.01 meant 4-5 ms. Still water's spurious speed has a
narrow good band of τ that moves to shorter times at finer spacings (docs/model.md, *What sets the
spurious speed*: at 5 mm, 7 and 10 ms gave RMS 0.35 and 0.30 % of sqrt(gH), 5 and 14 ms 0.49 and 1.1 %)."""
STANDARD_GRAVITY = 9.81
FLUID_CG_TOL = 3e-4
"""``cg_tol`` in scenes without solids. On the paper's dam break at l0 = 5 mm it needs 12-13 CG iterations a
step against 19 at 1e-5, and the front stays within the run-to-run scatter of 1e-5's at the fixed and the
adaptive step (1e-3 needs 10-11, but moves the adaptive step's front 0.015 L further from Koshizuka & Oka's
curve); still water keeps its bottom pressure and spurious speed (``benchmarks/cg_tolerance.py``,
``benchmarks/results/cg_tolerance.md``)."""
SOLID_CG_TOL = 1e-5
"""``cg_tol`` in scenes with solids, where every granular table was measured with it."""
RESOLVED_BY_SCENE = {
    "cg_tol": f"{FLUID_CG_TOL:g} without solids, {SOLID_CG_TOL:g} with them",
    "source_time": f"{FLUID_SOURCE_TIME_COEFFICIENT} sqrt(l0 / 9.81 m/s²) without solids, the per-step source_gamma with them",
    "virtual_pressure": "'ghost' without solids, 'zero' with them (or under free_surface='dirichlet')",
}
"""What the spec settings whose default is ``None`` or ``"auto"`` resolve to (``jaxmps scenes`` prints it)."""
FRICTION_MODELS = ("none", "stacking", "pressure")
FRICTION_STAGES = ("projected", "explicit", "implicit", "pairwise", "viscoplastic")
FREE_SURFACES = ("virtual", "dirichlet")
VIRTUAL_PRESSURES = ("auto", "zero", "ghost")
CG_PRECONDITIONERS = ("auto", "jacobi", "multigrid")


def _check_field_types(spec, fail):
    """Counts must be integers, switches booleans, choices strings and the rest real numbers, as the
    fields are annotated: a ``friction_sweeps=60.0`` or a ``viscosity="false"`` would otherwise fail
    deep inside tracing, or silently mean something else. NumPy integers and booleans become Python
    ones (hashing, loop bounds)."""
    for field in dataclasses.fields(spec):
        name, kind, value = field.name, str(field.type), getattr(spec, field.name)
        if kind == "int":
            if isinstance(value, bool) or not isinstance(value, numbers.Integral):
                example = round(value) if isinstance(value, numbers.Real) and math.isfinite(value) else field.default
                fail(name, value, f"must be an integer (a count), e.g. {name}={example}")
            object.__setattr__(spec, name, int(value))
        elif kind == "bool":
            if not isinstance(value, (bool, np.bool_)):
                fail(name, value, "must be True or False")
            object.__setattr__(spec, name, bool(value))
        elif kind == "str":
            if not isinstance(value, str):
                fail(name, value, "must be one of the option names (a string)")
        elif kind in ("float", "float | None"):
            if (value is not None or kind == "float") and (isinstance(value, bool)
                                                           or not isinstance(value, numbers.Real)):
                fail(name, value, "must be a real number")


@dataclasses.dataclass(frozen=True)
class SolverSpec:
    """Static configuration of one MPS scene.

    Attributes:
        dim: spatial dimension, 2 or 3.
        l0: initial particle spacing (m).
        re_density: number-density radius over l0 (also the free-surface test).
        re_gradient: pressure-gradient radius over l0.
        re_laplacian: Laplacian radius over l0 (pressure equation, viscosity, friction direction).
        surface_beta: a particle is a free-surface candidate when ``n* < β n0``.
        surface_count_ratio: second test against interior misdetection: a candidate
            stays on the surface only when it has fewer than this fraction of the
            lattice neighbour count within ``re_density``.
        pressure_source: ``"mixed"`` (velocity divergence + γ-weighted density
            deviation; Tanaka & Masunaga 2010, Lee et al. 2011) or ``"original"``
            (Koshizuka & Oka 1996: density deviation over dt²).
        gradient: pressure-gradient model: ``"min"`` subtracts the neighbourhood
            minimum P̂_i (Koshizuka & Oka 1996); ``"cmps"`` uses the momentum-conserving
            ``(P_i + P_j) - (P̂_i + P̂_j)`` (Khayyer & Gotoh 2008).
        projection: ``"mps"`` (default): the pressure equation's operator is the MPS Laplacian
            (Koshizuka & Oka 1996, eq. 12) and the projection uses ``gradient`` (with
            ``gradient_correction``, ``clamp_negative_pressure``); the Laplacian is not the divergence
            of that gradient, so the projection is approximate. ``"exact"`` (beyond the paper): the
            gradient is the momentum-conserving sum form ``G p_i = d/n0 Σ_j (p_i + p_j) r_ij w_ij/|r_ij|²``
            over the gradient radius (dummies included), the divergence is its negative adjoint
            (:func:`jaxmps.operators.divergence` on the same weights), and the pressure solves
            ``(Gᵀ G + α ρ/dt²) p = ρ/dt (s - D u*)`` (``s`` the mixed source's density target), so
            after the projection ``D u = s`` to CG's tolerance and the pressure step takes kinetic
            energy out instead of feeding it. It replaces ``gradient``, ``gradient_correction`` and
            ``clamp_negative_pressure`` (a clamped pressure would not be a projection), and the
            flagged surface is not shifted (``shifting`` acts on the interior only); it needs
            ``pressure_source="mixed"`` and ``free_surface="dirichlet"``, is for fluid scenes (the
            granular models were measured with the MPS projection), and CG is Jacobi-preconditioned
            (``cg_preconditioner`` "auto" or "jacobi"; the multigrid levels of the MPS Laplacian
            did not lower its iterations). Still water quietens, the dam-break front slows
            (docs/model.md, *The exact projection in the solver*).
        free_surface: ``"virtual"`` (default): every moving particle is solved for, and
            the part of its Laplacian neighbourhood that is empty below the surface
            threshold (``β n0 - n``, where positive) is filled with virtual particles at
            zero pressure (space potential particles, Tsukamoto et al. 2016): ``P = 0``
            moves about one spacing outside the fluid, the surface pressure varies
            continuously instead of switching with the surface flag, and surface
            particles push on each other. ``"dirichlet"``: particles flagged as free
            surface get ``P = 0`` (Koshizuka & Oka 1996). Walls always keep the flag.
        virtual_pressure: the pressure of ``free_surface="virtual"``'s virtual particles:
            ``"zero"`` puts ``P = 0`` at their weighted mean height, about 1.2 spacings above
            the surface row, so still water carries about one spacing of extra head (+5.6 %
            bottom pressure at 20 rows); ``"ghost"`` gives them the pressure extrapolated
            linearly to zero half a spacing above the surface row
            (:func:`jaxmps.kernels.flat_surface_ghost_table`), which makes it hydrostatic
            (0.981-0.983 without shifting, 0.975-0.977 with) but, without shifting, doubles
            the spurious speed. ``"auto"`` (default): ``"ghost"`` in scenes without
            solids, ``"zero"`` in scenes with solids, whose measured results (repose angles,
            calibrations) were all made with ``"zero"`` (see ``docs/model.md``).
        gradient_correction: multiply the pressure gradient by the corrective matrix
            ``C_i = (d/n0 Σ w r⊗r/|r|²)^-1`` (Khayyer & Gotoh 2011), which makes it exact
            for linear pressure fields on truncated (free-surface) neighbourhoods.
        clamp_negative_pressure: set negative solved pressures to zero (customary in MPS).
        source_gamma: weight γ of the density-deviation term in the mixed source, per step
            (``γ ρ/dt² (n - n0)/n0``): used where ``source_time`` resolves to per-step (below).
        source_time: relaxation time τ (s) of the mixed source's density-deviation term, which
            is then ``ρ/τ² (n - n0)/n0`` whatever the time step (γ = (dt/τ)² per step). ``None``
            (default): ``FLUID_SOURCE_TIME_COEFFICIENT · sqrt(l0 / 9.81 m/s²)`` in scenes without
            solids (10 ms at l0 = 1 cm, 7 ms at 5 mm), and the per-step ``source_gamma`` in scenes
            with solids (every granular table was measured with it); ``0``: the per-step
            ``source_gamma`` in every scene. Still water's spurious speed is set by τ, not by dt:
            at a fixed γ, halving dt doubles it (docs/model.md).
        surface_density_scale: factor on the mixed source's density-deviation term in the rows
            with a virtual-particle deficit (``free_surface="virtual"``: the free-surface rows),
            whose ``n < n0`` is the kernel's truncation as much as expansion. 1 (default): the
            term as in the interior. 0.5 quietens still water at l0 = 1 cm and dt = 1 ms (max
            spurious speed 3.2-4.3 % of sqrt(gH) against 5.1-6.0 %) but not at dt / 2, and 0
            makes it far noisier (30 %), so it is not the default (docs/model.md).
        source_relaxation: relaxation coefficient of the original source, ``b = c ρ/dt² (n* - n0)/n0``;
            0.2 is the customary value of published MPS codes (the Koshizuka-lab sample code,
            MPS-Basic). 1.0 is the literal 1996 form, which blows up in the dam break with
            zero-pressure virtual particles: at l0 = 1 cm it stopped on the Courant guard by
            t = 0.05 s at every Courant number tried (0.05-0.2), with particles at hundreds of
            m/s. With the fluid default (``virtual_pressure`` ghost) and shifting it runs the
            dam break to 0.26 s (one run).
        compressibility: artificial compressibility α (1/Pa) on the diagonal of the
            pressure equation; keeps the operator positive definite.
        cg_tol: relative residual at which conjugate gradients stops; ``None`` (default):
            ``FLUID_CG_TOL`` (3e-4) in scenes without solids, ``SOLID_CG_TOL`` (1e-5) with them
            (see :attr:`cg_tol_model`).
        cg_max_iter: iteration cap of conjugate gradients.
        cg_tangent_tol: relative residual of the derivative solves of the pressure equation (the
            tangent solve of forward mode, the adjoint solve of reverse mode); ``None`` uses
            ``cg_tol``. Derivatives need less than the pressure itself: the calibration objective
            (:func:`jaxmps.calibrate.make_objective`) sets 1e-3.
        cg_preconditioner: ``"multigrid"``: Jacobi plus a coarse correction by aggregation
            multigrid on a regular grid of ``4 l0`` cells over the domain box
            (:mod:`jaxmps.multigrid`), built anew each step; CG iterations stay nearly flat
            with resolution (dam break: 22 per step at 3k particles, 26 at 47k). ``"jacobi"``:
            the diagonal alone (74 and 198). ``"auto"`` (default): multigrid for scenes of at
            least ``pressure.MULTIGRID_MIN_ROWS`` (2,000) pressure rows, Jacobi below, where
            the coarse levels cost more than the iterations they save (measured crossover
            between 1,640 and 2,408 rows; 41 % slower at 758).
        collision_ratio: pairs closer than this times l0 and approaching collide.
        restitution: coefficient of restitution of the collision model.
        hard_core_ratio: solid grains are impenetrable within this times l0
            (:func:`jaxmps.physics.collision.hard_core`, beyond the paper): at the end of each step
            a solid particle closer than that to a solid or wall partner stops approaching it and
            is moved out by part of the overlap. 0 (default) leaves it out of the trace; fluids
            never take part. Without it solid particles close up to 0.6-0.7 l0 in vertical chains
            with gaps between them; 0.9 keeps the packing isotropic (``docs/model.md``).
        hard_core_sweeps: 1 (default): each hard-core contact removes its approach on its own, in
            one sweep; more: the contacts' approach is removed together by that many projected
            Jacobi sweeps (a grain resting on two wall particles otherwise leaves the step moving
            away from them, :func:`jaxmps.physics.collision.hard_core`).
        fluid_hard_core_ratio: the same hard core for fluid particles (beyond the paper; 0, the
            default, leaves it out of the trace): at the end of each step a fluid particle closer than
            this times l0 to a fluid or wall partner stops approaching it and is moved out by part
            of the overlap. A stabiliser of the still-water noise, at the cost of a slower dam-break
            front at coarse spacings: 0.97 lowers the RMS spurious speed of the test column by a
            third and moves the front 0.06 L further from Koshizuka & Oka's curve at l0 = 1 cm,
            0.003 L at 5 mm (``docs/model.md``, *What sets the spurious speed*).
        viscosity: trace the viscous term (fluid scenes with ν > 0).
        friction: ``"none"``, ``"stacking"`` (the paper's stacking-weight normal force)
            or ``"pressure"`` (Coulomb friction with the solved pressure).
        friction_stage: ``"implicit"`` (default): after the pressure projection, the
            static-friction condition (a solid particle moves with its neighbours unless the
            force needed exceeds ``μ N_i``) is solved for the whole solid body by
            ``friction_sweeps`` projected Jacobi sweeps; settled piles stay at rest.
            ``"explicit"`` (the paper's order): friction joins gravity in the explicit
            prediction, from the velocities at the start of the step, capped by the relative
            speed; it only relaxes relative motion already present, acts like a bounded
            viscosity, and lets slopes creep. ``"projected"``: the explicit formula applied once
            to the projected velocities (same cap, same creep). ``"pairwise"``: after the
            projection, equal and opposite tangential impulses between contact pairs, each capped
            by ``μ`` times the pair's normal load (Coulomb friction at contacts), solved by
            ``friction_sweeps`` projected Jacobi sweeps.
            ``"viscoplastic"`` (beyond the paper): after the projection, Coulomb friction as a
            plastic viscosity ``ν = μ σ / (ρ |D'|)`` (``σ`` the normal stress: stacking weight per
            particle face, or the pressure), capped at ``plastic_nu_max`` and solved implicitly
            by CG; unlike the neighbour-mean condition it resists uniform shear, so a sliding
            layer decelerates at the Coulomb rate.
        friction_sweeps: projected Jacobi sweeps of the ``"implicit"`` and ``"pairwise"`` friction solves.
        static_friction_ratio: static over kinetic friction coefficient of the ``"pairwise"`` solve
            (beyond the paper). A contact whose two sides moved apart by less than ``0.1 |g| dt`` at
            the start of the step sticks and carries this ratio times ``μ`` times its load; sliding
            contacts carry ``μ``. 1 (default) leaves it out of the trace.
        plastic_nu_max: cap of the ``"viscoplastic"`` plastic viscosity (m²/s), where the material
            barely deforms; larger values stiffen the linear solve.
        plastic_max_iter: CG iteration cap of the ``"viscoplastic"`` solve (its tolerance is :attr:`cg_tol_model`).
        stacking_includes_self: the stacking weight ``W_i`` counts particle ``i``'s own weight
            besides the weight above it (the load on the contacts beneath ``i``). With the paper's
            strictly-above reading (False) a surface particle has no friction at all, the free
            surface is a frictionless boundary, and the bulk shears under it without resistance.
            With ``friction="pressure"`` it adds the half particle between the centre (where ``P``
            lives) and the lower face, ``ρ |g| l0 / 2``: without it the P ≈ 0 rows of a thin layer
            slide without friction and a spread heap never stops.
        shifting: strength ``C`` of particle shifting (:mod:`jaxmps.physics.shifting`): after
            the projection each fluid particle moves ``-C l0² (d/n0) Σ_j r_ij w_ij / |r_ij|²``,
            away from where its neighbours crowd (tangentially at the free surface), at most
            0.1 l0 per step. 0.01 (default) keeps still water's particles evenly spaced and halves
            its spurious speed (max 5.3-5.7 % of sqrt(gH) against 10-13 % without, at l0 = 1 cm);
            0 leaves it out of the trace. Solids are never shifted.
        has_fluid: the scene contains fluid particles.
        has_solid: the scene contains solid (granular) particles.
        domain_lo: lower corner of the region particles live in (m).
        domain_hi: upper corner (m). Particles outside are reported; the neighbour
            search still sees them correctly (positions are projected into the box).
        neighbor_skin: extra search distance over l0 so lists survive several steps.
        courant_max: a step whose ``max|u| dt / l0`` exceeds this raises an error flag.
        lattice: the initial arrangement the lattice constants (n0, λ, the neighbour count, the
            ghost table) are taken from, :data:`jaxmps.kernels.LATTICES`: ``"square"`` (default;
            Koshizuka & Oka 1996) or ``"hexagonal"`` (triangular in 2D, face-centred cubic in 3D,
            the same volume ``l0^d`` per particle). The scenes lay their particles out on it.
            Still water laid out on the close-packed lattice is half as noisy and no longer
            chaotic; the front of the paper's dam break stays within its target (docs/model.md,
            *A close-packed start*).
        hide_dry_walls: leave the wall and dummy particles that lie more than half a spacing above
            the highest fluid particle of a fluid particle's neighbourhood out of its pair terms
            (number density, free surface, gradient, Laplacian, viscosity, shifting) for the step:
            a wall above the water is air to the fluid (:mod:`jaxmps.physics.dry_walls`; beyond
            the paper). The collision model and the hard cores still see them. Off by default;
            for open tanks (a lid above the fluid would be hidden from its pressure). With
            ``lattice="hexagonal"`` and ``surface_beta=0.9`` it holds the test's still water
            below 1 % of sqrt(gH) (docs/model.md, *A close-packed start*).
        n_dummy: number of dummy particles, stored last in the particle arrays. Their
            rows are never evaluated (they only enter the number density of others),
            which in 3D skips over half of all particles.
    """

    dim: int
    l0: float
    domain_lo: tuple[float, ...]
    domain_hi: tuple[float, ...]
    re_density: float = 2.1
    re_gradient: float = 2.1
    re_laplacian: float = 3.1
    surface_beta: float = 0.97
    surface_count_ratio: float = 0.85
    pressure_source: str = "mixed"
    gradient: str = "min"
    projection: str = "mps"
    free_surface: str = "virtual"
    virtual_pressure: str = "auto"
    gradient_correction: bool = True
    clamp_negative_pressure: bool = True
    source_gamma: float = 0.01
    source_time: float | None = None
    surface_density_scale: float = 1.0
    source_relaxation: float = 0.2
    compressibility: float = 0.45e-9
    cg_tol: float | None = None
    cg_max_iter: int = 400
    cg_tangent_tol: float | None = None
    cg_preconditioner: str = "auto"
    collision_ratio: float = 0.7
    restitution: float = 0.2
    hard_core_ratio: float = 0.0
    hard_core_sweeps: int = 1
    fluid_hard_core_ratio: float = 0.0
    viscosity: bool = True
    friction: str = "none"
    friction_stage: str = "implicit"
    friction_sweeps: int = 30
    static_friction_ratio: float = 1.0
    plastic_nu_max: float = 50.0
    plastic_max_iter: int = 400
    stacking_includes_self: bool = True
    has_fluid: bool = True
    has_solid: bool = False
    shifting: float = 0.01
    lattice: str = "square"
    hide_dry_walls: bool = False
    neighbor_skin: float = 0.6
    courant_max: float = 0.5
    n_dummy: int = 0

    def __post_init__(self):
        def fail(name, value, why):
            raise ValueError(f"SolverSpec.{name}={value!r}: {why}")

        _check_field_types(self, fail)
        if self.dim not in (2, 3):
            fail("dim", self.dim, "only 2 and 3 dimensions are supported")
        if not (math.isfinite(self.l0) and self.l0 > 0):
            fail("l0", self.l0, "the particle spacing must be a positive finite length in metres")
        if len(self.domain_lo) != self.dim or len(self.domain_hi) != self.dim:
            fail("domain_lo/domain_hi", (self.domain_lo, self.domain_hi), f"need {self.dim} coordinates each")
        for lo, hi in zip(self.domain_lo, self.domain_hi):
            if not hi > lo:
                fail("domain_hi", self.domain_hi, "every upper corner coordinate must exceed the lower one")
        for name in ("re_density", "re_gradient", "re_laplacian"):
            value = getattr(self, name)
            if not 1.0 < value <= 5.0:
                fail(name, value, "radius ratios r_e/l0 must lie in (1, 5]; 2.1 and 3.1 are customary")
        if not 0.5 < self.surface_beta < 1.0:
            fail("surface_beta", self.surface_beta, "use a threshold in (0.5, 1); 0.97 is customary")
        if not 0.0 <= self.surface_count_ratio <= 1.0:
            fail("surface_count_ratio", self.surface_count_ratio, "must lie in [0, 1] (0 disables the test)")
        if self.pressure_source not in PRESSURE_SOURCES:
            fail("pressure_source", self.pressure_source, f"choose one of {PRESSURE_SOURCES}")
        if self.friction_stage not in FRICTION_STAGES:
            fail("friction_stage", self.friction_stage, f"choose one of {FRICTION_STAGES}")
        if self.friction_sweeps < 1:
            fail("friction_sweeps", self.friction_sweeps, "need at least one sweep (30 is the default)")
        if not (math.isfinite(self.plastic_nu_max) and self.plastic_nu_max > 0):
            fail("plastic_nu_max", self.plastic_nu_max, "the plastic viscosity cap must be a positive finite m²/s")
        if self.plastic_max_iter < 1:
            fail("plastic_max_iter", self.plastic_max_iter, "need at least one CG iteration")
        if self.gradient not in GRADIENTS:
            fail("gradient", self.gradient, f"choose one of {GRADIENTS}")
        if self.lattice not in LATTICES:
            fail("lattice", self.lattice, f"choose one of {LATTICES}")
        if self.projection not in PROJECTIONS:
            fail("projection", self.projection, f"choose one of {PROJECTIONS}")
        if self.projection == "exact" and self.pressure_source != "mixed":
            fail("projection", self.projection, "the exact projection solves for the mixed source's divergence "
                 "and density target; set pressure_source='mixed'")
        if self.projection == "exact" and self.free_surface != "dirichlet":
            fail("projection", self.projection, "the exact projection fixes P = 0 on the flagged free surface; "
                 "set free_surface='dirichlet' (virtual particles are not part of its gradient)")
        if self.projection == "exact" and self.has_solid:
            fail("projection", self.projection, "the exact projection is for fluid scenes: the granular models "
                 "were measured with the MPS projection; use projection='mps' with solids")
        if self.projection == "exact" and self.cg_preconditioner == "multigrid":
            fail("cg_preconditioner", self.cg_preconditioner, "the exact projection's CG is Jacobi-preconditioned; "
                 "use cg_preconditioner='auto' or 'jacobi' with projection='exact'")
        if self.free_surface not in FREE_SURFACES:
            fail("free_surface", self.free_surface, f"choose one of {FREE_SURFACES}")
        if self.virtual_pressure not in VIRTUAL_PRESSURES:
            fail("virtual_pressure", self.virtual_pressure, f"choose one of {VIRTUAL_PRESSURES}")
        if self.virtual_pressure == "ghost" and self.free_surface != "virtual":
            fail("virtual_pressure", self.virtual_pressure, "virtual particles exist only with "
                 "free_surface='virtual'; use virtual_pressure='auto' or 'zero' with free_surface='dirichlet'")
        if not (math.isfinite(self.shifting) and 0.0 <= self.shifting <= 0.1):
            fail("shifting", self.shifting, "the shifting strength must lie in [0, 0.1]; 0.01 is the default, "
                 "0 turns it off (0.1 already raises still water's spurious speed)")
        if self.friction not in FRICTION_MODELS:
            fail("friction", self.friction, f"choose one of {FRICTION_MODELS}")
        if not 0.0 <= self.source_gamma <= 1.0:
            fail("source_gamma", self.source_gamma, "must lie in [0, 1]; 0.01-0.2 are usual")
        if self.source_time is not None and not (math.isfinite(self.source_time) and self.source_time >= 0.0):
            fail("source_time", self.source_time, "the density term's relaxation time must be a finite time in s, "
                 "> 0 (the fluid default is 0.01 at l0 = 1 cm), 0 for the per-step source_gamma, or None for the "
                 "default")
        if not (math.isfinite(self.surface_density_scale) and 0.0 <= self.surface_density_scale <= 2.0):
            fail("surface_density_scale", self.surface_density_scale, "the factor on the surface rows' density term "
                 "must lie in [0, 2]; 1 (the default) leaves the term as in the interior")
        if not 0.0 < self.source_relaxation <= 1.0:
            fail("source_relaxation", self.source_relaxation, "must lie in (0, 1]; 0.2 is customary")
        if not self.compressibility >= 0.0:
            fail("compressibility", self.compressibility, "must be >= 0 (1/Pa)")
        if self.cg_tol is not None and not 0.0 < self.cg_tol < 1.0:
            fail("cg_tol", self.cg_tol, "the relative CG tolerance must lie in (0, 1), or None for the scene's default")
        if self.cg_tangent_tol is not None and not 0.0 < self.cg_tangent_tol < 1.0:
            fail("cg_tangent_tol", self.cg_tangent_tol, "the relative tolerance must lie in (0, 1), or None for cg_tol")
        if self.cg_preconditioner not in CG_PRECONDITIONERS:
            fail("cg_preconditioner", self.cg_preconditioner, f"choose one of {CG_PRECONDITIONERS}")
        if self.cg_max_iter < 1:
            fail("cg_max_iter", self.cg_max_iter, "need at least one iteration")
        if not 0.0 <= self.collision_ratio < 1.0:
            fail("collision_ratio", self.collision_ratio, "must lie in [0, 1) (0 disables collisions)")
        if not 0.0 <= self.restitution <= 1.0:
            fail("restitution", self.restitution, "must lie in [0, 1]")
        if not 0.0 <= self.hard_core_ratio < 1.0:
            fail("hard_core_ratio", self.hard_core_ratio, "must lie in [0, 1) (0 disables the hard core; 0.9 is "
                 "measured in docs/model.md)")
        if not 0.0 <= self.fluid_hard_core_ratio < 1.2:
            fail("fluid_hard_core_ratio", self.fluid_hard_core_ratio, "must lie in [0, 1.2) (0 disables the fluid "
                 "hard core; 0.97 is measured in docs/model.md)")
        if not 1.0 <= self.static_friction_ratio <= 3.0:
            fail("static_friction_ratio", self.static_friction_ratio,
                 "static over kinetic friction must lie in [1, 3] (1, the default, is one coefficient)")
        if self.static_friction_ratio != 1.0 and self.friction_stage != "pairwise":
            fail("static_friction_ratio", self.static_friction_ratio,
                 "only the pairwise friction solve has contacts that stick; set friction_stage='pairwise'")
        if self.hard_core_sweeps < 1:
            fail("hard_core_sweeps", self.hard_core_sweeps, "need at least one sweep (1 is the default)")
        if self.neighbor_skin < 0:
            fail("neighbor_skin", self.neighbor_skin, "must be >= 0 (in units of l0)")
        if self.n_dummy < 0:
            fail("n_dummy", self.n_dummy, "must be >= 0")
        if self.friction != "none" and not self.has_solid:
            fail("friction", self.friction, "friction acts on solid particles; the scene has none (set friction='none')")

    @property
    def virtual_pressure_model(self) -> str:
        """``virtual_pressure`` with ``"auto"`` resolved: ``"ghost"`` without solids, else ``"zero"``."""
        if self.virtual_pressure != "auto":
            return self.virtual_pressure
        return "ghost" if self.free_surface == "virtual" and not self.has_solid else "zero"

    @property
    def cg_tol_model(self) -> float:
        """``cg_tol`` with ``None`` resolved: ``FLUID_CG_TOL`` without solids, ``SOLID_CG_TOL`` with them."""
        if self.cg_tol is not None:
            return self.cg_tol
        return SOLID_CG_TOL if self.has_solid else FLUID_CG_TOL

    @property
    def source_time_model(self) -> float | None:
        """``source_time`` with ``None`` resolved: the relaxation time τ (s) of the mixed source's density
        term, or ``None`` where it is the per-step ``source_gamma``."""
        if self.source_time is None:
            return None if self.has_solid else FLUID_SOURCE_TIME_COEFFICIENT * math.sqrt(self.l0 / STANDARD_GRAVITY)
        return self.source_time if self.source_time > 0 else None

    # Lattice constants, computed from a perfect lattice (see kernels.lattice_constants).
    @property
    def n0_density(self) -> float:
        return lattice_constants(self.dim, self.re_density, self.lattice)[0]

    @property
    def n0_gradient(self) -> float:
        return lattice_constants(self.dim, self.re_gradient, self.lattice)[0]

    @property
    def n0_laplacian(self) -> float:
        return lattice_constants(self.dim, self.re_laplacian, self.lattice)[0]

    @property
    def lambda_laplacian(self) -> float:
        """λ of the Laplacian radius in m² (lattice value times l0²)."""
        return lattice_constants(self.dim, self.re_laplacian, self.lattice)[1] * self.l0**2

    @property
    def count0_density(self) -> int:
        return lattice_constants(self.dim, self.re_density, self.lattice)[2]

    @property
    def cutoff(self) -> float:
        """Largest interaction radius (m)."""
        return max(self.re_density, self.re_gradient, self.re_laplacian) * self.l0

    def replace(self, **changes) -> "SolverSpec":
        return dataclasses.replace(self, **changes)
