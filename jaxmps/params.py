"""Traced parameters: a pytree of arrays that can be differentiated or vmapped."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Params:
    """Physical parameters of a scene (all traced).

    Attributes:
        rho: ``[]`` density (kg/m³).
        nu: ``[]`` kinematic viscosity of fluid particles (m²/s).
        gravity: ``[dim]`` gravitational acceleration (m/s²).
        dt: ``[]`` time step (s).
        mu: ``[]`` friction coefficient of solid particles.
        c_w: ``[]`` stacking-weight coefficient (the paper's 0.65).
        c_x: ``[]`` half-width of the stacking strip in units of l0.
    """

    rho: jax.Array
    nu: jax.Array
    gravity: jax.Array
    dt: jax.Array
    mu: jax.Array
    c_w: jax.Array
    c_x: jax.Array

    def replace(self, **changes) -> "Params":
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict:
        return {f.name: np.asarray(getattr(self, f.name)).tolist() for f in dataclasses.fields(self)}


SCALAR_FIELDS = ("rho", "nu", "dt", "mu", "c_w", "c_x")


_RANGES = {
    "rho": (lambda v: v > 0, "the density must be positive (kg/m^3), e.g. 1000 for water"),
    "nu": (lambda v: v >= 0, "the kinematic viscosity must be >= 0 (m^2/s), e.g. 1e-6 for water"),
    "dt": (lambda v: v > 0, "the time step must be positive (s)"),
    "mu": (lambda v: v >= 0, "the friction coefficient must be >= 0"),
    "c_w": (lambda v: 0 < v <= 1, "the stacking coefficient must lie in (0, 1]; the paper uses 0.65"),
    "c_x": (lambda v: v > 0, "the strip half-width (in l0) must be positive; default 1.0"),
}


def check_parameter(name: str, value) -> None:
    """Raises ``ValueError`` naming ``name=value`` and the fix where ``value`` (a number or an array, every
    element checked) is not finite or out of the range of scalar parameter ``name`` (one of ``SCALAR_FIELDS``)."""
    arr = np.asarray(value, float)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"parameter {name}={value!r} is not finite; give a finite number")
    ok, why = _RANGES[name]
    if not np.all(ok(arr)):
        raise ValueError(f"parameter {name}={value!r} is out of range: {why}")


def make_params(dim: int, *, rho=1000.0, nu=1e-6, gravity=None, dt=2e-4, mu=0.4, c_w=0.65, c_x=1.0,
                dtype=None) -> Params:
    """Builds validated :class:`Params`.

    Args:
        dim: spatial dimension (sets the default gravity ``[0, -9.81]`` or ``[0, 0, -9.81]``).
        rho, nu, dt, mu, c_w, c_x: see :class:`Params`.
        gravity: ``[dim]`` gravity vector.
        dtype: float dtype of the arrays.

    Raises:
        ValueError: naming the offending value, for non-finite or out-of-range values.
    """
    dtype = dtype or jnp.zeros(()).dtype
    if gravity is None:
        gravity = [0.0] * (dim - 1) + [-9.81]
    values = dict(rho=rho, nu=nu, dt=dt, mu=mu, c_w=c_w, c_x=c_x)
    for name, value in values.items():
        check_parameter(name, value)
    g = np.asarray(gravity, float)
    if g.shape != (dim,) or not np.all(np.isfinite(g)):
        raise ValueError(f"parameter gravity={gravity!r}: need {dim} finite components (m/s^2)")
    return Params(
        rho=jnp.asarray(rho, dtype), nu=jnp.asarray(nu, dtype), gravity=jnp.asarray(g, dtype),
        dt=jnp.asarray(dt, dtype), mu=jnp.asarray(mu, dtype), c_w=jnp.asarray(c_w, dtype),
        c_x=jnp.asarray(c_x, dtype),
    )


def courant_dt(l0: float, speed: float, courant: float) -> float:
    """Time step giving Courant number ``courant`` at ``speed``: ``courant * l0 / speed``."""
    return courant * l0 / max(speed, 1e-12)


def free_fall_speed(height: float, g: float = 9.81) -> float:
    """``sqrt(2 g H)``, the fastest a column of height H can drive the flow."""
    return math.sqrt(2.0 * abs(g) * max(height, 0.0))
