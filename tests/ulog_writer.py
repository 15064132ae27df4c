"""PX4 topics of a jaxquad flight for the tests, converted to NED/FRD here with SciPy's
rotations (independently of the reader), written by `jaxquad.sysid.ulog.write_topics`."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from jaxquad.sysid.ulog import write_topics as write_ulog  # noqa: F401

T = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # NED <-> ENU
F = np.diag([1.0, -1.0, -1.0])  # FRD <-> FLU


def flight_topics(
    states, force, dt, esc_order, rotor="rpm", every=None, start_us=2_000_000, armed=(10, -1)
):
    """Topics of a flight (states saved every dt, with rotor speeds, and the specific force)
    as PX4 logs them: NED/FRD; attitude, rates and accelerometer, position, motors every
    `every` samples (default all), the motors 0.5 ms after the others (or with them when
    every motor sample is taken); ESC i drives motor esc_order[i] (its actuator_function);
    rotor "rpm" (esc_status) or "commands" (actuator_motors, w / 3000); armed between the
    samples `armed` (None: no actuator_armed)."""
    n = len(states.pos)
    us = np.rint(np.arange(n) * dt * 1e6).astype(np.int64) + start_us
    every = every or {"att": 1, "rate": 1, "pos": 1, "mot": 1}
    r_ned = T @ Rotation.from_quat(states.quat).as_matrix() @ F
    q_ned = Rotation.from_matrix(r_ned).as_quat()[:, [3, 0, 1, 2]]
    topics = {
        "vehicle_attitude": (
            [("float", "q", 4)],
            {"timestamp": us[:: every["att"]], "q": q_ned[:: every["att"]]},
        ),
        "vehicle_angular_velocity": (
            [("float", "xyz", 3)],
            {"timestamp": us[:: every["rate"]], "xyz": states.omega[:: every["rate"]] @ F},
        ),
        "vehicle_local_position": (
            [("float", n, 1) for n in ("x", "y", "z", "vx", "vy", "vz")],
            dict(
                timestamp=us[:: every["pos"]],
                **dict(zip(("x", "y", "z"), (states.pos @ T.T).T[:, :: every["pos"]], strict=True)),
                **dict(
                    zip(("vx", "vy", "vz"), (states.vel @ T.T).T[:, :: every["pos"]], strict=True)
                ),
            ),
        ),
        "sensor_combined": (
            [("float", "accelerometer_m_s2", 3)],
            {"timestamp": us[:: every["rate"]], "accelerometer_m_s2": force[:: every["rate"]] @ F},
        ),
    }
    if armed is not None:
        stamps = us[list(armed)]
        topics["actuator_armed"] = (
            [("uint8_t", "armed", 1)],
            {"timestamp": stamps, "armed": [1, 0]},
        )
    w = states.rotor_speed[:: every["mot"]]
    stamps = us[:: every["mot"]] + (500 if every["mot"] > 1 else 0)
    if rotor == "rpm":
        reports = [
            [
                {"esc_rpm": int(round(w[k, m] * 60 / (2 * math.pi))), "actuator_function": 101 + m}
                for m in esc_order
            ]
            for k in range(len(w))
        ]
        report = [("int32_t", "esc_rpm", 1), ("uint8_t", "actuator_function", 1)]
        topics["struct:esc_report"] = (report, None)
        topics["esc_status"] = (
            [("uint8_t", "esc_count", 1), ("struct:esc_report", "esc", 4)],
            {"timestamp": stamps, "esc_count": np.full(len(w), 4), "esc": reports},
        )
    else:
        topics["actuator_motors"] = (
            [("float", "control", 4)],
            {"timestamp": stamps, "control": (w / 3000.0)},
        )
    return topics
