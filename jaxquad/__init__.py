"""jaxquad: batched, differentiable multirotor dynamics in JAX.

The vehicle model comes first in every call::

    import jaxquad
    params = jaxquad.preset("seed004")
    state0 = jaxquad.hover_state(params)
    states = jaxquad.rollout(params, state0, commands, dt=1e-3)

Importing jaxquad adds `jaxquad.XLA_FLAGS` to the XLA_FLAGS environment variable when JAX has
not started yet (XLA:CPU then compiles each rollout's step loop into one kernel, with 512-bit
vectors where the CPU has them); set
``JAXQUAD_XLA_FLAGS=0`` to leave XLA_FLAGS alone.
"""

from jaxquad import _xla_flags

_xla_flags.arrange()  # before anything can start JAX's backends

# ruff: noqa: E402

from jaxquad.control.scenarios import PiecewisePolicy, scenario, seed004_scenario
from jaxquad.errors import UserError
from jaxquad.integrate import (
    COMPILER_OPTIONS,
    TABLEAUS,
    XLA_FLAGS,
    Tableau,
    batch_rollout,
    is_finite,
    rollout,
    step,
    use_xla_flags,
)
from jaxquad.multirotor.dynamics import dynamics, hover_state, inverse_inertia
from jaxquad.multirotor.params import (
    Params,
    Terms,
    load_params,
    make_params,
    params_from_dict,
    params_to_dict,
    preset,
    preset_names,
    preset_source,
    write_params_toml,
)
from jaxquad.multirotor.policy import FunctionPolicy, Policy, as_policy
from jaxquad.multirotor.rotors import allocation_matrix, body_wrench, hover_speed
from jaxquad.multirotor.state import (
    EulerState,
    State,
    euler_rate_matrix,
    euler_to_matrix,
    euler_to_quat,
    matrix_to_euler,
    matrix_to_quat,
    normalize_quat,
    quat_derivative,
    quat_multiply,
    quat_rotate,
    quat_to_euler,
    quat_to_matrix,
    to_euler_state,
    to_quat_state,
)

__version__ = "0.1.0"

__all__ = [
    "COMPILER_OPTIONS",
    "XLA_FLAGS",
    "EulerState",
    "FunctionPolicy",
    "Params",
    "PiecewisePolicy",
    "Policy",
    "State",
    "TABLEAUS",
    "Tableau",
    "Terms",
    "UserError",
    "allocation_matrix",
    "as_policy",
    "batch_rollout",
    "body_wrench",
    "dynamics",
    "euler_rate_matrix",
    "euler_to_matrix",
    "euler_to_quat",
    "hover_speed",
    "hover_state",
    "inverse_inertia",
    "is_finite",
    "load_params",
    "make_params",
    "matrix_to_euler",
    "matrix_to_quat",
    "normalize_quat",
    "params_from_dict",
    "params_to_dict",
    "preset",
    "preset_names",
    "preset_source",
    "quat_derivative",
    "quat_multiply",
    "quat_rotate",
    "quat_to_euler",
    "quat_to_matrix",
    "rollout",
    "scenario",
    "seed004_scenario",
    "step",
    "to_euler_state",
    "to_quat_state",
    "use_xla_flags",
    "write_params_toml",
]

# The single-track car, momentum-theory sizing, and motors and batteries.
from jaxquad.extras import ground, motor, sizing  # noqa: E402
from jaxquad.extras.ground import (  # noqa: E402
    CarCommand,
    CarForces,
    CarParams,
    CarState,
    CarTrajectory,
    car_forces,
    car_state,
    example_car,
    lecture_car,  # noqa: E402, F401  (the former name, kept working)
    make_car,
    simulate_car,
)
from jaxquad.extras.motor import (  # noqa: E402
    Battery,
    BrushlessMotor,
    electrical_energy,
    endurance,
    hover_electrical_power,
    make_battery,
    make_motor,
    rotor_electrical_power,
)
from jaxquad.extras.sizing import Sizing, size_multirotor  # noqa: E402

__all__ += [
    "Battery",
    "BrushlessMotor",
    "CarCommand",
    "CarForces",
    "CarParams",
    "CarState",
    "CarTrajectory",
    "Sizing",
    "car_forces",
    "car_state",
    "electrical_energy",
    "endurance",
    "ground",
    "hover_electrical_power",
    "example_car",
    "make_battery",
    "make_car",
    "make_motor",
    "motor",
    "rotor_electrical_power",
    "simulate_car",
    "size_multirotor",
    "sizing",
]

# Reference trajectories and inverse dynamics (differential flatness).
from jaxquad import trajectory  # noqa: E402
from jaxquad.trajectory import flatness  # noqa: E402
from jaxquad.trajectory.flatness import (  # noqa: E402
    FeedforwardPolicy,
    FeedforwardTable,
    InverseDynamics,
    feedforward_commands,
    feedforward_table,
    inverse_dynamics,
    inverse_dynamics_at,
    reference_states,
    rotor_command,
)
from jaxquad.trajectory.polynomial import (  # noqa: E402
    Circle,
    FlatOutput,
    Hover,
    Lemniscate,
    Line,
    MinSnap,
    Trajectory,
    circle,
    hover,
    lemniscate,
    line,
    min_snap,
    rest_to_rest,
)

__all__ += [
    "Circle",
    "FeedforwardPolicy",
    "FeedforwardTable",
    "FlatOutput",
    "Hover",
    "InverseDynamics",
    "Lemniscate",
    "Line",
    "MinSnap",
    "Trajectory",
    "circle",
    "feedforward_commands",
    "feedforward_table",
    "flatness",
    "hover",
    "inverse_dynamics",
    "inverse_dynamics_at",
    "lemniscate",
    "line",
    "min_snap",
    "reference_states",
    "rest_to_rest",
    "rotor_command",
    "trajectory",
]

# Controllers as policies, control allocation, linearisation and LQR.
from jaxquad import control  # noqa: E402
from jaxquad.control import (  # noqa: E402
    SE3,
    Cascaded,
    LQRHover,
    Mixer,
    PDHover,
    SampleAndHold,
    allocate,
    error_state,
    linearize,
    lqr,
    make_cascaded,
    make_controller,
    make_lqr_hover,
    make_mixer,
    make_pd_hover,
    make_se3,
    sample_and_hold,
)

__all__ += [
    "Cascaded",
    "LQRHover",
    "Mixer",
    "PDHover",
    "SE3",
    "SampleAndHold",
    "allocate",
    "control",
    "error_state",
    "linearize",
    "lqr",
    "make_cascaded",
    "make_controller",
    "make_lqr_hover",
    "make_mixer",
    "make_pd_hover",
    "make_se3",
    "sample_and_hold",
]

# System identification: flight logs, a generator of flights with known truth, and the fit.
from jaxquad import sysid  # noqa: E402
from jaxquad.sysid import FitResult, equation_error, flights, identify, logs, write_fit_json  # noqa: E402  # noqa: E402
from jaxquad.sysid.flights import NoiseModel, SetpointFlyer, add_noise, generate_flight  # noqa: E402
from jaxquad.sysid.logs import FlightLog, read_log, write_log  # noqa: E402

__all__ += [
    "FitResult",
    "FlightLog",
    "NoiseModel",
    "SetpointFlyer",
    "add_noise",
    "equation_error",
    "flights",
    "generate_flight",
    "identify",
    "logs",
    "read_log",
    "sysid",
    "write_fit_json",
    "write_log",
]

# Wind (the velocity of the air, an input of the rollouts) and sensors (IMU and
# motion-capture readings of a flight).
from jaxquad import sensors, wind  # noqa: E402

__all__ += ["sensors", "wind"]


def tune(study, config=None, out=None, **options):
    """Tune a study's controller gains by gradient descent through Monte-Carlo batches
    (`jaxquad.tuning.tune`; `config` a `jaxquad.tuning.TuneConfig`, default the defaults of
    the [tune] table)."""
    from jaxquad.tuning import tune as _tune

    return _tune(study, config, out, **options)


__all__ += ["tune"]
