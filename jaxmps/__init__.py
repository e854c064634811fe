"""jaxmps: a differentiable MPS particle solver for fluids and dry granular solids, on JAX."""

from . import observables
from .calibrate import calibrate
from .neighbors import make_neighbor_search
from .params import Params, make_params
from .record import run_and_record
from .rollout import SimulationError, make_rollout, simulate
from .scenes import SCENES, Scene, build_scene, dam_break, granular_collapse, hydrostatic, repose
from .spec import SolverSpec
from .sweep import sweep
from .state import DUMMY, FLUID, SOLID, WALL, ParticleState, make_state
from .step import StepDiagnostics, make_step

__version__ = "0.1.0"
