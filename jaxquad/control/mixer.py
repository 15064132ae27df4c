"""Control allocation: collective thrust and body torque to rotor speeds, giving up yaw first,
then roll and pitch, thrust last when the rotors saturate."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxquad._eager import one_program
from jaxquad._pytree import pytree_dataclass
from jaxquad.control.common import _matvec, _Replace
from jaxquad.multirotor.params import Params
from jaxquad.multirotor.rotors import allocation_matrix
from jaxquad.multirotor.state import _safe_sqrt

Array = jax.Array


@pytree_dataclass
class Mixer(_Replace):
    """Control allocation: collective thrust and body torque -> rotor speeds.

    Attributes:
      matrix: (4, R) allocation matrix A, (T, L, M, N) = A @ w**2 (`jaxquad.allocation_matrix`).
      pinv: (R, 4) its Moore-Penrose pseudo-inverse, computed once by `make_mixer`.
      w2_min, w2_max: () bounds on w**2, (rad/s)^2 (rotor_speed_min**2, rotor_speed_max**2;
        w2_max is inf for unbounded rotors).
      lead: () rotor-lag compensation gain (0: none; see below).

    Allocation (`__call__`), with u = w**2 and P = pinv, in order of priority:

    1. thrust: u = P[:, 0] T, with T clipped to the range every rotor can deliver;
    2. roll and pitch: add s (P[:, 1] L + P[:, 2] M) with the largest s in [0, 1] that keeps
       every rotor within [w2_min, w2_max] (the roll/pitch torque keeps its direction and is
       scaled down only if it does not fit);
    3. yaw: add s' P[:, 3] N, again with the largest s' in [0, 1] that fits.

    Unsaturated, the result is exactly u = P @ (T, L, M, N), which reproduces the wrench
    exactly for any layout whose A has full row rank (quad, hexa, octo). Saturated, yaw is
    given up first, then roll and pitch; thrust last. w = sqrt(u) (grad-safe at 0).

    Rotor lag: given the measured rotor speeds w_m, the command leads the desired speeds,
    ``w_cmd = w + lead (w - w_m)``, clipped to the rotor speed bounds. For a first-order lag
    of time constant tau this makes the rotors follow w with the time constant
    tau / (1 + lead) while the command stays within the bounds.
    """

    matrix: Array
    pinv: Array
    w2_min: Array
    w2_max: Array
    lead: Array

    @property
    def num_rotors(self) -> int:
        return self.matrix.shape[-1]

    def wrench(self, w: Array) -> Array:
        """(4,) thrust and body torque (T, L, M, N) that rotor speeds (R,) produce (nominal)."""
        return _matvec(self.matrix, w * w)

    def __call__(self, thrust: Array, torque: Array, rotor_speed: Array | None = None) -> Array:
        """(R,) rotor speed commands, rad/s, for a collective thrust () N and body torque (3,)
        N m; with the measured rotor_speed (R,), lag-compensated (see the class notes)."""
        lo, hi = self.w2_min, self.w2_max
        p = self.pinv
        col_t = p[:, 0]
        # 1. Thrust, clipped to [t_lo, t_hi], the range where lo <= col_t T <= hi.
        up, down = col_t > 0, col_t < 0
        lo_t = jnp.where(up, _ratio(lo, col_t, -jnp.inf), _ratio(hi, col_t, -jnp.inf))
        hi_t = jnp.where(down, _ratio(lo, col_t, jnp.inf), _ratio(hi, col_t, jnp.inf))
        t_clip = jnp.clip(thrust, jnp.max(lo_t), jnp.min(hi_t))
        u = col_t * t_clip
        # 2. Roll and pitch, scaled to fit; 3. yaw, scaled to fit what is left.
        u = u + _fit(u, p[:, 1] * torque[0] + p[:, 2] * torque[1], lo, hi)
        u = u + _fit(u, p[:, 3] * torque[2], lo, hi)
        w = _safe_sqrt(jnp.clip(u, lo, hi))
        if rotor_speed is None:
            return w
        command = w + self.lead * (w - rotor_speed.astype(w.dtype))
        return jnp.clip(command, _safe_sqrt(lo), jnp.sqrt(hi))


def _ratio(num: Array, den: Array, default: float) -> Array:
    """num / den, or `default` where den = 0 or num is infinite (an absent bound). The
    infinities stay out of the arithmetic, so gradients stay finite."""
    ok = (den != 0) & jnp.isfinite(num)
    return jnp.where(ok, jnp.where(ok, num, 1.0) / jnp.where(ok, den, 1.0), default)


def _fit(base: Array, delta: Array, lo: Array, hi: Array) -> Array:
    """s * delta with the largest s in [0, 1] such that lo <= base + s delta <= hi."""
    room = jnp.where(delta > 0, hi - base, lo - base)
    s = jnp.clip(jnp.min(_ratio(room, delta, jnp.inf)), 0.0, 1.0)
    return s * delta


@one_program(static_argnames=("lag_speedup",))  # one compile, not one per op
def make_mixer(params: Params, *, lag_speedup: float = 4.0) -> Mixer:
    """The `Mixer` of a vehicle (unbatched `params`); computes the pseudo-inverse once.

    With rotor lag (``params.terms.motor_lag``) the lead is lag_speedup - 1, so the
    compensated rotors respond lag_speedup times faster; without, it is 0.
    """
    a = allocation_matrix(params)
    lo = params.rotor_speed_min if params.terms.saturation else jnp.zeros_like(params.mass)
    hi = params.rotor_speed_max if params.terms.saturation else jnp.full_like(params.mass, jnp.inf)
    lead = jnp.full_like(params.mass, lag_speedup - 1.0 if params.terms.motor_lag else 0.0)
    return Mixer(matrix=a, pinv=jnp.linalg.pinv(a), w2_min=lo * lo, w2_max=hi * hi, lead=lead)


def allocate(params: Params | Mixer, thrust: Array, torque: Array) -> Array:
    """(R,) rotor speeds, rad/s, that produce thrust () N and body torque (3,) N m.

    ``w**2 = pinv(A) @ (T, L, M, N)`` with saturation handled as documented in `Mixer`.
    Given `Params`, builds the mixer (and its pseudo-inverse) on every call; inside a rollout
    use a `Mixer` (controllers hold one), so the pseudo-inverse is computed once.
    """
    mixer = params if isinstance(params, Mixer) else make_mixer(params)
    return mixer(jnp.asarray(thrust), jnp.asarray(torque))
