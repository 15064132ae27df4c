"""What several test files share: the command line run in this process, a fresh Python, and
the reference data that a library test file and its command-line tests in tests/cli/ both use."""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

import jaxquad
from jaxquad import sweep, sysid
from jaxquad.cli import main
from jaxquad.extras.ground import EXAMPLE_TURN_RADIUS
from jaxquad.sysid.flights import generate_flight
from jaxquad.sysid.logs import FlightLog


def run(argv: list[object]) -> tuple[int, str, str]:
    """`jaxquad` with the arguments `argv` (str() of each), in this process: (exit status,
    stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


def child_json(code: str, *argv: str, env: dict | None = None) -> dict:
    """Run `code` in a fresh Python with XLA_FLAGS and JAXQUAD_XLA_FLAGS cleared (then `env`
    added); returns the JSON object it prints last."""
    clean = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAXQUAD_XLA_FLAGS")}
    proc = subprocess.run(
        [sys.executable, "-c", code, *argv],
        capture_output=True,
        text=True,
        env=clean | (env or {}),
        check=False,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def assert_one_line_refusal(rc: int, out: str, err: str, fragments: list[str]) -> None:
    assert rc == 2, (rc, err)
    assert out == ""
    assert err.endswith("\n") and err.count("\n") == 1, err
    assert "Traceback" not in err
    assert err.startswith("jaxquad"), err
    for fragment in fragments:
        assert fragment in err, (fragment, err)


# --------------------------------------------------------------------------- the single-track car
# for test_ground.py and cli/test_ground_command.py

KMH = 1 / 3.6
M, IZ, L, A, RW = 1300.0, 2500.0, 2.5, 1.3, 0.3367
TAN = 0.125  # the example's curve: tan(delta) = L / 20 m


def _cross(p: np.ndarray, f: np.ndarray) -> float:
    return float(p[0] * f[1] - p[1] * f[0])


def reference_forces(
    v: float,
    vdot: float,
    delta_of_t,
    *,
    m: float = M,
    iz: float = IZ,
    l: float = L,
    a: float = A,
    rw: float = RW,
    jw: float = 0.0,
) -> tuple[float, float, float, float]:
    """(F_t, F_f, F_r, M_w) from first principles with numpy, independently of jaxquad.

    The yaw rate comes from the front wheel's no-slip condition, solved as a linear equation;
    its derivative by a central difference in time; the CG acceleration by transporting the
    rear axle's acceleration along the rigid body; the forces from Newton-Euler written with
    2D cross products and solved with np.linalg.solve.
    """

    def rate(t: float) -> float:
        vt = v + vdot * t
        d = delta_of_t(t)
        # front-axle velocity (vt, r l) is parallel to (cos d, sin d): vt sin d - r l cos d = 0
        return float(np.linalg.solve([[l * math.cos(d)]], [vt * math.sin(d)])[0])

    delta = delta_of_t(0.0)
    r = rate(0.0)
    h = 1e-4
    rdot = (rate(h) - rate(-h)) / (2 * h)  # exact for linear v and delta, to rounding
    # Rear axle point O: velocity v e_x in the turning frame, so a_O = (vdot, v r).
    a_o = np.array([vdot, v * r])
    r_cg = np.array([a, 0.0])
    # a_cg = a_O + alpha x r_OC - omega^2 r_OC (planar rigid body)
    a_cg = a_o + rdot * np.array([-r_cg[1], r_cg[0]]) - r * r * r_cg
    e_front = np.array([-math.sin(delta), math.cos(delta)])  # front lateral direction
    p_front = np.array([l, 0.0]) - r_cg
    p_rear = np.array([0.0, 0.0]) - r_cg
    # Unknowns (F_t, F_f, F_r): force on the rear (F_t, F_r), on the front F_f e_front.
    matrix = np.array(
        [
            [1.0, e_front[0], 0.0],
            [0.0, e_front[1], 1.0],
            [
                _cross(p_rear, np.array([1.0, 0.0])),
                _cross(p_front, e_front),
                _cross(p_rear, np.array([0.0, 1.0])),
            ],
        ]
    )
    rhs = np.array([m * a_cg[0], m * a_cg[1], iz * rdot])
    ft, ff, fr = np.linalg.solve(matrix, rhs)
    return ft, ff, fr, ft * rw + jw * vdot / rw


def example_delta() -> float:
    return math.atan(L / EXAMPLE_TURN_RADIUS)


# --------------------------------------------------------------------------- sizing
# for test_sizing.py and cli/test_size.py

G = 9.81
EXAMPLE = dict(mass=1.2, num_rotors=4, rotor_radius=0.12, thrust_ratio=2.0, top_area=0.05)


def hand(mass, num_rotors, rotor_radius, thrust_ratio, top_area, rho=1.2, cd=1.3, g=G):
    """The material's formulas, written out with the math module."""
    thrust = mass * g / num_rotors
    area = math.pi * rotor_radius**2
    v_h = math.sqrt(thrust / (2 * rho * area))
    return {
        "hover_thrust_per_rotor": thrust,
        "disk_area": area,
        "hover_induced_velocity": v_h,
        "hover_power_ideal_per_rotor": thrust * v_h,
        "hover_power_ideal": num_rotors * thrust**1.5 / math.sqrt(2 * rho * area),
        "hover_throttle": 1 / thrust_ratio,
        "hover_speed_fraction": 1 / math.sqrt(thrust_ratio),
        "max_climb_rate": math.sqrt(2 * (thrust_ratio - 1) * mass * g / (rho * cd * top_area)),
        "max_forward_speed": math.sqrt(
            2 * mass * g * math.sqrt(thrust_ratio**2 - 1) / (rho * cd * top_area)
        ),
        "max_forward_tilt": math.acos(1 / thrust_ratio),
    }


# --------------------------------------------------------------------------- circle and waypoints
# for test_trajectory.py and cli/test_track.py

RADIUS, HEIGHT, DURATION, DT = 2.0, 1.0, 6.0, 1e-3
STEPS = round(DURATION / DT)

WAYPOINTS = np.array([[0.0, 0.0, 1.0], [1.0, 2.0, 1.5], [3.0, 1.0, 2.0], [2.0, -1.0, 1.0]])
TIMES = np.array([0.0, 1.5, 3.0, 5.0])


# --------------------------------------------------------------------------- flight logs
# for test_logs.py and cli/test_identify.py

N = 40


def _log(imu: bool = True) -> FlightLog:
    rng = np.random.default_rng(0)
    t = 0.01 * np.arange(N)
    angle = 0.3 * np.sin(t)
    quat = np.column_stack([np.sin(angle / 2), 0 * t, 0 * t, np.cos(angle / 2)])
    return FlightLog(
        t=t,
        rotor_speed=600.0 + rng.uniform(-5, 5, (N, 4)),
        pos=rng.normal(size=(N, 3)),
        quat=quat,
        vel=rng.normal(size=(N, 3)),
        omega=rng.normal(size=(N, 3)),
        accel=rng.normal(size=(N, 3)) if imu else None,
        source="test",
    )


def _write_csv(path, header: list[str], rows: np.ndarray | list) -> None:
    with open(path, "w") as fh:
        fh.write(",".join(header) + "\n")
        for row in rows:
            fh.write(",".join(str(v) for v in row) + "\n")


def _table(log: FlightLog) -> tuple[list[str], np.ndarray]:
    from jaxquad.sysid.logs import _log_table

    return _log_table(log)


def _bad_csv(tmp_path, edit) -> str:
    """A CSV log changed by edit(header, rows) -> (header, rows)."""
    header, table = _table(_log())
    rows = [list(r) for r in table]
    header, rows = edit(list(header), rows)
    path = tmp_path / "bad.csv"
    _write_csv(path, header, rows)
    return str(path)


def _drop(name):
    def edit(header, rows):
        i = header.index(name)
        return header[:i] + header[i + 1 :], [r[:i] + r[i + 1 :] for r in rows]

    return edit


def _set(row, name, value):
    def edit(header, rows):
        rows[row][header.index(name)] = value
        return header, rows

    return edit


def _add_column(name, value):
    def edit(header, rows):
        return header + [name], [r + [value] for r in rows]

    return edit


def _drop_all(*names):
    def edit(header, rows):
        for name in names:
            header, rows = _drop(name)(header, rows)
        return header, rows

    return edit


CASES = {
    "missing t": (_drop("t"), ["line 1", "'t'"]),
    "missing rotor": (_drop("w4"), ["line 1", "'w4'", "4 rotors"]),
    "extra rotor": (_add_column("w5", 600.0), ["line 1", "'w5'", "4 rotors"]),
    "partial position": (_drop("z"), ["line 1", "'z'"]),
    "partial quaternion": (_drop("qw"), ["line 1", "'qw'"]),
    "no pose, no imu": (
        _drop_all("x", "y", "z", "qx", "qy", "qz", "qw", "roll", "pitch", "yaw", "ax", "ay", "az"),
        ["line 1", "missing column"],
    ),
    "non-finite": (_set(5, "q", "nan"), ["line 7", "'q'"]),
    "not a number": (_set(3, "x", "abc"), ["line 5", "'abc'"]),
    "time repeats": (_set(10, "t", 0.09), ["line 12", "time does not increase"]),
    "negative rotor speed": (_set(8, "w2", -1.0), ["line 10", "'w2'", "negative"]),
    "quaternion not unit": (_set(20, "qw", 3.0), ["line 22", "quaternion", "norm"]),
}


# --------------------------------------------------------------------------- the truth of sysid
# for test_sysid.py and cli/test_identify.py

PRIOR = jaxquad.preset("seed004")
FACTORS = {"k_thrust": 0.6, "k_torque": 1.8, "Ixx": 0.55, "Iyy": 0.8, "Izz": 1.9}
TRUE = PRIOR.replace(
    k_thrust=2.98e-6 * FACTORS["k_thrust"],
    k_torque=1.14e-7 * FACTORS["k_torque"],
    inertia=np.diag([4.85e-3 * 0.55, 4.85e-3 * 0.8, 8.8e-3 * 1.9]),
)
FIT = ("k_thrust", "k_torque", "Ixx", "Iyy", "Izz")
TRUTH = {n: sysid.scalar_value(TRUE, n) for n in FIT}
FLIGHT_DURATION, FLIGHT_RATE = 12.0, 200.0


def truth_flight() -> jaxquad.FlightLog:
    """The flight of the truth that the `flight` fixtures return: 12 s at 200 Hz, with IMU."""
    return generate_flight(TRUE, duration=FLIGHT_DURATION, rate=FLIGHT_RATE, seed=3, imu=True)


# --------------------------------------------------------------------------- sweeps
# for test_sweep.py and cli/test_sweep_command.py

# A short study that runs in seconds: 1 s of flight at 2 ms steps.
SMALL = """
n = {n}
seed = 7
duration = 1.0
dt = 0.002
integrator = "rk4"
precision = "float32"

[vehicle]
preset = "crazyflie"

[controller]
name = "se3"
rate = 500.0

[spread]
distribution = "normal"
mass = 0.1
inertia = 0.1
k_thrust = 0.05
k_torque = 0.1
arm = 0.05
motor_tau = 0.2

[initial]
tilt = 30.0
yaw = 180.0
rate = 2.0
velocity = 0.5

[criteria]
settle_position = 0.1
settle_tilt = 5.0
hold = 0.3
diverge = 50.0

[output]
trace_rate = 25.0
"""


def small_study(tmp_path: Path, n: int = 600, **changes) -> Path:
    path = tmp_path / f"study-{n}.toml"
    path.write_text(SMALL.format(n=n))
    if changes:
        study = sweep.load_study(path).replace(**changes)
        path.write_text(sweep.study_to_toml(study))
    return path
