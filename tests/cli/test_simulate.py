"""`jaxquad simulate`: open loop end to end (outputs, precision, controls, initial state,
parameters), closed loop (--controller, --trajectory), its refusals and its --help."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_one_line_refusal, run

import jaxquad
import jaxquad as jq
from jaxquad.cli import main

COLUMNS4 = "t,x,y,z,vx,vy,vz,qx,qy,qz,qw,p,q,r,w1,w2,w3,w4,roll,pitch,yaw".split(",")
DURATION, DT, STEPS = 0.2, 0.005, 40
SHORT = ["--duration", str(DURATION), "--dt", str(DT)]


def simulate_ok(*argv: object) -> None:
    rc, out, err = run(["simulate", *argv])
    assert (rc, err) == (0, ""), err


def read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    with open(path) as fh:
        header = fh.readline().strip().split(",")
    return header, np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)


def column(header: list[str], table: np.ndarray, name: str) -> np.ndarray:
    return table[:, header.index(name)]


def state_table(states: jaxquad.State) -> np.ndarray:
    """Columns x..wR of the trajectory CSV, from saved states."""
    return np.column_stack(
        [
            np.asarray(states.pos, np.float64),
            np.asarray(states.vel, np.float64),
            np.asarray(states.quat, np.float64),
            np.asarray(states.omega, np.float64),
            np.asarray(states.rotor_speed, np.float64),
        ]
    )


def scenario_rollout(params: jaxquad.Params, state0: jaxquad.State, steps: int, dt: float):
    return jaxquad.rollout(params, state0, jaxquad.scenario("seed004", params), dt, steps=steps)


@pytest.fixture(scope="module")
def outdir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("cli")


@pytest.fixture(scope="module")
def seed_runs(outdir) -> dict[str, Path]:
    """The seed scenario over 0.2 s: CSV, NPZ and PNG in float32, and CSV in float64."""
    paths = {
        "csv": outdir / "short.csv",
        "npz": outdir / "short.npz",
        "png": outdir / "short.png",
        "csv64": outdir / "short64.csv",
    }
    scenario = ["--preset", "seed004", "--scenario", "seed004", *SHORT]
    simulate_ok(*scenario, "--out", paths["csv"], "--plot", paths["png"])
    simulate_ok(*scenario, "--out", paths["npz"])
    simulate_ok(*scenario, "--out", paths["csv64"], "--x64")
    return paths


# --------------------------------------------------------------------------- outputs


def test_csv_columns_and_rows(seed_runs):
    header, table = read_csv(seed_runs["csv"])
    assert header == COLUMNS4
    assert table.shape == (STEPS + 1, len(COLUMNS4))
    np.testing.assert_allclose(column(header, table, "t"), np.arange(STEPS + 1) * DT, rtol=1e-15)
    assert np.all(np.isfinite(table))
    # Starts at rest at the origin, level, rotors at the first command (hover at t = 0).
    np.testing.assert_array_equal(table[0, 1:14], [0] * 9 + [1, 0, 0, 0])
    hover = float(jaxquad.hover_speed(jaxquad.preset("seed004", dtype=jnp.float32)))
    np.testing.assert_allclose(table[0, 14:18], hover, rtol=1e-7)
    assert column(header, table, "z")[-1] > 0.0


def test_npz_has_the_same_names_and_values(seed_runs):
    header, table = read_csv(seed_runs["csv"])
    with np.load(seed_runs["npz"]) as npz:
        assert list(npz.files) == COLUMNS4
        for i, name in enumerate(COLUMNS4):
            assert npz[name].shape == (STEPS + 1,)
            np.testing.assert_array_equal(npz[name], table[:, i])


def test_plot_writes_a_png(seed_runs):
    data = seed_runs["png"].read_bytes()
    assert data.startswith(b"\x89PNG\r\n\x1a\n") and len(data) > 10_000


def test_default_is_float32_and_x64_is_float64(seed_runs):
    header, t32 = read_csv(seed_runs["csv"])
    _, t64 = read_csv(seed_runs["csv64"])
    results = {}
    for dtype in (jnp.float32, jnp.float64):
        params = jaxquad.preset("seed004", dtype=dtype)
        results[dtype] = state_table(
            scenario_rollout(params, jaxquad.hover_state(params), STEPS, DT)
        )
    np.testing.assert_allclose(t64[:, 1:18], results[jnp.float64], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(t32[:, 1:18], results[jnp.float32], rtol=1e-6, atol=1e-7)
    # float32 really is float32: its rotor speeds are float32 numbers, off float64 by ~1e-5.
    w32 = t32[:, 14:18]
    np.testing.assert_array_equal(w32, w32.astype(np.float32).astype(np.float64))
    assert np.max(np.abs(w32 - t64[:, 14:18])) > 1e-9
    np.testing.assert_allclose(w32, t64[:, 14:18], rtol=1e-6)


def test_euler_integrator_differs_from_rk4(outdir, seed_runs):
    path = outdir / "euler.csv"
    simulate_ok("--scenario", "seed004", *SHORT, "--integrator", "euler", "--x64", "--out", path)
    header, euler = read_csv(path)
    _, rk4 = read_csv(seed_runs["csv64"])
    params = jaxquad.preset("seed004", dtype=jnp.float64)
    states = jaxquad.rollout(
        params,
        jaxquad.hover_state(params),
        jaxquad.scenario("seed004", params),
        DT,
        steps=STEPS,
        method="euler",
    )
    np.testing.assert_allclose(euler[:, 1:18], state_table(states), rtol=1e-12, atol=1e-12)
    assert not np.allclose(euler[:, 3], rk4[:, 3], rtol=0, atol=1e-9)


def test_seed_scenario_climbs_and_holds(outdir):
    path = outdir / "seed.csv"
    simulate_ok(
        "--preset",
        "seed004",
        "--scenario",
        "seed004",
        "--duration",
        4,
        "--dt",
        0.001,
        "--out",
        path,
    )
    header, table = read_csv(path)
    assert table.shape == (4001, len(COLUMNS4))
    z = column(header, table, "z")
    assert abs(z[2000] - 1.09) < 0.01, z[2000]
    assert abs(z[4000] - 1.09) < 0.01, z[4000]
    assert abs(z[4000] - z[2000]) < 1e-3
    assert z.max() < 1.1
    assert abs(column(header, table, "vz")[2000]) < 1e-3
    for name in ("x", "y", "vx", "vy", "qx", "qy", "qz", "p", "q", "r", "roll", "pitch", "yaw"):
        np.testing.assert_array_equal(column(header, table, name), 0.0, err_msg=name)


@pytest.mark.parametrize("preset", ["seed004", "hexacopter"])
def test_controls_file_matches_rollout(outdir, preset):
    params = jaxquad.preset(preset, dtype=jnp.float64)
    rotors = params.num_rotors
    hover = float(jaxquad.hover_speed(params))
    rows_t = [-0.1, 0.0125, 0.05, 0.1234]
    rows_w = [
        [hover] * rotors,
        [hover + 10.0 * (i + 1) for i in range(rotors)],
        [hover - 5.0 * i for i in range(rotors)],
        [hover + 3.0] * rotors,
    ]
    path = outdir / f"controls_{preset}.csv"
    lines = ["t," + ",".join(f"w{i + 1}" for i in range(rotors))]
    lines += [",".join(repr(v) for v in [t, *w]) for t, w in zip(rows_t, rows_w, strict=True)]
    path.write_text("\n".join(lines) + "\n")
    out = outdir / f"controls_{preset}.npz"
    simulate_ok("--preset", preset, "--controls", path, *SHORT, "--x64", "--out", out)

    commands = np.empty((STEPS, rotors))
    for k in range(STEPS):
        i = max(j for j, t in enumerate(rows_t) if t <= k * DT)
        commands[k] = rows_w[i]
    state0 = jaxquad.hover_state(params).replace(rotor_speed=jnp.asarray(commands[0]))
    expected = state_table(jaxquad.rollout(params, state0, jnp.asarray(commands), DT))
    names = COLUMNS4[:14] + [f"w{i + 1}" for i in range(rotors)]
    with np.load(out) as npz:
        got = np.column_stack([npz[n] for n in names[1:]])
        assert list(npz.files) == names + ["roll", "pitch", "yaw"]
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12)
    assert np.max(np.abs(got[:, :3])) > 0  # the commands did move the vehicle


def test_init_file_is_honoured(outdir):
    angle = 0.3
    init = {
        "pos": [1.0, -2.0, 3.0],
        "vel": [0.5, 0.0, -0.25],
        "quat": [0.0, math.sin(angle / 2), 0.0, math.cos(angle / 2)],
        "omega": [0.1, -0.2, 0.3],
        "rotor_speed": [600.0, 610.0, 620.0, 630.0],
    }
    path = outdir / "init.json"
    path.write_text(json.dumps(init))
    out = outdir / "init.csv"
    simulate_ok("--scenario", "seed004", *SHORT, "--x64", "--init", path, "--out", out)
    header, table = read_csv(out)
    np.testing.assert_allclose(
        table[0, 1:18],
        init["pos"] + init["vel"] + init["quat"] + init["omega"] + init["rotor_speed"],
        rtol=1e-15,
    )
    np.testing.assert_allclose(column(header, table, "pitch")[0], angle, rtol=1e-12)

    params = jaxquad.preset("seed004", dtype=jnp.float64)
    state0 = jaxquad.State(
        *(jnp.asarray(init[k], jnp.float64) for k in jaxquad.State.__dataclass_fields__)
    )
    expected = state_table(scenario_rollout(params, state0, STEPS, DT))
    np.testing.assert_allclose(table[:, 1:18], expected, rtol=1e-12, atol=1e-12)

    # A partial init file: the other components keep their defaults.
    path.write_text(json.dumps({"pos": [0.0, 0.0, 5.0]}))
    simulate_ok("--scenario", "seed004", *SHORT, "--x64", "--init", path, "--out", out)
    header, table = read_csv(out)
    np.testing.assert_array_equal(table[0, 1:14], [0, 0, 5] + [0] * 6 + [1, 0, 0, 0])
    np.testing.assert_allclose(table[0, 14:18], float(jaxquad.hover_speed(params)), rtol=1e-15)


def test_params_file_is_used(outdir):
    params = jaxquad.preset("seed004", dtype=jnp.float64).replace(mass=jnp.asarray(0.5))
    path = outdir / "heavy.toml"
    jaxquad.write_params_toml(params, path)
    out = outdir / "heavy.csv"
    simulate_ok("--params", path, "--scenario", "seed004", *SHORT, "--x64", "--out", out)
    _, table = read_csv(out)
    expected = state_table(scenario_rollout(params, jaxquad.hover_state(params), STEPS, DT))
    np.testing.assert_allclose(table[:, 1:18], expected, rtol=1e-12, atol=1e-12)


def test_diverged_state_exits_3(outdir):
    path = outdir / "wild.csv"
    path.write_text("t,w1,w2,w3,w4\n0,1e200,1e200,1e200,1e200\n")
    out = outdir / "wild.csv.out.csv"
    rc, stdout, err = run(["simulate", "--controls", path, *SHORT, "--out", out])
    assert rc == 3
    assert err.count("\n") == 1 and "non-finite" in err and "Traceback" not in err
    assert out.exists()


# --------------------------------------------------------------------------- closed loop


def test_cli_simulate_se3_tracks_the_circle(tmp_path):
    out = tmp_path / "circle.csv"
    rc, stdout, err = run(
        ["simulate", "--controller", "se3", "--trajectory", "circle", "--radius", "2"]
        + ["--height", "1", "--duration", "6", "--dt", "0.002", "--integrator", "euler"]
        + ["--out", out]
    )
    assert (rc, err) == (0, ""), err
    assert "position error" in stdout
    header = out.read_text().splitlines()[0].split(",")
    table = np.loadtxt(out, delimiter=",", skiprows=1)
    assert table.shape == (3001, len(header))
    t, pos = table[:, 0], table[:, 1:4]
    np.testing.assert_allclose(pos[0], [2.0, 0.0, 1.0], atol=1e-6)
    reference = jq.circle(2.0, 1.0, 6.0)
    ref = np.asarray(jax.jit(jax.vmap(lambda tt: reference(tt).pos))(jnp.asarray(t)))
    assert np.abs(pos - ref).max() < 0.01  # float32, Euler steps


def test_cli_simulate_lqr_recovers_a_hexacopter(tmp_path):
    init = tmp_path / "init.json"
    init.write_text(json.dumps({"pos": [0.2, 0.0, 1.1], "omega": [1.0, 0.0, 0.0]}))
    out = tmp_path / "lqr.npz"
    rc, stdout, err = run(
        ["simulate", "--preset", "hexacopter", "--controller", "lqr", "--height", "1"]
        + ["--duration", "3", "--dt", "0.001", "--integrator", "euler", "--init", init]
        + ["--x64", "--out", out]
    )
    assert (rc, err) == (0, ""), err
    data = np.load(out)
    final = [float(data[c][-1]) for c in ("x", "y", "z")]
    np.testing.assert_allclose(final, [0.0, 0.0, 1.0], atol=1e-3)


BASE = ["simulate", "--duration", "1", "--dt", "0.01", "--out", "x.csv"]


@pytest.mark.parametrize(
    "argv, names",
    [
        (["--controller", "fly"], ["--controller", "fly"]),
        (["--controller", "se3", "--scenario", "seed004"], ["--scenario", "--controller"]),
        (["--trajectory", "circle", "--scenario", "seed004"], ["--trajectory"]),
        (["--rate", "100", "--scenario", "seed004"], ["--rate"]),
        (["--controller", "se3", "--rate", "0"], ["--rate"]),
        (["--controller", "se3", "--rate", "300"], ["--rate", "300"]),
        (["--controller", "se3", "--rate", "1000"], ["--rate", "1000"]),
        (["--controller", "se3", "--trajectory", "spiral"], ["--trajectory", "spiral"]),
        (["--controller", "se3", "--trajectory", "circle", "--height", "1"], ["--radius"]),
        (["--controller", "se3", "--trajectory", "circle", "--radius", "-1"], ["--radius"]),
        (["--controller", "se3", "--trajectory", "line", "--radius", "1"], ["--radius"]),
        (["--controller", "se3", "--trajectory", "hover", "--radius", "1"], ["--radius"]),
        (["--controller", "se3", "--trajectory", "hover", "x.csv"], ["--trajectory", "hover"]),
        (["--controller", "se3", "--center", "1"], ["--center"]),
        (["--controller", "se3", "--height", "high"], ["--height"]),
        (
            ["--controller", "pd", "--trajectory", "circle", "--radius", "1", "--height", "1"],
            ["--controller", "pd", "hover"],
        ),
        (
            ["--controller", "lqr", "--trajectory", "line", "--start", "0,0,0", "--end", "1,0,0"],
            ["--controller", "lqr", "hover"],
        ),
    ],
)
def test_cli_refuses_bad_closed_loop_options(argv, names, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc, stdout, err = run([*BASE, *argv])
    assert rc == 2
    assert err.count("\n") == 1 and "Traceback" not in err
    for name in names:
        assert name in err, (name, err)
    assert not (tmp_path / "x.csv").exists()


# --------------------------------------------------------------------------- refusals


@pytest.fixture(scope="module")
def bad_files(outdir) -> dict[str, Path]:
    files = {
        "params_missing_mass": ("vehicle.toml", "k_thrust = 2.98e-6\nk_torque = 1e-7\n"),
        "params_json_syntax": ("vehicle.json", '{\n "mass": 0.45,\n "inertia": [1, 2, 3,\n}'),
        "params_suffix": ("vehicle.yaml", "mass: 1\n"),
        "controls_time": ("c_time.csv", "t,w1,w2,w3,w4\n0,600,600,600,600\n0,1,1,1,1\n"),
        "controls_rotors": ("c_rotors.csv", "t,w1,w2,w3\n0,600,600,600\n"),
        "controls_nan": ("c_nan.csv", "t,w1,w2,w3,w4\n0,600,600,600,600\n0.1,1,nan,1,1\n"),
        "init_quat": ("i_quat.json", '{"quat": [0, 0, 0, 2]}'),
        "init_key": ("i_key.json", '{"position": [0, 0, 0]}'),
        "init_syntax": ("i_syntax.json", '{\n"pos": [0, 0, 0]\n"vel": [0, 0, 0]}'),
    }
    out = {}
    for key, (name, text) in files.items():
        out[key] = outdir / name
        out[key].write_text(text)
    (outdir / "a_folder.csv").mkdir(exist_ok=True)
    out["folder"] = outdir / "a_folder.csv"
    return out


SCEN = ["--scenario", "seed004"]
OUT = "{outdir}/refused.csv"

# (case, argv after "simulate", fragments the one-line message must contain)
BAD_ARGS: list[tuple[str, list[str], list[str]]] = [
    ("unknown preset", ["--preset", "bogus", *SCEN, *SHORT, "--out", OUT], ["--preset", "bogus"]),
    (
        "preset and params",
        ["--preset", "seed004", "--params", "{params_missing_mass}", *SCEN, *SHORT, "--out", OUT],
        ["--params", "--preset"],
    ),
    ("no scenario or controls", [*SHORT, "--out", OUT], ["--scenario", "--controls"]),
    (
        "scenario and controls",
        [*SCEN, "--controls", "{controls_time}", *SHORT, "--out", OUT],
        ["--controls", "--scenario"],
    ),
    ("unknown scenario", ["--scenario", "loop", *SHORT, "--out", OUT], ["--scenario", "loop"]),
    (
        "negative duration",
        [*SCEN, "--duration", "-1", "--dt", "0.01", "--out", OUT],
        ["--duration"],
    ),
    ("zero duration", [*SCEN, "--duration", "0", "--dt", "0.01", "--out", OUT], ["--duration"]),
    ("word duration", [*SCEN, "--duration", "long", "--dt", "0.01", "--out", OUT], ["--duration"]),
    ("nan duration", [*SCEN, "--duration", "nan", "--dt", "0.01", "--out", OUT], ["--duration"]),
    ("inf duration", [*SCEN, "--duration", "inf", "--dt", "0.01", "--out", OUT], ["--duration"]),
    ("no duration", [*SCEN, "--dt", "0.01", "--out", OUT], ["--duration"]),
    ("negative dt", [*SCEN, "--duration", "1", "--dt", "-0.01", "--out", OUT], ["--dt"]),
    ("zero dt", [*SCEN, "--duration", "1", "--dt", "0", "--out", OUT], ["--dt"]),
    ("word dt", [*SCEN, "--duration", "1", "--dt", "small", "--out", OUT], ["--dt"]),
    ("no dt", [*SCEN, "--duration", "1", "--out", OUT], ["--dt"]),
    ("dt > duration", [*SCEN, "--duration", "0.2", "--dt", "0.5", "--out", OUT], ["--dt"]),
    (
        "not whole steps",
        [*SCEN, "--duration", "0.25", "--dt", "0.1", "--out", OUT],
        ["--duration", "--dt"],
    ),
    ("bad out suffix", [*SCEN, *SHORT, "--out", "{outdir}/traj.txt"], ["--out", "traj.txt"]),
    ("no out", [*SCEN, *SHORT], ["--out"]),
    ("out is a folder", [*SCEN, *SHORT, "--out", "{folder}"], ["--out", "a_folder.csv"]),
    (
        "bad plot suffix",
        [*SCEN, *SHORT, "--out", OUT, "--plot", "{outdir}/p.jpg"],
        ["--plot", "p.jpg"],
    ),
    (
        "params missing mass",
        ["--params", "{params_missing_mass}", *SCEN, *SHORT, "--out", OUT],
        ["vehicle.toml", "'mass'"],
    ),
    (
        "params JSON syntax",
        ["--params", "{params_json_syntax}", *SCEN, *SHORT, "--out", OUT],
        ["vehicle.json", "line 4"],
    ),
    (
        "params suffix",
        ["--params", "{params_suffix}", *SCEN, *SHORT, "--out", OUT],
        ["vehicle.yaml"],
    ),
    (
        "params missing file",
        ["--params", "{outdir}/nowhere.toml", *SCEN, *SHORT, "--out", OUT],
        ["nowhere.toml"],
    ),
    (
        "controls time",
        ["--controls", "{controls_time}", *SHORT, "--out", OUT],
        ["--controls", "c_time.csv", "line 3"],
    ),
    (
        "controls rotor count",
        ["--controls", "{controls_rotors}", *SHORT, "--out", OUT],
        ["--controls", "c_rotors.csv", "line 1", "'w4'"],
    ),
    (
        "controls nan",
        ["--controls", "{controls_nan}", *SHORT, "--out", OUT],
        ["c_nan.csv", "line 3", "'w2'"],
    ),
    (
        "controls missing file",
        ["--controls", "{outdir}/nowhere.csv", *SHORT, "--out", OUT],
        ["--controls", "nowhere.csv"],
    ),
    (
        "init quaternion",
        [*SCEN, *SHORT, "--init", "{init_quat}", "--out", OUT],
        ["--init", "i_quat.json", "'quat'"],
    ),
    (
        "init unknown key",
        [*SCEN, *SHORT, "--init", "{init_key}", "--out", OUT],
        ["i_key.json", "'position'"],
    ),
    (
        "init syntax",
        [*SCEN, *SHORT, "--init", "{init_syntax}", "--out", OUT],
        ["i_syntax.json", "line 3"],
    ),
    (
        "init missing file",
        [*SCEN, *SHORT, "--init", "{outdir}/nowhere.json", "--out", OUT],
        ["--init", "nowhere.json"],
    ),
    (
        "bogus integrator",
        [*SCEN, *SHORT, "--integrator", "bogus", "--out", OUT],
        ["--integrator", "bogus"],
    ),
    ("unknown option", [*SCEN, *SHORT, "--out", OUT, "--speed", "2"], ["--speed"]),
    ("wind two numbers", [*SCEN, *SHORT, "--out", OUT, "--wind", "1,2"], ["--wind", "'1,2'"]),
    ("wind not finite", [*SCEN, *SHORT, "--out", OUT, "--wind", "1,inf,0"], ["--wind"]),
    (
        "unknown turbulence",
        [*SCEN, *SHORT, "--out", OUT, "--turbulence", "strong"],
        ["--turbulence", "'strong'"],
    ),
    (
        "gust duration",
        [*SCEN, *SHORT, "--out", OUT, "--gust", "1,-0.5,0,2,0"],
        ["--gust", "DURATION"],
    ),
    ("gust four numbers", [*SCEN, *SHORT, "--out", OUT, "--gust", "1,0.5,0,2"], ["--gust"]),
    ("seed alone", [*SCEN, *SHORT, "--out", OUT, "--seed", "3"], ["--seed", "--turbulence"]),
    ("seed negative", [*SCEN, *SHORT, "--out", OUT, "--seed", "-1"], ["--seed"]),
]


def fill(argv: list[str], outdir: Path, files: dict[str, Path]) -> list[str]:
    names = {"outdir": str(outdir), **{k: str(v) for k, v in files.items()}}
    return [a.format(**names) for a in argv]


@pytest.mark.parametrize(("case", "argv", "fragments"), BAD_ARGS, ids=[c[0] for c in BAD_ARGS])
def test_bad_input_is_one_line_on_stderr(capsys, outdir, bad_files, case, argv, fragments):
    refused = outdir / "refused.csv"
    refused.unlink(missing_ok=True)
    rc = main(["simulate", *fill(argv, outdir, bad_files)])
    out, err = capsys.readouterr()
    assert_one_line_refusal(rc, out, err, fragments)
    assert not refused.exists()


def _console_script() -> list[str]:
    script = Path(sys.executable).with_name("jaxquad")
    return [str(script)] if script.exists() else [sys.executable, "-m", "jaxquad.cli"]


@pytest.mark.multiprocess
@pytest.mark.parametrize(
    ("argv", "fragments"),
    [
        (["--params", "{params_missing_mass}", *SCEN, *SHORT, "--out", OUT], ["'mass'"]),
        (["--controls", "{controls_time}", *SHORT, "--out", OUT], ["c_time.csv", "line 3"]),
    ],
    ids=["params", "controls"],
)
def test_installed_command_prints_no_traceback(outdir, bad_files, argv, fragments):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.run(
        [*_console_script(), "simulate", *fill(argv, outdir, bad_files)],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert_one_line_refusal(proc.returncode, proc.stdout, proc.stderr, fragments)


# --------------------------------------------------------------------------- help


def test_simulate_help_documents_every_option(capsys):
    with pytest.raises(SystemExit) as info:
        main(["simulate", "--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    for option in (
        "--preset",
        "--params",
        "--scenario",
        "--controls",
        "--duration",
        "--dt",
        "--integrator",
        "--x64",
        "--init",
        "--out",
        "--plot",
    ):
        assert option in text, option


def test_wind_options_tilt_a_held_vehicle_and_the_seed_fixes_the_turbulence(tmp_path):
    """--wind: the se3 hover settles tilted into the wind (thrust toward -x for wind along +x);
    --turbulence with one seed gives one field, another seed another; a vehicle without drag
    is told the wind does not act on it."""
    base = ["simulate", "--preset", "crazyflie", "--controller", "se3", "--duration", "3",
            "--dt", "0.002"]  # fmt: skip
    paths = {}
    for name, extra in {
        "wind": ["--wind", "2,0,0"],
        "seed1": ["--wind", "2,0,0", "--turbulence", "moderate", "--seed", "1"],
        "seed1b": ["--wind", "2,0,0", "--turbulence", "moderate", "--seed", "1"],
        "seed2": ["--wind", "2,0,0", "--turbulence", "moderate", "--seed", "2"],
    }.items():
        paths[name] = tmp_path / f"{name}.csv"
        rc, _, err = run([*base, *extra, "--out", paths[name]])
        assert rc == 0, err
    read = {k: np.genfromtxt(v, delimiter=",", names=True) for k, v in paths.items()}
    assert read["wind"]["pitch"][-1] < -np.radians(1.0)  # thrust leans into the wind, to -x
    assert abs(read["wind"]["vx"][-1]) < 1e-2  # held
    np.testing.assert_array_equal(read["seed1"]["x"], read["seed1b"]["x"])
    assert np.max(np.abs(read["seed1"]["x"] - read["seed2"]["x"])) > 1e-3
    still = ["simulate", "--preset", "seed004", "--scenario", "seed004", "--duration", "0.1",
             "--dt", "0.01", "--wind", "3,0,0", "--out", tmp_path / "s.csv"]  # fmt: skip
    rc, _, err = run(still)
    assert rc == 0 and "does not act" in err
