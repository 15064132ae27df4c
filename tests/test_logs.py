"""Flight logs: CSV and NPZ round trips, unit conversion, and every refusal naming the file,
the line and the column (also through `jaxquad identify`, without a traceback)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import run as _run

from jaxquad.errors import UserError
from jaxquad.sysid.logs import FlightLog, log_columns, read_log, write_log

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
