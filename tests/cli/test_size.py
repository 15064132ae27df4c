"""`jaxquad size`: JSON and text output against the formulas written out by hand, and the
refusals."""

from __future__ import annotations

import json

import pytest
from helpers import EXAMPLE, hand
from helpers import run as run_cli

SIZE = ["size", "--mass", 1.2, "--rotors", 4, "--rotor-radius", 0.12, "--thrust-ratio", 2.0,
        "--top-area", 0.05]  # fmt: skip


def test_cli_json():
    rc, out, err = run_cli([*SIZE, "--json"])
    assert (rc, err) == (0, ""), err
    values = json.loads(out)
    ref = hand(**EXAMPLE)
    for key in ("hover_induced_velocity", "hover_power_ideal", "max_climb_rate"):
        assert values[key] == pytest.approx(ref[key], rel=1e-12)
    assert values["max_forward_speed"] == pytest.approx(ref["max_forward_speed"], rel=1e-12)
    assert values["hover_throttle"] == 0.5 and values["figure_of_merit"] == 1.0


def test_cli_json_options():
    rc, out, err = run_cli(
        [*SIZE, "--rho", 1.0, "--cd", 1.1, "--gravity", 9.8, "--figure-of-merit", 0.6, "--json"]
    )
    assert rc == 0, err
    values = json.loads(out)
    ref = hand(**EXAMPLE, rho=1.0, cd=1.1, g=9.8)
    for key, value in ref.items():
        assert values[key] == pytest.approx(value, rel=1e-12), key
    assert values["hover_power"] == pytest.approx(ref["hover_power_ideal"] / 0.6, rel=1e-12)


def test_cli_text():
    rc, out, err = run_cli([*SIZE, "--figure-of-merit", 0.7])
    assert (rc, err) == (0, ""), err
    assert "hover induced velocity" in out and "5.20635 m/s" in out
    assert "max forward speed" in out and "22.8651 m/s" in out
    assert "hover power at FM 0.7" in out


@pytest.mark.parametrize(
    "change, option",
    [
        (("--thrust-ratio", 1.0), "--thrust-ratio"),
        (("--thrust-ratio", 0.5), "--thrust-ratio"),
        (("--rotors", 0), "--rotors"),
        (("--rotors", 2.5), "--rotors"),
        (("--mass", -1), "--mass"),
        (("--mass", "nan"), "--mass"),
        (("--rotor-radius", 0), "--rotor-radius"),
        (("--top-area", "x"), "--top-area"),
        (("--rho", 0), "--rho"),
        (("--cd", -1.3), "--cd"),
        (("--gravity", "inf"), "--gravity"),
        (("--figure-of-merit", 1.5), "--figure-of-merit"),
        (("--figure-of-merit", 0), "--figure-of-merit"),
    ],
)
def test_cli_refuses_bad_options(change, option):
    argv = list(SIZE)
    if change[0] in argv:
        argv[argv.index(change[0]) + 1] = change[1]
    else:
        argv += list(change)
    rc, out, err = run_cli(argv)
    assert rc == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and option in err, err


def test_cli_requires_options():
    rc, _, err = run_cli(SIZE[:-2])
    assert rc == 2 and "--top-area" in err and len(err.strip().splitlines()) == 1
