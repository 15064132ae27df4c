"""PX4 logs: the real sample log converted against its raw messages converted by hand, logs
written here from jaxquad flights (NED/FRD, ESCs wired out of motor order, rpm and normalised
commands) read back to the flight, and bad logs refused in one line."""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path

import jax
import numpy as np
import pytest
from helpers import run
from scipy.spatial.transform import Rotation
from ulog_writer import F, T, flight_topics, write_ulog

import jaxquad as jq

pyulog = pytest.importorskip("pyulog")
from jaxquad.sysid import ulog  # noqa: E402

SAMPLE = Path(__file__).resolve().parents[2] / "shared" / "data" / "px4_sample_log_small.ulg"
# PX4's rates: attitude at 250 Hz, rates and accelerometer at 500 Hz, position at 100 Hz,
# motors at 250 Hz (0.5 ms after the attitude), for a flight saved every 2 ms.
EVERY = {"att": 2, "rate": 1, "pos": 5, "mot": 2}


def _sample():
    if not SAMPLE.is_file():
        pytest.skip(f"test data {SAMPLE} is not beside the checkout")
    return SAMPLE


def _raw(log, topic, fields):
    data = log.get_dataset(topic).data
    t = (data["timestamp"].astype(np.int64) - log.start_timestamp) * 1e-6
    return t, np.column_stack([data[f] for f in fields]).astype(np.float64)


def test_the_sample_log_matches_its_raw_messages_converted_by_hand():
    """Attitude, rates and positions of a real log against the raw messages, converted here
    with rotation matrices (R_FLU->ENU = T R_FRD->NED F, SciPy's quaternions): 95th
    percentiles far under 2 deg and 5 cm; the specific force, turned to the world, points up
    (the frames of attitude and accelerometer agree)."""
    path = _sample()
    flight = ulog.read_ulog(path)
    raw = pyulog.ULog(str(path))
    t = flight.column("t")
    armed = flight.segment
    assert 0.4 < armed[0] < armed[1] < 5.6 and flight.rotors == "u"
    t_att, q = _raw(raw, "vehicle_attitude", ["q[0]", "q[1]", "q[2]", "q[3]"])
    rows = np.searchsorted(t_att, t)
    np.testing.assert_allclose(t_att[rows], t, atol=1e-9)  # the attitude's own samples
    r_ned = Rotation.from_quat(q[rows][:, [1, 2, 3, 0]]).as_matrix()
    r_enu = T @ r_ned @ F
    got = Rotation.from_quat(np.column_stack([flight.column(c) for c in ("qx", "qy", "qz", "qw")]))
    angle = np.degrees((Rotation.from_matrix(r_enu).inv() * got).magnitude())
    assert np.percentile(angle, 95) < 1e-6
    t_pos, ned = _raw(raw, "vehicle_local_position", ["x", "y", "z"])
    want = np.column_stack([np.interp(t, t_pos, ned[:, j]) for j in range(3)]) @ T.T
    pos = np.column_stack([flight.column(c) for c in ("x", "y", "z")])
    assert np.percentile(np.linalg.norm(pos - want, axis=1), 95) < 1e-9
    t_w, w = _raw(raw, "vehicle_angular_velocity", ["xyz[0]", "xyz[1]", "xyz[2]"])
    want = np.column_stack([np.interp(t, t_w, w[:, j]) for j in range(3)]) @ F
    rates = np.column_stack([flight.column(c) for c in ("p", "q", "r")])
    np.testing.assert_allclose(rates, want, atol=1e-9)
    accel = np.column_stack([flight.column(c) for c in ("ax", "ay", "az")])
    world = np.einsum("nij,nj->ni", got.as_matrix(), accel)
    median = np.median(world, axis=0)  # this vehicle's accelerometer reads 2 % low
    assert np.hypot(median[0], median[1]) < 0.05 and 9.4 < median[2] < 10.2, median
    u = np.column_stack([flight.column(f"u{i}") for i in range(1, 5)])
    assert np.all((u >= 0) & (u <= 1))


def _flight(steps=750):
    """The first `steps` steps of one flight (compiled once for every test)."""
    p, states, force = _whole_flight()
    return p, jax.tree.map(lambda x: x[: steps + 1], states), force[: steps + 1]


@functools.cache
def _whole_flight(dt=2e-3, steps=750):
    """A Crazyflie on a circle under SE(3): states at every step, and the rotor speeds."""
    p = jq.preset("crazyflie")
    ref = jq.trajectory.circle(0.5, 0.0, steps * dt, (-0.5, 0.0))
    states = jq.rollout(p, jq.hover_state(p), jq.make_se3(p, ref), dt, steps=steps)
    force = jax.vmap(lambda s: jq.sensors.specific_force(p, s, s.rotor_speed))(states)
    return p, jax.tree.map(np.asarray, states), np.asarray(force)


@pytest.mark.parametrize("rotor", ["rpm", "commands"])
def test_a_jaxquad_flight_logged_as_px4_reads_back_to_the_flight(tmp_path, rotor):
    """Written in NED/FRD at PX4's rates, with the ESCs wired out of motor order (their
    actuator_function says which motor): read back, every column is the flight's, the rotors
    within rpm rounding, in rotor order (and reordered by a motor map)."""
    dt = 2e-3
    p, states, force = _flight()
    path = tmp_path / "flight.ulg"
    topics = flight_topics(states, force, dt, esc_order=[2, 0, 3, 1], rotor=rotor, every=EVERY)
    write_ulog(path, topics)
    flight = ulog.read_ulog(path)
    t = flight.column("t")
    k = np.rint((t - 1.0) / dt).astype(int)  # the flight's steps at the samples
    np.testing.assert_allclose(t, 1.0 + k * dt, atol=1e-9)
    assert t[0] >= 1.0 + 10 * dt - 1e-9  # armed from step 10
    cols = lambda *names: np.column_stack([flight.column(c) for c in names])  # noqa: E731
    np.testing.assert_allclose(cols("x", "y", "z"), states.pos[k], atol=1e-3)  # 100 Hz, linear
    np.testing.assert_allclose(cols("vx", "vy", "vz"), states.vel[k], atol=1e-2)
    quat = cols("qx", "qy", "qz", "qw")
    sign = np.sign(np.sum(quat * states.quat[k], axis=1, keepdims=True))
    np.testing.assert_allclose(quat, sign * states.quat[k], atol=1e-6)
    np.testing.assert_allclose(cols("p", "q", "r"), states.omega[k], atol=1e-5)
    np.testing.assert_allclose(cols("ax", "ay", "az"), force[k], atol=1e-4)
    assert np.all(k % 2 == 0)
    held = states.rotor_speed[k - 2]  # the last motor sample (0.5 ms after every 2nd step)
    if rotor == "rpm":
        assert flight.rotors == "w"
        w = cols("w1", "w2", "w3", "w4")
        np.testing.assert_allclose(w, held, atol=0.5 * 2 * math.pi / 60 + 1e-9)
    else:
        assert flight.rotors == "u"
        np.testing.assert_allclose(cols("u1", "u2", "u3", "u4"), held / 3000.0, atol=1e-6)
    other = ulog.read_ulog(path, motor_map=[4, 3, 2, 1])
    kind = flight.rotors
    np.testing.assert_array_equal(
        np.column_stack([other.column(f"{kind}{i}") for i in (1, 2, 3, 4)]),
        np.column_stack([flight.column(f"{kind}{i}") for i in (4, 3, 2, 1)]),
    )


def test_convert_writes_csv_and_npz_and_lists_the_log(tmp_path):
    path = _sample()
    rc, out, err = run(["convert", path, "--out", tmp_path / "f.csv"])
    assert rc == 0, err
    header = (tmp_path / "f.csv").read_text().splitlines()[0].split(",")
    assert header[:4] == ["t", "x", "y", "z"] and "u4" in header and header[-1] == "az"
    table = np.loadtxt(tmp_path / "f.csv", delimiter=",", skiprows=1)
    rc, _, err = run(["convert", path, "--out", tmp_path / "f.npz", "--segment", "1,3"])
    assert rc == 0, err
    npz = np.load(tmp_path / "f.npz")
    assert 1.0 <= npz["t"][0] < npz["t"][-1] <= 3.0 and npz["t"].size < len(table)
    assert (tmp_path / "f.csv").stat().st_mode & 0o044 == 0o044  # readable by the group
    rc, out, err = run(["convert", path, "--info"])
    assert rc == 0 and "armed: 0.417 .. 5.521 s" in out and "vehicle_attitude" in out, err
    assert "normalised commands from actuator_outputs" in out
    rc, out, _ = run(["convert", path, "--info", "--json"])
    info = json.loads(out)
    assert info["topics"]["sensor_combined"]["samples"] > 1000
    assert "motor commands" in info["usable"]


def test_bad_logs_and_options_are_one_line(tmp_path):
    path = _sample()
    bad = tmp_path / "bad.ulg"
    bad.write_text("not a log")
    cut = tmp_path / "cut.ulg"
    cut.write_bytes(path.read_bytes()[:300_000])
    p, states, force = _flight(steps=100)
    no_attitude = tmp_path / "no_attitude.ulg"
    topics = flight_topics(states, force, 2e-3, [0, 1, 2, 3], every=EVERY)
    write_ulog(no_attitude, {k: v for k, v in topics.items() if k != "vehicle_attitude"})
    no_motors = tmp_path / "no_motors.ulg"
    write_ulog(no_motors, {k: v for k, v in topics.items() if "esc" not in k})
    out = ["--out", tmp_path / "x.csv"]
    cases = [
        ([bad, *out], "not a PX4 ULog file"),
        ([cut, *out], "truncated ULog"),
        ([tmp_path / "none.ulg", *out], "no such file"),
        ([no_attitude, *out], "no attitude"),
        ([no_motors, *out], "no motor signal"),
        ([path, "--motor-map", "1,2,2,4", *out], "not a permutation of the 4 rotors"),
        ([path, "--motor-map", "1,x", *out], "--motor-map: expected comma-separated"),
        ([path, "--segment", "2000,3000", *out], "--segment 2000,3000 is not within"),
        ([path, "--out", tmp_path / "x.txt"], "must end in .csv or .npz"),
        ([path], "--out FLIGHT.csv|.npz is required"),
    ]
    for argv, needle in cases:
        rc, _, err = run(["convert", *argv])
        assert rc == 2 and needle in err and err.count("\n") == 1, (argv, err)
    assert not (tmp_path / "x.csv").exists()


def test_a_flight_written_as_a_ulog_reads_back(tmp_path):
    """`write_ulog` (a jaxquad flight as PX4 logs it) and `read_ulog` are inverses: the same
    samples, positions, attitudes, rates and specific forces to float32 rounding, rotor
    speeds to the whole rpm an ESC reports, whatever the ESCs' order."""
    log = jq.generate_flight(jq.preset("crazyflie"), duration=2.0, rate=100.0, imu=True)
    path = tmp_path / "out.ulg"
    ulog.write_ulog(path, log, esc_order=[3, 1, 0, 2])
    flight = ulog.read_ulog(path)
    cols = lambda *names: np.column_stack([flight.column(c) for c in names])  # noqa: E731
    np.testing.assert_allclose(flight.column("t"), log.t, atol=1e-6)
    np.testing.assert_allclose(cols("x", "y", "z"), log.pos, atol=1e-6)
    np.testing.assert_allclose(cols("vx", "vy", "vz"), log.vel, atol=1e-6)
    quat = cols("qx", "qy", "qz", "qw")
    sign = np.sign(np.sum(quat * log.quat, axis=1, keepdims=True))
    np.testing.assert_allclose(quat, sign * log.quat, atol=1e-6)
    np.testing.assert_allclose(cols("p", "q", "r"), log.omega, atol=1e-5)
    np.testing.assert_allclose(cols("ax", "ay", "az"), log.accel, atol=1e-5)
    np.testing.assert_allclose(cols("w1", "w2", "w3", "w4"), log.rotor_speed, atol=0.06)
    # A vehicle whose rotor i is PX4 Motor motor_map[i - 1]: identify --motor-map.
    mapped = jq.read_log(path, 4, motor_map=(2, 4, 1, 3))
    np.testing.assert_allclose(mapped.rotor_speed, log.rotor_speed[:, [1, 3, 0, 2]], atol=0.06)
    with pytest.raises(jq.UserError, match="not a permutation"):
        jq.read_log(path, 4, motor_map=(1, 1, 2, 3))
    with pytest.raises(ValueError, match="esc_order must be a permutation"):
        ulog.write_ulog(path, log, esc_order=[0, 0, 1, 2])


def test_an_older_log_with_rates_beside_the_attitude_and_pwm_outputs(tmp_path):
    """The 2016-era schema: rates in vehicle_attitude (rollspeed, pitchspeed, yawspeed), no
    vehicle_angular_velocity, motors as PWM in actuator_outputs scaled by PWM_MAIN_MINn /
    PWM_MAIN_MAX (a per-channel value where set, the global one, else 1000-2000 us)."""
    p, states, force = _flight(steps=200)
    topics = flight_topics(states, force, 2e-3, [0, 1, 2, 3], armed=None)
    fields, rows = topics.pop("vehicle_attitude")
    rates = states.omega @ F
    rows = dict(rows, rollspeed=rates[:, 0], pitchspeed=rates[:, 1], yawspeed=rates[:, 2])
    fields = fields + [("float", n, 1) for n in ("rollspeed", "pitchspeed", "yawspeed")]
    topics["vehicle_attitude"] = (fields, rows)
    del topics["vehicle_angular_velocity"], topics["esc_status"], topics["struct:esc_report"]
    u = np.linspace(0.1, 0.9, len(states.pos))[:, None] * np.array([1.0, 0.9, 0.8, 0.7])
    lo = np.array([1100.0, 1000.0, 1000.0, 1000.0])  # channel 1 has its own minimum
    hi = np.array([1900.0, 1900.0, 1900.0, 1900.0])
    pwm = np.column_stack([lo + u * (hi - lo), np.full(len(u), 1500.0)])  # a fifth: a servo
    stamps = np.rint(np.arange(len(u)) * 2e-3 * 1e6).astype(np.int64) + 2_000_000
    topics["actuator_outputs"] = (
        [("uint32_t", "noutputs", 1), ("float", "output", 5)],
        {"timestamp": stamps, "noutputs": np.full(len(u), 5), "output": pwm},
    )
    path = tmp_path / "old.ulg"
    write_ulog(path, topics, params={"PWM_MAIN_MIN1": 1100, "PWM_MAIN_MAX": 1900})
    flight = ulog.read_ulog(path)
    assert flight.rotors == "u" and flight.sources["p q r"] == "vehicle_attitude"
    k = np.rint((flight.column("t") - 1.0) / 2e-3).astype(int)
    rates = np.column_stack([flight.column(c) for c in ("p", "q", "r")])
    np.testing.assert_allclose(rates, states.omega[k], atol=1e-5)
    got = np.column_stack([flight.column(f"u{i}") for i in (1, 2, 3, 4)])
    np.testing.assert_allclose(got, u[k], atol=1e-5)


def test_a_log_with_a_gap_is_read_and_the_gap_reported(tmp_path):
    p, states, force = _flight(steps=300)
    topics = flight_topics(states, force, 2e-3, [0, 1, 2, 3], armed=None)
    fields, rows = topics["vehicle_attitude"]
    keep = np.ones(len(rows["timestamp"]), bool)
    keep[100:150] = False  # 0.1 s without attitude from t = 1.198 s
    topics["vehicle_attitude"] = (fields, {k: np.asarray(v)[keep] for k, v in rows.items()})
    path = tmp_path / "gap.ulg"
    write_ulog(path, topics)
    flight = ulog.read_ulog(path)
    assert len(flight.table) == keep.sum()
    (start, length), *others = flight.gaps
    assert not others and start == pytest.approx(1.198) and length == pytest.approx(0.102)
    rc, out, err = run(["convert", path, "--out", tmp_path / "gap.csv"])
    assert rc == 0 and "gap: 0.102 s without samples from 1.198 s" in out, (out, err)


def test_logs_are_cut_at_their_gaps_for_identification():
    """A rotor speed is held until the next sample, so a log is fitted apart on each side of
    a gap (longer than five median periods); a stretch too short to fit is dropped."""
    from jaxquad.sysid.logs import split_at_gaps

    t = np.concatenate(
        [np.arange(100) * 0.01, 1.5 + np.arange(10) * 0.01, 2.0 + np.arange(60) * 0.01]
    )
    n = len(t)
    log = jq.FlightLog(
        t=t, rotor_speed=np.ones((n, 4)), pos=np.zeros((n, 3)), quat=np.tile([0, 0, 0, 1.0], (n, 1))
    )
    parts = split_at_gaps(log)
    assert [p.num_samples for p in parts] == [100, 60]
    np.testing.assert_array_equal(parts[1].t, t[110:])
    assert len(split_at_gaps(log.slice(0, 100))) == 1
