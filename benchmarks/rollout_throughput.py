"""Forward rollout throughput of `jaxquad.batch_rollout` against a plain NumPy RK4.

Both integrate the same model (the seed004 "+" quadcopter, instant rotors, RK4, zero-order
hold commands) for the same number of steps and vehicles. The jaxquad call is compiled first
(`lower().compile()`, timed apart), then timed with `block_until_ready` over several repeats;
the NumPy baseline is a vectorised batch-last RK4 timed in the same run. Reported: medians,
vehicle-steps per second, and the largest final-state difference between the two.

    python benchmarks/rollout_throughput.py --n 1 100 1000 --steps 1000 --repeats 5
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxquad as jq


def numpy_rk4(params: dict, pos, vel, quat, omega, commands, dt):
    """Batch-last vectorised RK4 of the instant-rotor model (N vehicles on the last axis)."""
    m, g, k, b = params["mass"], params["gravity"], params["k_thrust"], params["k_torque"]
    r, s, inertia = params["rotor_positions"], params["rotor_directions"], params["inertia"]
    inv = np.linalg.inv(inertia)

    def deriv(vel, quat, omega, w):
        w2 = w * w  # (R, N)
        thrust = k * w2.sum(axis=0)
        torque = np.stack([k * (r[:, 1] @ w2), -k * (r[:, 0] @ w2), b * (s @ w2)])
        x, y, z, qw = quat
        acc = np.stack([2 * (x * z + y * qw), 2 * (y * z - x * qw), 1 - 2 * (x * x + y * y)])
        acc = acc * thrust / m
        acc[2] -= g
        jw = inertia @ omega
        omega_dot = inv @ (torque - np.cross(omega, jw, axis=0))
        p, q, rr = omega
        quat_dot = 0.5 * np.stack(
            [
                qw * p + y * rr - z * q,
                qw * q + z * p - x * rr,
                qw * rr + x * q - y * p,
                -x * p - y * q - z * rr,
            ]
        )
        return vel, acc, quat_dot, omega_dot

    state = [pos, vel, quat, omega]
    for w in commands:  # (T, R, N)
        k1 = deriv(state[1], state[2], state[3], w)
        s2 = [x + 0.5 * dt * d for x, d in zip(state, k1, strict=True)]
        k2 = deriv(s2[1], s2[2], s2[3], w)
        s3 = [x + 0.5 * dt * d for x, d in zip(state, k2, strict=True)]
        k3 = deriv(s3[1], s3[2], s3[3], w)
        s4 = [x + dt * d for x, d in zip(state, k3, strict=True)]
        k4 = deriv(s4[1], s4[2], s4[3], w)
        state = [
            x + dt / 6 * (a + 2 * b_ + 2 * c + d)
            for x, a, b_, c, d in zip(state, k1, k2, k3, k4, strict=True)
        ]
        state[2] = state[2] / np.linalg.norm(state[2], axis=0)
    return state


def median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, nargs="+", default=[1, 100, 1000])
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--dt", type=float, default=1e-3)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--x64", action="store_true")
    parser.add_argument("--json", help="also write the results to this file")
    args = parser.parse_args()
    if args.x64:
        jax.config.update("jax_enable_x64", True)

    params = jq.preset("seed004")
    pdict = {k: np.asarray(v, np.float64) for k, v in jq.params_to_dict(params).items()}
    rng = np.random.default_rng(0)
    wh = float(jq.hover_speed(params))
    rows = []
    print(
        f"device: {jax.devices()[0].device_kind}, {platform.processor() or platform.machine()}, "
        f"dtype {params.mass.dtype}, RK4, {args.steps} steps of {args.dt:g} s"
    )
    print(
        f"{'N':>7} {'compile s':>10} {'jaxquad s':>10} {'M veh-steps/s':>14} "
        f"{'numpy s':>9} {'M veh-steps/s':>14} {'speed-up':>9} {'max |dpos|':>11}"
    )
    for n in args.n:
        commands = rng.uniform(wh - 20, wh + 20, (n, args.steps, 4))
        state0 = jq.hover_state(params.replace(mass=jnp.full(n, float(params.mass))))
        run = jax.jit(lambda s, c: jq.batch_rollout(params, s, c, args.dt, save="final"))  # noqa: B023
        c_jax = jnp.asarray(commands, params.mass.dtype)
        start = time.perf_counter()
        compiled = run.lower(state0, c_jax).compile()
        compile_s = time.perf_counter() - start
        out = compiled(state0, c_jax)
        jax.block_until_ready(out)
        jax_s = median_time(
            lambda f=compiled, s=state0, c=c_jax: jax.block_until_ready(f(s, c)), args.repeats
        )

        c_np = np.ascontiguousarray(commands.transpose(1, 2, 0))
        zeros = np.zeros((3, n))
        quat0 = np.zeros((4, n))
        quat0[3] = 1.0
        np_out = numpy_rk4(pdict, zeros, zeros, quat0, zeros, c_np, args.dt)
        np_s = median_time(
            lambda z=zeros, q=quat0, c=c_np: numpy_rk4(pdict, z, z, q, z, c, args.dt),
            max(1, args.repeats // 2),
        )
        diff = float(np.abs(np.asarray(out.pos) - np_out[0].T).max())
        work = n * args.steps
        row = {
            "n": n,
            "compile_s": compile_s,
            "jaxquad_s": jax_s,
            "numpy_s": np_s,
            "jaxquad_vehicle_steps_per_s": work / jax_s,
            "numpy_vehicle_steps_per_s": work / np_s,
            "max_pos_diff": diff,
        }
        rows.append(row)
        print(
            f"{n:>7} {compile_s:>10.3f} {jax_s:>10.4f} {work / jax_s / 1e6:>14.2f} "
            f"{np_s:>9.4f} {work / np_s / 1e6:>14.2f} {np_s / jax_s:>8.1f}x {diff:>11.2e}"
        )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(
                {
                    "device": jax.devices()[0].device_kind,
                    "steps": args.steps,
                    "dt": args.dt,
                    "dtype": str(params.mass.dtype),
                    "rows": rows,
                },
                fh,
                indent=2,
            )


if __name__ == "__main__":
    main()
