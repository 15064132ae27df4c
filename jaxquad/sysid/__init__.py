"""System identification: k_thrust, k_torque, the inertia tensor (and optionally drag, rotor
drag, motor lag and mass) from flight logs, by gradients through jaxquad's own model.

The method, in three stages, all on the model code the simulator uses:

1. **Equation error** (`equation_error`): the Newton-Euler equations are linear in the
   parameters. Each is multiplied by a smooth bump ``phi(t)`` a few tenths of a second long
   and integrated by parts, so that no measured signal is differentiated numerically
   (``int phi a dt = int phi'' p dt``, ``int phi J domega = -J int phi' omega dt``); the
   rotor terms are integrated exactly over each zero-order-hold interval. Weighted least
   squares on these "modulated" residuals gives the starting point in milliseconds.
2. **Output error with multiple shooting**: the logs are cut into short windows; each is
   simulated with `jaxquad.step` (RK4) from its start state under the logged rotor speeds
   (held as in the log), and the residuals against every measured channel, each divided by
   its noise level (estimated from the log), are summed over windows (batched with
   `jax.vmap`). Positive parameters live in log space. A few Adam steps (optax) from the
   measured start states are followed by Levenberg-Marquardt Gauss-Newton on the
   parameters *and* the windows' start states, the latter eliminated per window by a Schur
   complement, so that the fit costs little more than the parameters alone.
3. **Uncertainty**: the Gauss-Newton Hessian (start states marginalised) gives standard
   errors and correlations. A parameter the data cannot fix on its own (for example Izz when
   only the ratio k_torque/Izz is seen, since yaw motion alone fixes that ratio) is held at
   its prior value and the combination that *is* identified is reported instead.

`identify` (`fit`) runs all three; `jaxquad identify` is its command line (`jaxquad.cli.identify`).
The modules follow the stages: `parameters`, `prepare` (logs to channels and noise levels),
`equation_error`, `shooting`, `solver`, `fit` and `result`; `logs` reads and writes flight
logs and `flights` generates flights with a known truth.
"""

from jaxquad.plots.fit import plot_fit
from jaxquad.sysid.equation_error import equation_error
from jaxquad.sysid.fit import identify
from jaxquad.sysid.logs import split_at_gaps
from jaxquad.sysid.parameters import FIT_GROUPS, SCALARS, fit_names, scalar_value, with_scalars
from jaxquad.sysid.result import FitResult, write_fit_json
from jaxquad.sysid.shooting import Windows, make_windows, shooting_loss

__all__ = [
    "FIT_GROUPS",
    "SCALARS",
    "FitResult",
    "Windows",
    "identify",
    "equation_error",
    "fit_names",
    "scalar_value",
    "with_scalars",
    "shooting_loss",
    "make_windows",
    "plot_fit",
    "write_fit_json",
    "split_at_gaps",
]
