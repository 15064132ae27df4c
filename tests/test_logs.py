"""Flight logs: CSV and NPZ round trips, unit conversion, and every refusal naming the file,
the line and the column (through `jaxquad identify`: tests/cli/test_identify.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import CASES, N, _bad_csv, _log, _table, _write_csv

from jaxquad.errors import UserError
from jaxquad.sysid.logs import log_columns, read_log, write_log


@pytest.mark.parametrize("suffix", [".csv", ".npz"])
@pytest.mark.parametrize("imu", [True, False])
def test_round_trip(tmp_path, suffix, imu):
    log = _log(imu)
    path = tmp_path / f"log{suffix}"
    write_log(path, log)
    back = read_log(path, 4)
    for name in ("t", "rotor_speed", "pos", "quat", "vel", "omega"):
        np.testing.assert_allclose(getattr(back, name), getattr(log, name), rtol=1e-15)
    if imu:
        np.testing.assert_allclose(back.accel, log.accel, rtol=1e-15)
    else:
        assert back.accel is None
    assert back.source == str(path)


def test_columns_follow_the_trajectory_order():
    cols = log_columns(_log())
    assert cols[:14] == "t x y z vx vy vz qx qy qz qw p q r".split()
    assert cols[14:] == ["w1", "w2", "w3", "w4", "roll", "pitch", "yaw", "ax", "ay", "az"]


def test_rotor_units_rpm(tmp_path):
    log = _log()
    path = tmp_path / "log.csv"
    write_log(path, log)
    rpm = read_log(path, 4, rotor_units="rpm")
    np.testing.assert_allclose(rpm.rotor_speed, log.rotor_speed * 2 * math.pi / 60)


def test_optional_columns_and_euler_attitude(tmp_path):
    """Positions with roll/pitch/yaw instead of a quaternion; no velocities or rates."""
    log = _log()
    header, table = _table(log)
    keep = ["t", "x", "y", "z", "w1", "w2", "w3", "w4", "roll", "pitch", "yaw"]
    path = tmp_path / "euler.csv"
    _write_csv(path, keep, table[:, [header.index(c) for c in keep]])
    back = read_log(path, 4)
    assert back.vel is None and back.omega is None and back.accel is None
    np.testing.assert_allclose(back.quat, log.quat, atol=1e-12)


def test_imu_only_log(tmp_path):
    log = _log()
    header, table = _table(log)
    keep = ["t", "p", "q", "r", "ax", "ay", "az", "w1", "w2", "w3", "w4", "battery"]
    path = tmp_path / "imu.csv"
    extra = np.column_stack([table, np.full(N, 12.0)])
    _write_csv(path, keep, extra[:, [(header + ["battery"]).index(c) for c in keep]])
    back = read_log(path, 4)
    assert not back.has_pose and back.has_imu
    np.testing.assert_allclose(back.accel, log.accel)


def test_rotor_count_inferred(tmp_path):
    path = tmp_path / "log.csv"
    write_log(path, _log())
    assert read_log(path).num_rotors == 4


# --------------------------------------------------------------------------- refusals


@pytest.mark.parametrize("case", list(CASES), ids=list(CASES))
def test_bad_csv_refused(tmp_path, case):
    edit, expected = CASES[case]
    path = _bad_csv(tmp_path, edit)
    with pytest.raises(UserError) as info:
        read_log(path, 4)
    message = str(info.value)
    assert path in message
    for part in expected:
        assert part in message, message
    assert "\n" not in message


def test_ragged_and_empty_csv(tmp_path):
    path = tmp_path / "ragged.csv"
    path.write_text("t,x\n0,1\n0.1\n")
    with pytest.raises(UserError, match=r"ragged.csv: line 3"):
        read_log(path, 4)
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    with pytest.raises(UserError, match="line 1"):
        read_log(empty, 4)
    with pytest.raises(UserError, match="no such file"):
        read_log(tmp_path / "missing.csv", 4)


def test_bad_npz_refused(tmp_path):
    log = _log()
    header, table = _table(log)
    arrays = {name: table[:, i].copy() for i, name in enumerate(header)}
    arrays["p"][6] = np.inf
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    with pytest.raises(UserError, match=r"bad.npz: row 7: non-finite value in column 'p'"):
        read_log(path, 4)
    arrays["p"][6] = 0.0
    arrays["x"] = arrays["x"][:-1]
    np.savez(path, **arrays)
    with pytest.raises(UserError, match=r"array 'x' has a different length"):
        read_log(path, 4)
    junk = tmp_path / "junk.npz"
    junk.write_text("not a zip")
    with pytest.raises(UserError, match="junk.npz: not a readable NPZ"):
        read_log(junk, 4)


def test_bad_units_refused(tmp_path):
    path = tmp_path / "log.csv"
    write_log(path, _log())
    with pytest.raises(UserError, match="--rotor-units"):
        read_log(path, 4, rotor_units="deg/s")


def test_a_log_of_motor_commands_is_read_as_commands(tmp_path):
    """u1..uR without w columns: commands in [0, 1] (a value outside is refused with its line
    and column, and so is a rotor unit, which commands do not have)."""
    path = tmp_path / "u.csv"
    rows = ["t,x,y,z,qx,qy,qz,qw,u1,u2,u3,u4"]
    rows += [f"{0.01 * i},0,0,1,0,0,0,1,0.5,0.5,0.5,0.{i}" for i in range(5)]
    path.write_text("\n".join(rows) + "\n")
    log = read_log(path)
    assert log.commands and log.num_rotors == 4
    np.testing.assert_allclose(log.rotor_speed[:, 3], [0.0, 0.1, 0.2, 0.3, 0.4])
    path.write_text(path.read_text().replace("0.5,0.5,0.5,0.3", "0.5,1.5,0.5,0.3"))
    with pytest.raises(UserError, match=r"line 5: motor command 1.5 in column 'u2'"):
        read_log(path)
    with pytest.raises(UserError, match="motor commands u1..uR, not speeds"):
        read_log(path, rotor_units="rpm")
