"""The fit's numerics: coordinates, the linearised residuals, Adam (optax) and
Levenberg-Marquardt Gauss-Newton with the windows' start states eliminated per window (Schur
complement), and the covariance of the estimate."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.integrate import COMPILER_OPTIONS
from jaxquad.multirotor.params import Params
from jaxquad.sysid.parameters import with_scalars
from jaxquad.sysid.shooting import _Z_PRIOR, Windows, _window_residuals

Array = jax.Array

# Units of the IMU bias coordinates: accelerometer m/s^2, gyroscope rad/s.
_BIAS_SCALE = np.array([0.1] * 3 + [0.01] * 3)


def _coord_values(names, log, ref, scale, u) -> dict[str, Array]:
    """Parameter values of optimiser coordinates u (traceable): log space where `log`."""
    ref = jnp.asarray(ref, u.dtype)
    scale = jnp.asarray(scale, u.dtype)
    out = {}
    for i, name in enumerate(names):
        out[name] = ref[i] * jnp.exp(u[i]) if log[i] else ref[i] + scale[i] * u[i]
    if "motor_tau" in out:
        out["motor_tau"] = jnp.maximum(out["motor_tau"], 1e-4)
    return out


def _linearize_impl(base, ref, scale, windows, u, z_all, *, names, log, substeps):
    """Residuals and their forward-mode Jacobian in (u, z), reduced per window.

    u holds the parameters of `names`, then, when longer, 6 IMU biases per log (accelerometer,
    gyroscope; in _BIAS_SCALE units).
    """
    p = u.shape[0]
    n_par = len(names)

    def window(win, z):
        def f(x):
            params = with_scalars(base, _coord_values(names, log, ref, scale, x[:n_par]))
            bias = None
            if p > n_par:
                per_log = x[n_par:p].reshape(-1, 6) * jnp.asarray(_BIAS_SCALE, x.dtype)
                bias = win.log_select @ per_log
            return _window_residuals(params, win, x[p:], substeps, bias)

        x = jnp.concatenate([u, z])
        # jax.jacfwd's way (jvp under vmap): one scan carries the state and every tangent;
        # jax.linearize's separate tangent scan compiled 2.7x slower (benchmarks/RESULTS.md).
        r, jac = jax.vmap(lambda t: jax.jvp(f, (x,), (t,)), out_axes=(None, -1))(
            jnp.eye(x.shape[0], dtype=x.dtype)
        )
        r_flat = r.reshape(-1)
        jac = jac.reshape(r_flat.shape[0], -1)
        ju, jz = jac[:, :p], jac[:, p:]
        return jz.T @ jz, ju.T @ jz, ju.T @ ju, jz.T @ r_flat, ju.T @ r_flat, r

    a, b, c, gz, gu, res = jax.vmap(window)(windows, z_all)
    return a, b, jnp.sum(c, 0), gz, gu, res


# One compiled function per problem shape, shared by every fit of that shape.
_linearize = jax.jit(
    _linearize_impl,
    static_argnames=("names", "log", "substeps"),
    compiler_options=COMPILER_OPTIONS,  # called at the top level only (from NumPy code)
)


@dataclasses.dataclass(frozen=True)
class _Coords:
    """Optimiser coordinates u of the fitted scalars: log space for positive ones."""

    names: tuple[str, ...]
    ref: np.ndarray  # value at u = 0
    scale: np.ndarray  # linear ones: value = ref + scale u
    log: np.ndarray  # bool
    biases: int = 0  # trailing IMU bias coordinates (not vehicle parameters)

    @property
    def params(self) -> tuple[str, ...]:
        """Names of the vehicle parameters (u's leading entries)."""
        return self.names[: len(self.names) - self.biases]

    def values(self, u: Array) -> dict[str, Array]:
        return _coord_values(self.params, tuple(bool(b) for b in self.log), self.ref, self.scale, u)

    def values_np(self, u: np.ndarray) -> np.ndarray:
        return np.where(self.log, self.ref * np.exp(u), self.ref + self.scale * u)

    def to_u(self, values: np.ndarray) -> np.ndarray:
        ref = np.where(self.log, self.ref, 1.0)
        safe = np.where(self.log, np.maximum(values, 1e-300) / ref, 1.0)
        return np.where(self.log, np.log(safe), (values - self.ref) / self.scale)

    def lower(self) -> np.ndarray:
        """Lower bounds in u (non-negative linear parameters)."""
        signed = [n.startswith("I") or "bias" in n for n in self.names]
        nonneg = ~np.array(signed) & ~self.log
        return np.where(nonneg, -self.ref / self.scale, -np.inf)


@dataclasses.dataclass(frozen=True)
class _Linear:
    """The output-error problem linearised at (u, z), as NumPy float64 arrays.

    Per window: a = Jz^T Jz (W, nz, nz), b = Ju^T Jz (W, p, nz), gz = Jz^T r (W, nz); summed
    over windows: c = Ju^T Ju (p, p), gu = Ju^T r (p,); gu_w: Ju^T r per window (W, p);
    data = r.r / 2; res (W, K, 15).
    """

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    gz: np.ndarray
    gu: np.ndarray
    gu_w: np.ndarray
    data: float
    res: np.ndarray


class _Problem:
    """The output-error fit of one set of windows: a single compiled function (the residuals
    and their forward-mode Jacobian, reduced per window) and NumPy linear algebra around it."""

    def __init__(
        self,
        base: Params,
        coords: _Coords,
        windows: Windows,
        substeps: int,
        prior,
        rotor_states: bool = False,
    ):
        self.base, self.coords, self.windows, self.substeps = base, coords, windows, substeps
        self.u_prior, self.u_prior_weight = (np.asarray(x, np.float64) for x in prior)
        self.num_w = windows.w.shape[0]
        self.p = len(coords.names)
        self.n_residuals = int(np.count_nonzero(np.asarray(windows.weight)))
        self.dtype = windows.w.dtype
        self.lower = coords.lower()
        # Unknowns per window: the start-state corrections, and the rotor speeds at the start
        # when the rotors lag their commands.
        self.nz = 12 + (windows.w.shape[-1] if rotor_states else 0)
        self.z_prior = np.full(self.nz, _Z_PRIOR)
        self.evaluations = 0

    def params(self, u: Array) -> Params:
        return with_scalars(self.base, self.coords.values(u))

    def linearize(self, u: np.ndarray, z: np.ndarray) -> _Linear:
        self.evaluations += 1
        c = self.coords
        out = _linearize(
            self.base,
            jnp.asarray(c.ref, self.dtype),
            jnp.asarray(c.scale, self.dtype),
            self.windows,
            jnp.asarray(u, self.dtype),
            jnp.asarray(z, self.dtype),
            names=c.params,
            log=tuple(bool(b) for b in c.log[: len(c.params)]),
            substeps=self.substeps,
        )
        a, b, c, gz, gu, res = (np.asarray(x, np.float64) for x in out)
        data = 0.5 * float(np.sum(res**2))
        if not np.isfinite(data):
            data = np.inf
        return _Linear(a, b, c, gz, gu.sum(0), gu, data, res)

    def loss(self, u: np.ndarray, z: np.ndarray, lin: _Linear, use_prior: bool = True) -> float:
        """Data loss plus the faint pulls on the start states and (optionally) parameters."""
        total = lin.data + 0.5 * float(np.sum(self.z_prior * z**2))
        if use_prior:
            total += 0.5 * float(np.sum(self.u_prior_weight * (u - self.u_prior) ** 2))
        return total

    def solve(self, lin: _Linear, u, z, lam: float, free: np.ndarray, use_prior: bool = True):
        """Levenberg-Marquardt step (du, dz), the start states eliminated window by window."""
        eye = np.eye(self.nz)
        a = lin.a + np.diag(self.z_prior)
        a_l = a + lam * (a * eye) + 1e-12 * eye
        gz = lin.gz + self.z_prior * z
        a_inv_bt = np.linalg.solve(a_l, np.swapaxes(lin.b, 1, 2))  # (W, nz, p)
        a_inv_gz = np.linalg.solve(a_l, gz[..., None])[..., 0]  # (W, nz)
        s = lin.c - np.einsum("wpi,wiq->pq", lin.b, a_inv_bt)
        rhs = lin.gu - np.einsum("wpi,wi->p", lin.b, a_inv_gz)
        if use_prior:
            s = s + np.diag(self.u_prior_weight)
            rhs = rhs + self.u_prior_weight * (u - self.u_prior)
        s = s + lam * np.diag(np.diag(s))
        du = np.zeros(self.p)
        idx = np.nonzero(free)[0]
        du[idx] = -np.linalg.solve(s[np.ix_(idx, idx)], rhs[idx])
        dz = -(a_inv_gz + np.einsum("wip,p->wi", a_inv_bt, du))
        return du, dz

    def hessian(self, lin: _Linear, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Data-only Gauss-Newton Hessian of u, the start states marginalised (p, p), and
        each window's score (gradient of its loss in u, window unknowns eliminated) (W, p)."""
        a = lin.a + np.diag(self.z_prior)
        a_inv_bt = np.linalg.solve(a, np.swapaxes(lin.b, 1, 2))
        hess = lin.c - np.einsum("wpi,wiq->pq", lin.b, a_inv_bt)
        gz = lin.gz + self.z_prior * z
        scores = lin.gu_w - np.einsum("wiq,wi->wq", a_inv_bt, gz)
        return hess, scores


def _levenberg_marquardt(
    problem, u, z, lin, free, max_iterations, report, history, tol=1e-8, settle=False
):
    """Levenberg-Marquardt from (u, z); returns (u, z, lin, iterations, settled).

    It stops once an iteration lowers the loss by less than `tol` of it (least_squares'
    ftol). settle: also once the data's part of the loss changed by less than `tol` of it
    in two iterations in a row, while the parameters' faint prior still lowers the loss
    (settled is then True): the steps then creep along a direction that the logs do not fix,
    which the identifiability analysis holds at its prior (or a strict fit finishes).
    """
    lam = 1e-3
    loss = problem.loss(u, z, lin)
    iterations = 0
    flat = 0  # iterations in a row with the data's loss unchanged
    for it in range(max_iterations):
        improved = False
        for _ in range(10):
            du, dz = problem.solve(lin, u, z, lam, free)
            u_new = np.maximum(u + du, problem.lower)
            z_new = z + dz
            lin_new = problem.linearize(u_new, z_new)
            new = problem.loss(u_new, z_new, lin_new)
            if np.isfinite(new) and new <= loss:
                improved = True
                break
            lam *= 4.0
        iterations = it + 1
        if not improved:
            break
        change = loss - new
        data_change = abs(lin.data - lin_new.data)
        step_size = float(np.max(np.abs(u_new - u)))
        u, z, lin, loss = u_new, z_new, lin_new, new
        lam = max(lam / 3.0, 1e-9)
        history.append(("gauss-newton", 2.0 * lin.data / max(problem.n_residuals, 1)))
        report("gauss-newton", it + 1, max_iterations, history[-1][1])
        # Converged once the loss falls by less than tol of itself (least_squares' ftol):
        # along a direction the logs do not fix, the step stays large while the loss stays put.
        if change <= tol * loss or step_size < 1e-10:
            return u, z, lin, iterations, False
        flat = flat + 1 if data_change <= tol * lin.data else 0
        if settle and flat >= 2:
            return u, z, lin, iterations, True
    return u, z, lin, iterations, False


def _adam_optimizer(steps: int, learning_rate: float):
    import optax

    return optax.adam(optax.exponential_decay(learning_rate, steps, 0.1))


# One compiled update per schedule (op by op, optax's update compiled some 20 small programs).
@functools.partial(jax.jit, static_argnames=("steps", "learning_rate"))
def _adam_init(u, *, steps, learning_rate):
    return _adam_optimizer(steps, learning_rate).init(u)


@functools.partial(jax.jit, static_argnames=("steps", "learning_rate"))
def _adam_update(grad, state, *, steps, learning_rate):
    return _adam_optimizer(steps, learning_rate).update(grad, state)


def _adam(problem, u, z, steps, report, history, learning_rate=0.01):
    """Adam (optax) on the parameters alone, windows started from the measured states."""
    lin = problem.linearize(u, z)
    if steps <= 0:
        return u, lin, 0
    schedule = {"steps": steps, "learning_rate": learning_rate}
    state = _adam_init(jax.device_put(np.asarray(u)), **schedule)
    best = (problem.loss(u, z, lin, use_prior=False), u, lin)
    for i in range(steps):
        grad = jax.device_put(np.where(np.isfinite(lin.gu), lin.gu, 0.0))
        updates, state = _adam_update(grad, state, **schedule)
        u = np.maximum(u + np.asarray(updates, np.float64), problem.lower)
        lin = problem.linearize(u, z)
        loss = problem.loss(u, z, lin, use_prior=False)
        if loss < best[0]:
            best = (loss, u, lin)
        history.append(("adam", 2.0 * lin.data / max(problem.n_residuals, 1)))
        report("adam", i + 1, steps, history[-1][1])
    return best[1], best[2], steps


# Directions of the (diagonally scaled) Hessian with less information than this, relative
# to the best determined one, carry none: their variance is reported as _NO_INFORMATION.
_NULL_RTOL = 1e-10
_NO_INFORMATION = 1e20


def _covariance(hess: np.ndarray, s2: float, meat: np.ndarray | None = None) -> np.ndarray:
    """s2 H^-1, or with `meat` M the sandwich H^-1 M H^-1, through the eigen-decomposition:
    directions with (almost) no information get a huge variance instead of a pseudo-
    inverse's zero (or the sandwich's numerical noise)."""
    d = np.sqrt(np.clip(np.diag(hess), 1e-300, None))
    evals, evecs = np.linalg.eigh(hess / np.outer(d, d))
    good = evals > _NULL_RTOL * max(evals.max(), 1e-300)
    v_good, v_null = evecs[:, good], evecs[:, ~good]
    h_inv = (v_good / evals[good]) @ v_good.T  # in the scaled coordinates
    if meat is None:
        cov = s2 * h_inv
    else:
        cov = h_inv @ (meat / np.outer(d, d)) @ h_inv
    cov = cov + _NO_INFORMATION * v_null @ v_null.T
    return cov / np.outer(d, d)
