"""`jaxquad ground`: the example cases of the course notes through the command line, a preset
with overrides and a plot, and the refusals."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from helpers import IZ, KMH, RW, TAN, A, L, M, example_delta, reference_forces
from helpers import run as run_cli

from jaxquad.extras.ground import EXAMPLE_CASES

COLUMNS = "t,x,y,yaw,v,yaw_rate,steer,F_traction,F_front,F_rear,motor_torque".split(",")


def read_csv(path: Path) -> dict[str, np.ndarray]:
    header = path.read_text().splitlines()[0].split(",")
    assert header == COLUMNS
    data = np.loadtxt(path, delimiter=",", skiprows=1)
    return {name: data[:, i] for i, name in enumerate(header)}


CAR_OPTIONS = [
    "--mass", M, "--yaw-inertia", IZ, "--wheelbase", L, "--cg-to-rear", A, "--wheel-radius", RW,
]  # fmt: skip


@pytest.mark.parametrize("name", list(EXAMPLE_CASES))
def test_cli_example_cases(tmp_path, name):
    kmh, accel, until = EXAMPLE_CASES[name]
    out = tmp_path / "car.csv"
    argv = ["ground", *CAR_OPTIONS, "--turn-radius", 20, "--speed-kmh", kmh, "--out", out]
    if accel:
        argv += ["--accel", accel, "--until-kmh", until]
    rc, stdout, err = run_cli(argv)
    assert (rc, err) == (0, ""), err
    assert "F_front" in stdout
    col = read_csv(out)
    delta = example_delta()
    np.testing.assert_allclose(col["steer"], delta, rtol=1e-15)
    np.testing.assert_allclose(col["yaw_rate"], col["v"] * TAN / L, rtol=1e-14)
    final = (until if until else kmh) * KMH
    lap = 2 * math.pi * 20.0 / final
    switch = (final - kmh * KMH) / accel if accel else 0.0
    assert col["t"][-1] == pytest.approx(switch + lap, rel=1e-12)  # default duration
    np.testing.assert_allclose(np.hypot(col["x"], col["y"] - 20.0), 20.0, rtol=1e-8)  # on the curve
    for k in range(0, len(col["t"]), 37):
        row_accel = accel if col["t"][k] < switch - 1e-12 else 0.0
        ref = reference_forces(col["v"][k], row_accel, lambda t: delta)
        got = [col[c][k] for c in ("F_traction", "F_front", "F_rear", "motor_torque")]
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-6)


def test_cli_preset_override_and_plot(tmp_path):
    out, png = tmp_path / "car.csv", tmp_path / "car.png"
    rc, _, err = run_cli(
        ["ground", "--preset", "example", "--wheel-inertia", 1.5, "--steer-deg", 5.0,
         "--speed-kmh", 50, "--accel", 2.0, "--duration", 1.0, "--dt", 0.05,
         "--out", out, "--plot", png]
    )  # fmt: skip
    assert (rc, err) == (0, ""), err
    assert png.stat().st_size > 10_000
    col = read_csv(out)
    assert len(col["t"]) == 21 and col["t"][-1] == pytest.approx(1.0)
    assert col["v"][-1] == pytest.approx(50 * KMH + 2.0, rel=1e-13)
    np.testing.assert_allclose(col["steer"], math.radians(5.0), rtol=1e-15)
    np.testing.assert_allclose(col["motor_torque"], col["F_traction"] * RW + 1.5 * 2.0 / RW)


@pytest.mark.parametrize(
    "extra, option",
    [
        (["--until-kmh", 100], "--until-kmh"),
        (["--accel", 2, "--until-kmh", 60], "--until-kmh"),
        (["--accel", -2, "--until-kmh", 100], "--until-kmh"),
        (["--accel", 0], "--accel"),
        (["--accel", -10, "--duration", 5], "--accel"),
        (["--accel", 1], "--duration"),
        (["--cg-to-rear", 2.5], "--cg-to-rear"),
        (["--cg-to-rear", 0], "--cg-to-rear"),
        (["--mass", -1], "--mass"),
        (["--mass", "nan"], "--mass"),
        (["--mass", "heavy"], "--mass"),
        (["--yaw-inertia", 0], "--yaw-inertia"),
        (["--wheelbase", "inf"], "--wheelbase"),
        (["--wheel-radius", 0], "--wheel-radius"),
        (["--wheel-inertia", -0.1], "--wheel-inertia"),
        (["--steer-deg", 8], "--steer-deg"),
        (["--steer-deg", 95], "--steer-deg"),
        (["--turn-radius", 0], "--turn-radius"),
        (["--speed-kmh", -80], "--speed-kmh"),
        (["--duration", 0], "--duration"),
        (["--dt", 10, "--duration", 1], "--dt"),
        (["--dt", 1e-9], "--dt"),
        (["--plot", "car.jpg"], "--plot"),
        (["--preset", "sports"], "--preset"),
    ],
)
def test_cli_refuses_bad_options(tmp_path, extra, option):
    base = {"--preset": "example", "--turn-radius": 20, "--speed-kmh": 80}
    argv = ["ground"]
    for key, value in base.items():
        if key not in extra:
            argv += [key, value]
    argv += [*extra, "--out", tmp_path / "car.csv"]
    rc, out, err = run_cli(argv)
    assert rc == 2
    assert len(err.strip().splitlines()) == 1 and option in err, err
    assert "Traceback" not in err
    assert not (tmp_path / "car.csv").exists()


@pytest.mark.parametrize(
    "argv, option",
    [
        (["--turn-radius", 20, "--speed-kmh", 80], "--mass"),
        (["--preset", "example", "--speed-kmh", 80], "--turn-radius"),
        (["--preset", "example", "--turn-radius", 20], "--speed-kmh"),
    ],
)
def test_cli_requires_options(tmp_path, argv, option):
    rc, _, err = run_cli(["ground", *argv, "--out", tmp_path / "car.csv"])
    assert rc == 2 and option in err and len(err.strip().splitlines()) == 1, err


def test_cli_refuses_bad_out(tmp_path):
    rc, _, err = run_cli(
        ["ground", "--preset", "example", "--turn-radius", 20, "--speed-kmh", 80,
         "--out", tmp_path / "car.npz"]
    )  # fmt: skip
    assert rc == 2 and "--out" in err
