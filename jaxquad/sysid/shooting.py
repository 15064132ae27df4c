"""Output error with multiple shooting: the logs cut into short windows, each simulated with
`jaxquad.step` from its start state under the logged rotor speeds, and the residuals against
every measured channel divided by its noise level."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad._pytree import pytree_dataclass
from jaxquad.errors import UserError
from jaxquad.integrate import step
from jaxquad.multirotor.params import Params
from jaxquad.multirotor.rotors import body_wrench, effective_rotor_speed
from jaxquad.multirotor.state import (
    State,
    normalize_quat,
    quat_conjugate,
    quat_multiply,
    quat_to_matrix,
)
from jaxquad.sysid.prepare import _prepare, _Prepared, _segments

Array = jax.Array


@pytree_dataclass
class Windows:
    """Multiple-shooting windows, stacked on a leading axis W (all JAX arrays).

    Attributes:
      w: (W, K, R) rotor speeds of each row, held until the next row.
      dt: (W, K-1) step lengths, s (0 on padding rows).
      pos, vel, omega, accel: (W, K, 3) measurements (0 where missing).
      quat: (W, K, 4) measured attitude (identity where missing).
      weight: (W, K, 15) 1 / noise level of each residual (0 where missing or padding).
      pos0, vel0, quat0, omega0: (W, 3|4) reference start states (smoothed measurements).
      log_select: (W, L) one-hot: the log each window comes from (for per-log IMU biases).
    """

    w: Array
    dt: Array
    pos: Array
    vel: Array
    quat: Array
    omega: Array
    accel: Array
    weight: Array
    pos0: Array
    vel0: Array
    quat0: Array
    omega0: Array
    log_select: Array


# Units of the start-state corrections z (12,): position, velocity, attitude, rates.
_Z_SCALE = np.array([1e-3] * 3 + [1e-2] * 3 + [1e-3] * 3 + [1e-2] * 3)
_Z_PRIOR = 1e-6  # a faint pull of z toward the measured start (for unobserved components)


def _window_spans(preps: list[_Prepared], window: float) -> list[tuple[int, int, int]]:
    """(log index, first row, row count) of every window; consecutive windows share a row."""
    spans = []
    for li, prep in enumerate(preps):
        dt = float(np.median(np.diff(prep.t)))
        k = max(8, int(round(window / dt)) + 1)
        for a, b in _segments(prep.t):
            for s in range(a, b - k + 1, k - 1):
                spans.append((li, s, k))
    return spans


def make_windows(
    preps_or_logs, window: float = 0.4, dtype=None, max_rows: int | None = None
) -> tuple[Windows, list]:
    """Cut logs into windows of about `window` seconds (never across a time gap).

    With `max_rows`, windows evenly spread over the logs are kept, about that many rows in
    all (the equation-error start uses every row regardless).

    Returns the stacked `Windows` and, per window, (log index, first row, row count).
    """
    preps = [p if isinstance(p, _Prepared) else _prepare(p, "zoh") for p in preps_or_logs]
    dtype = jnp.zeros(()).dtype if dtype is None else dtype
    spans = _window_spans(preps, window)
    if not spans:
        raise UserError(
            f"{preps[0].log.source}: too short for one {window:g} s window of the output-error fit"
        )
    total = sum(k for _, _, k in spans)
    if max_rows is not None and total > max_rows:
        keep = max(1, int(round(len(spans) * max_rows / total)))
        picks = np.unique(np.linspace(0, len(spans) - 1, keep).round().astype(int))
        spans = [spans[i] for i in picks]
    k_max = max(k for _, _, k in spans)
    num_w = len(spans)
    r_count = preps[0].w.shape[1]
    out = {
        "w": np.zeros((num_w, k_max, r_count)),
        "dt": np.zeros((num_w, k_max - 1)),
        "pos": np.zeros((num_w, k_max, 3)),
        "vel": np.zeros((num_w, k_max, 3)),
        "quat": np.tile([0.0, 0.0, 0.0, 1.0], (num_w, k_max, 1)),
        "omega": np.zeros((num_w, k_max, 3)),
        "accel": np.zeros((num_w, k_max, 3)),
        "weight": np.zeros((num_w, k_max, 15)),
        "pos0": np.zeros((num_w, 3)),
        "vel0": np.zeros((num_w, 3)),
        "quat0": np.zeros((num_w, 4)),
        "omega0": np.zeros((num_w, 3)),
        "log_select": np.zeros((num_w, len(preps))),
    }
    for i, (li, s, k) in enumerate(spans):
        prep, log = preps[li], preps[li].log
        rows = slice(s, s + k)
        out["w"][i, :k] = prep.w[rows]
        out["w"][i, k:] = prep.w[s + k - 1]
        out["dt"][i, : k - 1] = np.diff(prep.t[rows])
        weight = np.zeros(15)
        if log.has_pose:
            out["pos"][i, :k] = log.pos[rows]
            out["quat"][i, :k] = prep.raw_quat[rows]
            weight[0:3] = 1.0 / prep.sigma["position"]
            weight[3:6] = 1.0 / prep.sigma["attitude"]
        if log.vel is not None:
            out["vel"][i, :k] = log.vel[rows]
            weight[6:9] = 1.0 / prep.sigma["velocity"]
        if log.omega is not None:
            out["omega"][i, :k] = log.omega[rows]
            weight[9:12] = 1.0 / prep.sigma["rates"]
        if log.accel is not None:
            out["accel"][i, :k] = log.accel[rows]
            weight[12:15] = 1.0 / prep.sigma["accel"]
        out["weight"][i, :k] = weight
        out["pos0"][i] = prep.pos[s]
        out["vel0"][i] = prep.vel[s]
        out["quat0"][i] = prep.quat[s]
        out["omega0"][i] = prep.omega[s]
        out["log_select"][i, li] = 1.0
    return Windows(**{k: jnp.asarray(v, dtype) for k, v in out.items()}), spans


def _start_state(win: Windows, z: Array, gyro_bias: Array | float = 0.0) -> State:
    """A window's start state: the reference plus the correction z[:12] in _Z_SCALE units
    (the reference rates read by a gyroscope with `gyro_bias`)."""
    dz = z[:12] * jnp.asarray(_Z_SCALE, z.dtype)
    half = 0.5 * dz[6:9]
    dq = normalize_quat(jnp.concatenate([half, jnp.ones((1,), z.dtype)]))
    quat = normalize_quat(quat_multiply(win.quat0, dq))
    # With motor lag the rotors' own start speeds are unknowns too (z[12:], rad/s).
    rotor = win.w[0] if z.shape[0] == 12 else win.w[0] + z[12:]
    omega = win.omega0 - gyro_bias + dz[9:12]
    return State(win.pos0 + dz[0:3], win.vel0 + dz[3:6], quat, omega, rotor)


def _kernel_by_kernel(x: Array) -> Array:
    """x itself, passed through a 1x1 Cholesky factorisation (a LAPACK call).

    XLA:CPU compiles a while loop with a small body into one kernel (jaxquad's small-loop
    flag raises that limit for rollouts), unless the body calls a library routine. The fit's
    window loop, a step with a tangent per unknown, compiled about 3x slower as one kernel
    and ran no faster (benchmarks/RESULTS.md); the call keeps it kernel by kernel.
    """
    if jax.default_backend() != "cpu":  # the rule is XLA:CPU's; elsewhere a call costs a launch
        return x
    one = jax.lax.linalg.cholesky(jnp.reshape(1.0 + 0.0 * x, (1, 1)))
    return x * one[0, 0]


def _simulate(params: Params, win: Windows, z: Array, substeps: int, gyro_bias=0.0) -> State:
    """States at the K rows of one window, simulated from its start state (RK4)."""
    w = win.w
    state0 = _start_state(win, z, gyro_bias)

    def one(state, inputs):
        w_k, dt_k = inputs
        h = _kernel_by_kernel(dt_k) / substeps
        for _ in range(substeps):
            state = step(params, state, w_k, h)
        return state, state

    _, traj = jax.lax.scan(one, state0, (w[:-1], win.dt))
    return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), state0, traj)


def _specific_force(params: Params, state: State, command: Array) -> Array:
    rot = quat_to_matrix(state.quat)
    rotor = effective_rotor_speed(params, state.rotor_speed, command)
    force, _ = body_wrench(params, rotor, rot.T @ state.vel, state.omega)
    return force / params.mass


def _window_residuals(
    params: Params, win: Windows, z: Array, substeps: int, bias: Array | None = None
) -> Array:
    """(K, 15) weighted residuals of one window: prediction minus measurement.

    bias: (6,) constant accelerometer and gyroscope biases of the window's log (m/s^2,
    rad/s; reading = truth + bias), or None for none.
    """
    accel_bias, gyro_bias = (0.0, 0.0) if bias is None else (bias[:3], bias[3:])
    states = _simulate(params, win, z, substeps, gyro_bias)
    q_err = jax.vmap(lambda qm, qs: quat_multiply(quat_conjugate(qm), qs))(win.quat, states.quat)
    att = 2.0 * q_err[:, :3] * jnp.where(q_err[:, 3:] < 0, -1.0, 1.0)
    acc = jax.vmap(lambda s, c: _specific_force(params, s, c))(states, win.w)
    res = jnp.concatenate(
        [
            states.pos - win.pos,
            att,
            states.vel - win.vel,
            states.omega + gyro_bias - win.omega,
            acc + accel_bias - win.accel,
        ],
        axis=-1,
    )
    return res * win.weight


def shooting_loss(params: Params, windows: Windows, z: Array | None = None, substeps: int = 1):
    """Output-error loss: half the sum of squared weighted residuals over all windows.

    Differentiable with respect to every `Params` leaf (switch on a zero-valued term first)
    and the start-state corrections `z` (W, 12), or (W, 12 + R) with the rotors' start
    speeds (rad/s, for motor lag) (None: the measured start states).
    """
    if z is None:
        z = jnp.zeros((windows.w.shape[0], 12), windows.w.dtype)
    res = jax.vmap(lambda win, zz: _window_residuals(params, win, zz, substeps))(windows, z)
    return 0.5 * jnp.sum(res**2)
