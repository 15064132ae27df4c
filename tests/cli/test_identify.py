"""`jaxquad identify`: a fit from a noisy log of the truth end to end, and the refusals of
bad logs and options in one line without a traceback."""

from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest
from helpers import CASES, FIT, TRUTH, _bad_csv, _log, truth_flight
from helpers import run as _run

import jaxquad
from jaxquad.cli import main
from jaxquad.sysid.flights import NoiseModel, add_noise
from jaxquad.sysid.logs import write_log


@pytest.fixture(scope="module")
def flight() -> jaxquad.FlightLog:
    return truth_flight()


# --------------------------------------------------------------------------- the fit


def test_identify_command(tmp_path, flight):
    log = tmp_path / "flight.csv"
    jaxquad.write_log(log, add_noise(flight.replace(accel=None), NoiseModel(), 21))
    out, toml, png = tmp_path / "fit.json", tmp_path / "fit.toml", tmp_path / "fit.png"
    argv = ["identify", log, "--preset", "seed004", "--fit", "k_thrust,k_torque,inertia"]
    argv += ["--out", out, "--params-out", toml, "--plot", png]
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = main([str(a) for a in argv])
    assert rc == 0, err.getvalue()
    assert "k_thrust" in err.getvalue()  # the progress display and the summary
    fit = json.loads(out.read_text())
    for key in ("k_thrust", "k_torque", "inertia", "stderr", "correlation", "loss"):
        assert key in fit
    assert fit["iterations"] > 0 and fit["seconds"] > 0
    assert set(fit["stderr"]) == set(FIT)
    assert "k_torque/Izz" in fit["identifiable"]
    assert np.shape(fit["inertia"]) == (3, 3)
    assert abs(fit["k_thrust"] / TRUTH["k_thrust"] - 1) < 0.01
    fitted = jaxquad.load_params(toml)
    assert float(fitted.k_thrust) == pytest.approx(fit["k_thrust"], rel=1e-12)
    np.testing.assert_allclose(np.asarray(fitted.inertia), fit["inertia"], rtol=1e-12)
    assert float(fitted.mass) == 0.45
    assert png.stat().st_size > 10_000


def test_identify_reads_a_px4_log_with_esc_rotor_speeds(tmp_path, flight):
    """The noisy flight logged as PX4 would (NED/FRD, ESCs wired out of motor order, rotor
    speeds in whole rpm, a dropout, an IMU with constant biases) and identified from the
    .ulg directly with --imu-bias, cut at the dropout: the tolerances of the noisy CSV
    (k_thrust 1 %, Ixx and Iyy 3 %, k_torque/Izz 3 %), and each segment's biases found."""
    pytest.importorskip("pyulog")
    from ulog_writer import flight_topics, write_ulog

    noisy = add_noise(flight, NoiseModel(), 21)
    accel_bias, gyro_bias = np.array([0.2, -0.3, 0.25]), np.array([0.015, 0.01, -0.02])
    noisy = noisy.replace(accel=noisy.accel + accel_bias, omega=noisy.omega + gyro_bias)
    topics = flight_topics(noisy, noisy.accel, 1.0 / 200.0, esc_order=[1, 3, 0, 2], armed=None)
    fields, rows = topics["vehicle_attitude"]
    keep = np.ones(len(rows["timestamp"]), bool)
    keep[1000:1040] = False  # a 0.2 s dropout: the log is fitted on each side of it
    topics["vehicle_attitude"] = (fields, {k: np.asarray(v)[keep] for k, v in rows.items()})
    log = tmp_path / "flight.ulg"
    write_ulog(log, topics)
    out = tmp_path / "fit.json"
    rc, _, err = _run(["identify", log, "--preset", "seed004", "--out", out, "--imu-bias"])
    assert rc == 0 and "cut at its gaps into 2 segments" in err, err
    fit = json.loads(out.read_text())
    assert len(fit["imu_bias"]) == 2
    for segment in fit["imu_bias"]:  # in FLU, as the truth's
        np.testing.assert_allclose(segment["accel"], accel_bias, atol=0.02)
        np.testing.assert_allclose(segment["gyro"], gyro_bias, atol=0.006)
    assert abs(fit["k_thrust"] / TRUTH["k_thrust"] - 1) < 0.01
    for axis, name in enumerate(("Ixx", "Iyy")):
        assert abs(fit["inertia"][axis][axis] / TRUTH[name] - 1) < 0.03, name
    ratio = fit["k_torque"] / fit["inertia"][2][2]
    assert abs(ratio / (TRUTH["k_torque"] / TRUTH["Izz"]) - 1) < 0.03


# --------------------------------------------------------------------------- refusals


@pytest.mark.parametrize("case", ["non-finite", "missing rotor", "time repeats"])
def test_identify_refuses_bad_log_in_one_line(tmp_path, case):
    edit, expected = CASES[case]
    path = _bad_csv(tmp_path, edit)
    rc, out, err = _run(["identify", path, "--out", tmp_path / "fit.json"])
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("jaxquad identify: error:")
    assert path in lines[0]
    for part in expected:
        assert part in lines[0]
    assert not (tmp_path / "fit.json").exists()


@pytest.mark.parametrize(
    "argv, expected",
    [
        (["--fit", "k_thrust,wings"], "--fit: unknown parameter 'wings'"),
        (["--out", "fit.txt"], "--out"),
        (["--plot", "fit.jpg"], "--plot"),
        (["--params-out", "fit.yaml"], "--params-out"),
        (["--preset", "blimp"], "--preset blimp"),
        (["--rotor-units", "deg"], "--rotor-units"),
        (["--window", "-1"], "--window"),
        (["--params", "missing.toml"], "missing.toml"),
        (["--motor-delay", "soon"], "--motor-delay soon: a number of seconds or auto"),
        (["--motor-delay", "0.5"], "--motor-delay 0.5: at most 0.1 s either way"),
        (["--loss", "cauchy"], "--loss"),
        (["--motor-map", "2,1,4,3"], "--motor-map applies to PX4 logs (.ulg)"),
        (["--motor-map", "2,one"], "--motor-map: expected comma-separated PX4 motor numbers"),
    ],
)
def test_identify_refuses_bad_options(tmp_path, argv, expected):
    path = tmp_path / "log.csv"
    write_log(path, _log())
    base = ["identify", path, "--out", tmp_path / "fit.json"]
    rc, _, err = _run(base + argv)
    assert rc == 2, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert expected in err, err


def test_identify_refuses_a_log_of_another_vehicle(tmp_path):
    """A quadcopter log for the hexacopter preset: the rotor columns do not match."""
    path = tmp_path / "quad.csv"
    write_log(path, _log())
    rc, _, err = _run(["identify", path, "--preset", "hexacopter", "--out", tmp_path / "f.json"])
    assert rc == 2
    assert "missing column 'w5'" in err and "6 rotors" in err and str(path) in err


def test_identify_reads_a_px4_log_of_motor_commands_alone():
    """No ESC telemetry: normalised commands through a motor curve unknown to the fit (a = 0.65,
    idle 6 % of a w_max 20 % above the prior's). What a log of commands fixes is found within
    3 %: the hover command, the thrust slope there, Ixx and Iyy (this short flight leaves
    k_torque and Izz to their ratio)."""
    pytest.importorskip("pyulog")
    import tempfile
    from pathlib import Path

    from ulog_writer import flight_topics, write_ulog

    from jaxquad.sysid import commands

    prior = jaxquad.preset("crazyflie")
    truth = prior.replace(
        k_thrust=1.15 * prior.k_thrust, inertia=prior.inertia * np.array([1.2, 0.9, 1.3])
    )
    a, idle, w_max = 0.65, 0.06, 1.2 * float(prior.rotor_speed_max)
    flight = jaxquad.add_noise(
        jaxquad.generate_flight(truth, duration=8.0, rate=200.0, seed=3, imu=True),
        jaxquad.NoiseModel(),
        seed=4,
    )
    # The command of each logged speed: the root in [0, 1] of the curve.
    qa, qb, qc = (1 - idle) * (1 - a), (1 - idle) * a, idle - flight.rotor_speed / w_max
    u = (-qb + np.sqrt(qb * qb - 4 * qa * qc)) / (2 * qa)
    topics = flight_topics(flight.replace(rotor_speed=u * 3000.0), flight.accel, 1 / 200.0,
                           [0, 1, 2, 3], rotor="commands", armed=None)  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        log, out = Path(tmp) / "commands.ulg", Path(tmp) / "fit.json"
        write_ulog(log, topics)
        rc, _, err = _run(["identify", log, "--preset", "crazyflie", "--out", out, "--quiet"])
        assert rc == 0, err
        fit = json.loads(out.read_text())
    k = float(truth.k_thrust)
    hover = commands.hover_command(truth, k, a, idle, w_max)
    want = {
        "hover_command": hover,
        "thrust_slope_at_hover": commands.thrust_slope(k, a, idle, w_max, hover),
    }
    for name, value in want.items():
        assert abs(fit["identifiable"][name] / value - 1) < 0.03, (name, fit["identifiable"])
    for i in range(2):
        assert abs(fit["inertia"][i][i] / float(truth.inertia[i, i]) - 1) < 0.03
    assert "motor commands without rotor speeds" in " ".join(fit["notes"])
