"""Controllers as pure policies, control allocation, linearisation and LQR.

Every controller is a frozen dataclass pytree and a `jaxquad.Policy`: its gains, its nominal
vehicle parameters and its reference are array leaves, so a controller can be batched with
`vmap`, swept, and differentiated with respect to any gain; its own state (an integral term, a
held command) is the policy memory carried through the rollout's scan.

A controller computes a collective thrust and a body torque from its *nominal* parameters
(mass, inertia, gravity, and the `Mixer` of the vehicle it was built for), then turns them
into rotor speeds with that mixer. The vehicle it flies may differ: pass other `Params` to
`rollout` to fly a vehicle whose true parameters are off.

- `PDHover`: altitude and attitude PD of the teaching notes (Luukkonen 2011).
- `Cascaded`: position PID -> desired acceleration -> attitude and thrust -> attitude PD.
- `SE3`: the geometric tracking controller of Lee, Leok & McClamroch (2010), in z-up form,
  with rate and angular-acceleration feed-forward from the reference's flat outputs.
- `LQRHover`: LQR about a hover trim, from `linearize` and `lqr`.
- `SampleAndHold`: runs any policy at a slower, discrete rate.

A reference is any pytree ``reference(t)`` returning flat outputs with the fields
``pos, vel, acc, jerk, snap`` ((3,) world frame) and ``yaw, yaw_rate, yaw_acc`` (()); the
trajectories of `jaxquad.trajectory` (`FlatOutput`) are such pytrees. Without one, a
controller holds the origin.

Conventions: world z up, gravity -g e_z, body FLU, thrust along +z_B. Gains are normalised by
the nominal mass and inertia (position gains in 1/s^2 and 1/s, attitude gains in 1/s^2 and
1/s), so the same gains mean the same closed-loop bandwidths on any vehicle; the `make_*`
constructors choose them from the vehicle's rotor lag (see `make_cascaded`).

Far from the reference, rotors saturate. The mixer then gives up yaw first, then roll and
pitch, thrust last; the position loops bound their feedback acceleration and the attitude
loops the rate they ask for, so that a large error is flown out at a bounded rate instead of
in saturated bang-bang. Near the reference none of this acts.
"""

from jaxquad.control.hold import HoldMemory, SampleAndHold, sample_and_hold
from jaxquad.control.lqr import LQRHover, error_state, linearize, lqr, make_lqr_hover
from jaxquad.control.mixer import Mixer, allocate, make_mixer
from jaxquad.control.pd import PDHover, make_pd_hover
from jaxquad.control.registry import CONTROLLERS, GAINS, gains_of, make_controller, with_gains
from jaxquad.control.tracking import SE3, Cascaded, make_cascaded, make_se3

__all__ = [
    "Mixer",
    "make_mixer",
    "allocate",
    "PDHover",
    "Cascaded",
    "SE3",
    "LQRHover",
    "SampleAndHold",
    "HoldMemory",
    "make_pd_hover",
    "make_cascaded",
    "make_se3",
    "make_lqr_hover",
    "make_controller",
    "CONTROLLERS",
    "GAINS",
    "with_gains",
    "gains_of",
    "sample_and_hold",
    "error_state",
    "linearize",
    "lqr",
]
