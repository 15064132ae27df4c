"""`jaxquad track`: the feed-forward rotor speeds it writes for a circle, flown open loop as
zero-order-hold commands from the CSV's first state, by `jaxquad.rollout` and by an
independent simulator written here (numpy + scipy `solve_ivp` of the seed assignment's
Euler-angle equations), stay on the reference circle; waypoint files, plots, warnings and
refusals.
"""

from __future__ import annotations

import math
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import DT, DURATION, HEIGHT, RADIUS, STEPS, TIMES, WAYPOINTS, run
from scipy.integrate import solve_ivp

import jaxquad

COLUMNS4 = "t,x,y,z,vx,vy,vz,qx,qy,qz,qw,p,q,r,w1,w2,w3,w4,roll,pitch,yaw".split(",")


def read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    with open(path) as fh:
        header = fh.readline().strip().split(",")
    return header, np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)


@pytest.fixture(scope="module")
def seed() -> jaxquad.Params:
    return jaxquad.preset("seed004", dtype=jnp.float64)


# --------------------------------------------------------------------------- replaying the ZOH CSV


SEED = {
    "mass": 0.450,
    "arm": 0.225,
    "k": 2.98e-6,
    "b": 1.14e-7,
    "inertia": np.diag([4.85e-3, 4.85e-3, 8.80e-3]),
    "g": 9.81,
}


def _seed_rhs(t, x, w):
    """The course notes' equations: position, velocity, ZYX Euler angles, body rates;
    "+" layout; numpy only."""
    m, arm, k, b, inertia, g = (SEED[n] for n in ("mass", "arm", "k", "b", "inertia", "g"))
    phi, theta, psi = x[6:9]
    omega = x[9:12]
    w2 = w * w
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    thrust = k * w2.sum()
    # R = Rz(psi) Ry(theta) Rx(phi); acceleration = R e_z T / m - g e_z.
    acc = thrust / m * np.array([cp * st * cf + sp * sf, sp * st * cf - cp * sf, ct * cf])
    acc[2] -= g
    euler_rate = np.array(
        [
            omega[0] + (sf * omega[1] + cf * omega[2]) * st / ct,
            cf * omega[1] - sf * omega[2],
            (sf * omega[1] + cf * omega[2]) / ct,
        ]
    )
    torque = np.array(
        [k * arm * (w2[3] - w2[1]), k * arm * (w2[2] - w2[0]), b * (w2[0] - w2[1] + w2[2] - w2[3])]
    )
    j = np.diag(inertia)  # diagonal: J^-1 is a division; w x (J w) written out (np.cross is slow)
    jw = j * omega
    gyro = np.array(
        [
            omega[1] * jw[2] - omega[2] * jw[1],
            omega[2] * jw[0] - omega[0] * jw[2],
            omega[0] * jw[1] - omega[1] * jw[0],
        ]
    )
    omega_dot = (torque - gyro) / j
    return np.concatenate([x[3:6], acc, euler_rate, omega_dot])


def _fly_zoh_independently(t_rows: np.ndarray, w_rows: np.ndarray, x0: np.ndarray):
    """Positions at t_rows of the seed equations under w row i held on [t_i, t_i+1)."""
    x = x0.copy()
    out = [x[:3].copy()]
    for i in range(len(t_rows) - 1):
        sol = solve_ivp(
            _seed_rhs,
            (t_rows[i], t_rows[i + 1]),
            x,
            method="DOP853",
            args=(w_rows[i],),
            rtol=1e-11,
            atol=1e-12,
        )
        x = sol.y[:, -1]
        out.append(x[:3].copy())
    return np.asarray(out)


@pytest.fixture(scope="module")
def track_csv(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("track") / "circle.csv"
    rc, out, err = run(
        [
            "track",
            "--preset",
            "seed004",
            "--trajectory",
            "circle",
            "--radius",
            RADIUS,
            "--height",
            HEIGHT,
            "--duration",
            DURATION,
            "--dt",
            DT,
            "--out",
            path,
        ]
    )
    assert (rc, out, err) == (0, "", "")
    return path


def test_track_csv_rows_and_start(track_csv):
    header, table = read_csv(track_csv)
    assert header == COLUMNS4
    assert table.shape == (STEPS + 1, len(COLUMNS4))
    np.testing.assert_allclose(table[:, 0], np.arange(STEPS + 1) * DT, rtol=1e-15)
    # At rest at (R, 0, H), level, and back there at the end.
    np.testing.assert_allclose(table[0, 1:14], [RADIUS, 0, HEIGHT] + [0] * 6 + [1, 0, 0, 0])
    np.testing.assert_allclose(table[-1, 1:4], [RADIUS, 0, HEIGHT], atol=1e-12)
    # The last row commands hover (after the lap); the first one already torques about x.
    hover = float(jaxquad.hover_speed(jaxquad.preset("seed004", dtype=jnp.float64)))
    np.testing.assert_allclose(table[-1, 14:18], hover, rtol=1e-3)
    assert table[0, 17] < table[0, 15]  # roll torque k l (w4^2 - w2^2) < 0 at t = 0+


def test_zoh_replay_of_the_csv_stays_on_the_circle(track_csv, seed):
    """The CRUCIAL check: the CSV's w columns flown open loop as zero-order-hold commands from
    the CSV's first state stay within 1 cm of the circle for the whole lap, by jaxquad.rollout
    and by the independent solve_ivp simulator. (Measured: about 2e-8 m for both.)"""
    header, table = read_csv(track_csv)
    col = {name: table[:, i] for i, name in enumerate(header)}
    t = col["t"]
    w = table[:, header.index("w1") : header.index("w4") + 1]
    ref = table[:, 1:4]
    # jaxquad.rollout: row k held over [k dt, (k+1) dt).
    state0 = jaxquad.State(
        pos=jnp.asarray(table[0, 1:4]),
        vel=jnp.asarray(table[0, 4:7]),
        quat=jnp.asarray(table[0, 7:11]),
        omega=jnp.asarray(table[0, 11:14]),
        rotor_speed=jnp.asarray(w[0]),
    )
    states = jaxquad.rollout(seed, state0, jnp.asarray(w[:-1]), DT)
    jq = np.asarray(states.pos)
    # Independent: the seed equations with scipy, reading the CSV's rows as the hold times.
    x0 = np.concatenate([table[0, 1:7], [col["roll"][0], col["pitch"][0], col["yaw"][0]]])
    x0 = np.concatenate([x0, table[0, 11:14]])
    ind = _fly_zoh_independently(t, w, x0)
    for name, pos in (("jaxquad.rollout", jq), ("solve_ivp", ind)):
        to_ref = np.linalg.norm(pos - ref, axis=1).max()
        to_circle = np.hypot(np.hypot(pos[:, 0], pos[:, 1]) - RADIUS, pos[:, 2] - HEIGHT).max()
        print(f"{name}: max deviation from the reference {to_ref:.3g} m, circle {to_circle:.3g} m")
        assert to_circle < 0.01, name  # within 1 cm of the circle
        assert to_ref < 0.01, name
        assert to_ref < 1e-6, name  # what the discretisation actually achieves
    assert np.abs(jq - ind).max() < 1e-6


# --------------------------------------------------------------------------- the command line


def test_track_waypoints_npz_and_plot(tmp_path):
    """Minimum snap through a waypoint file; --duration extends it (hovering at the end)."""
    wp = tmp_path / "wp.csv"
    rows = ["t,x,y,z"] + [
        ",".join(repr(float(v)) for v in [t, *p]) for t, p in zip(TIMES, WAYPOINTS, strict=True)
    ]
    wp.write_text("\n".join(rows) + "\n")
    out, png = tmp_path / "wp.npz", tmp_path / "wp.png"
    argv = ["track", "--dt", 0.01, "--trajectory", "waypoints", wp, "--duration", 6]
    rc, _, err = run([*argv, "--out", out, "--plot", png])
    assert (rc, err) == (0, "")
    with np.load(out) as npz:
        assert list(npz.files) == COLUMNS4
        assert npz["t"].shape == (601,)
        for name, axis in (("x", 0), ("y", 1), ("z", 2)):
            np.testing.assert_allclose(npz[name][[0, 150, 300, 500]], WAYPOINTS[:, axis])
            np.testing.assert_allclose(npz[name][-100:], WAYPOINTS[-1, axis], atol=1e-12)
        np.testing.assert_array_equal(npz["vx"][-100:], 0.0)
    assert png.read_bytes().startswith(b"\x89PNG")


def test_track_bad_options_are_one_line_errors(tmp_path):
    good = ["--dt", 0.01, "--out", tmp_path / "x.csv"]
    circle = ["--trajectory", "circle", "--radius", 1, "--height", 1, "--duration", 2]
    wp = tmp_path / "wp.csv"
    wp.write_text("t,x,y,z\n0,0,0,0\n1,1,0,0\n")
    cases = [
        (["--trajectory", "spiral", "--duration", 2, *good], "--trajectory"),
        (["--trajectory", "waypoints", *good], "--trajectory waypoints"),
        (["--trajectory", "circle", "extra.csv", "--radius", 1, "--height", 1, *good], "circle"),
        (["--trajectory", "circle", "--height", 1, "--duration", 2, *good], "--radius"),
        (["--trajectory", "circle", "--radius", 1, "--duration", 2, *good], "--height"),
        (["--trajectory", "circle", "--radius", 1, "--height", 1, *good], "--duration"),
        ([*circle[:3], -1, *circle[4:], *good], "--radius"),
        ([*circle[:3], "abc", *circle[4:], *good], "--radius"),
        ([*circle, "--center", "1,2,3", *good], "--center"),
        ([*circle, "--start", "0,0,0", *good], "--start"),
        (
            ["--trajectory", "line", "--start", "0,0", "--end", "1,1,1", "--duration", 2, *good],
            "--start",
        ),
        (["--trajectory", "line", "--start", "0,0,0", "--duration", 2, *good], "--end"),
        (
            [
                "--trajectory",
                "line",
                "--start",
                "0,0,0",
                "--end",
                "1,1,1",
                "--radius",
                1,
                "--duration",
                2,
                *good,
            ],
            "--radius",
        ),
        ([*circle, "--dt", 0.3, "--out", tmp_path / "x.csv"], "--duration"),
        ([*circle, "--dt", 0, "--out", tmp_path / "x.csv"], "--dt"),
        ([*circle, "--dt", 0.01, "--out", tmp_path / "x.txt"], "--out"),
        ([*circle, *good, "--plot", tmp_path / "x.jpg"], "--plot"),
        ([*circle, *good, "--preset", "nope"], "--preset"),
        ([*circle, *good, "--params", tmp_path / "missing.toml"], "missing.toml"),
        (["--trajectory", "waypoints", tmp_path / "none.csv", *good], "none.csv"),
        (["--trajectory", "waypoints", wp, "--duration", 0.5, *good], "--duration"),
    ]
    bad_files = {
        "cols.csv": ("t,x,y\n0,0,0\n1,1,1\n", "column 'z'"),
        "extra.csv": ("t,x,y,z,yaw\n0,0,0,0,0\n1,1,1,1,0\n", "column 'yaw'"),
        "time.csv": ("t,x,y,z\n0,0,0,0\n2,1,1,1\n1,2,2,2\n", "line 4"),
        "neg.csv": ("t,x,y,z\n-1,0,0,0\n1,1,1,1\n", "line 2"),
        "one.csv": ("t,x,y,z\n0,0,0,0\n", "two waypoints"),
        "nan.csv": ("t,x,y,z\n0,0,0,0\n1,nan,1,1\n", "line 3"),
    }
    for name, (text, needle) in bad_files.items():
        (tmp_path / name).write_text(text)
        cases.append((["--trajectory", "waypoints", tmp_path / name, *good], needle))
    for argv, needle in cases:
        rc, out, err = run(["track", *argv])
        assert rc == 2, (argv, err)
        assert out == "" and err.count("\n") == 1 and "Traceback" not in err, (argv, err)
        assert err.startswith("jaxquad track: error:") and needle in err, (argv, err)
    assert not (tmp_path / "x.csv").exists()


def test_track_warns_when_infeasible(tmp_path):
    """A 1 m circle in 1 s needs more torque than the rotors' thrust can give: a warning on
    stderr, the file is still written, exit status 0."""
    out = tmp_path / "fast.csv"
    rc, _, err = run(
        [
            "track",
            "--trajectory",
            "circle",
            "--radius",
            1,
            "--height",
            1,
            "--duration",
            1,
            "--dt",
            0.01,
            "--out",
            out,
        ]
    )
    assert rc == 0 and err.startswith("jaxquad track: warning: infeasible"), err
    assert "negative thrust" in err and err.count("\n") == 1, err
    assert out.exists()
