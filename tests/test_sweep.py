"""Monte-Carlo sweeps: studies, draws, flight statistics, chunking, resume, devices, processes."""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import small_study
from hypothesis import given, settings
from hypothesis import strategies as st

import jaxquad as jq
from jaxquad import _np_quat, sweep
from jaxquad.sweep import engine, recorder
from jaxquad.sweep import run as run_module

# --------------------------------------------------------------------------- studies


def test_default_study_round_trips_through_toml(tmp_path):
    study = sweep.default_study()
    assert study.n == 10_000 and study.vehicle == {"preset": "crazyflie"}
    path = tmp_path / "s.toml"
    path.write_text(sweep.study_to_toml(study))
    again = sweep.load_study(path)
    assert again == study
    # A vehicle from a parameter file is written out in full: the study file stands alone.
    params = tmp_path / "quad.toml"
    jq.write_params_toml(jq.preset("hexacopter"), params)
    study = study.replace(vehicle={"params": str(params), "motor_tau": 0.05})
    path.write_text(sweep.study_to_toml(study))
    params.unlink()
    again = sweep.load_study(path)
    nominal = sweep.nominal_vehicle(again)
    assert nominal.num_rotors == 6
    np.testing.assert_allclose(float(nominal.motor_tau), 0.05)


@pytest.mark.parametrize(
    "text, key",
    [
        ("n = 0", "'n'"),
        ("n = 1.5", "'n'"),
        ("dt = 0.003", "'duration'"),
        ("integrator = 'rk5'", "'integrator'"),
        ("colour = 1", "'colour'"),
        ("[spread]\nmass = 0.4", "'spread.mass'"),
        ("[spread]\nwingspan = 0.1", "'spread.wingspan'"),
        ("[initial]\ntilt = -1", "'initial.tilt'"),
        ("[criteria]\nhold = 9", "'criteria.hold'"),
        ("[output]\ntrace_rate = 300", "'output.trace_rate'"),
        ("[controller]\nname = 'pid'", "'controller.name'"),
        ("[vehicle]\npreset = 'blimp'", "'vehicle.preset'"),
        ("[vehicle]\npreset = 'seed004'\nmass = -1", "'mass'"),
        ("[reference]\ntrajectory = 'spiral'", "'reference.trajectory'"),
        ("[reference]\ntrajectory = 'circle'\n[controller]\nname = 'pd'", "'controller.name'"),
    ],
)
def test_bad_study_files_name_the_file_and_key(tmp_path, text, key):
    path = tmp_path / "bad.toml"
    path.write_text(text + "\n")
    with pytest.raises(jq.UserError) as err:
        sweep.load_study(path)
    message = str(err.value)
    assert str(path) in message and key in message and "\n" not in message


def test_invalid_toml_is_a_user_error(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("n = = 3\n")
    with pytest.raises(jq.UserError, match="invalid TOML"):
        sweep.load_study(path)


# --------------------------------------------------------------------------- draws


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31),
    start=st.integers(0, 2500),
    length=st.integers(1, 2000),
)
def test_a_vehicles_draws_depend_only_on_the_seed_and_its_index(seed, start, length):
    study = sweep.default_study().replace(n=5000, seed=seed)
    whole = sweep.sample_vehicles(study, 0, 5000)
    part = sweep.sample_vehicles(study, start, start + length)
    for key, value in part.items():
        np.testing.assert_array_equal(value, whole[key][start : start + length])


def test_draws_have_the_study_spread_and_a_valid_start():
    study = sweep.default_study().replace(n=40_000, seed=3)
    s = sweep.sample_vehicles(study)
    nominal = jq.multirotor.params.PRESETS["crazyflie"][0]  # the float64 values
    for key, spread in (("mass", 0.1), ("k_thrust", 0.05), ("motor_tau", 0.2)):
        f = s[key] / nominal[key]
        assert abs(f.mean() - 1.0) < 4 * spread / math.sqrt(study.n)
        # Clipped at 3 sigma: the standard deviation is 0.9866 of the spread.
        assert abs(f.std() / (0.98657 * spread) - 1.0) < 0.02
        assert np.all(np.abs(f - 1.0) <= 3 * spread + 1e-9)
    assert np.all(np.linalg.eigvalsh(s["inertia"]) > 0)
    # Each principal moment varies on its own.
    assert abs(np.corrcoef(s["Ixx"], s["Iyy"])[0, 1]) < 0.03
    # The quaternion's tilt is the drawn tilt, uniform in [0, 30] deg; yaw within +-180.
    z_b = 1.0 - 2.0 * (s["quat"][:, 0] ** 2 + s["quat"][:, 1] ** 2)
    np.testing.assert_allclose(np.degrees(np.arccos(np.clip(z_b, -1, 1))), s["tilt0"], atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(s["quat"], axis=1), 1.0, atol=1e-12)
    assert s["tilt0"].max() <= 30.0 and abs(s["tilt0"].mean() - 15.0) < 0.3
    # q = q_yaw(yaw0) (x) q_tilt with a horizontal tilt axis: undoing the yaw leaves qz = 0.
    half = np.radians(s["yaw0"]) / 2
    undo = np.stack([0 * half, 0 * half, -np.sin(half), np.cos(half)], -1)
    tilt_only = _np_quat.multiply(undo, s["quat"])
    np.testing.assert_allclose(tilt_only[:, 2], 0.0, atol=1e-6)
    assert np.abs(s["yaw0"]).max() <= 30.0 and abs(s["yaw0"].std() - 30 / math.sqrt(3)) < 0.3
    np.testing.assert_array_equal(s["heading_error0"], np.abs(s["yaw0"]))
    assert abs(s["omega"].std() - 2.0) < 0.05 and abs(s["vel"].std() - 0.5) < 0.02
    uniform = sweep.sample_vehicles(study.replace(distribution="uniform", n=20_000))
    f = uniform["mass"] / nominal["mass"]
    assert np.all(np.abs(f - 1) <= 0.1) and abs(f.std() - 0.1 / math.sqrt(3)) < 0.002


# --------------------------------------------------------------------------- flight statistics


@pytest.mark.slow
@pytest.mark.parametrize("trajectory", ["hover", "circle"])
def test_flight_statistics_match_the_saved_trajectory(tmp_path, trajectory):
    """The recorder's online statistics equal those computed from every saved state of an
    independent batch_rollout of the same vehicles with the same controller."""
    study = sweep.load_study(small_study(tmp_path, n=64)).replace(trajectory=trajectory, radius=0.1)
    got = sweep.simulate_vehicles(study)
    s = sweep.sample_vehicles(study)
    nominal = sweep.nominal_vehicle(study)
    leaves = {k: jnp.asarray(s[k], jnp.float32) for k in recorder._VEHICLE_LEAVES}
    params = nominal.replace(**leaves)
    state0 = jq.hover_state(params).replace(
        vel=jnp.asarray(s["vel"], jnp.float32),
        quat=jnp.asarray(s["quat"], jnp.float32),
        omega=jnp.asarray(s["omega"], jnp.float32),
    )
    policy = recorder._controller(study, nominal).policy
    states = jq.batch_rollout(params, state0, policy, study.dt, steps=study.steps)
    t = np.arange(study.steps + 1) * study.dt
    reference = sweep.reference_trajectory(study, jnp.float32)
    ref = np.asarray(jax.vmap(reference.position)(jnp.asarray(t, jnp.float32)), np.float64)
    np.testing.assert_allclose(ref[0], 0.0, atol=1e-6)  # every reference starts at the origin
    if trajectory == "circle":
        assert np.ptp(ref[:, 0]) == pytest.approx(0.2, rel=1e-3)  # a lap of diameter 0.2 m
    pos = np.asarray(states.pos, np.float64) - ref
    q = np.asarray(states.quat, np.float64)
    cos = 1 - 2 * (q[..., 0] ** 2 + q[..., 1] ** 2)
    err = np.linalg.norm(pos, axis=-1)
    settled = err <= study.settle_position
    if trajectory == "hover":  # along a trajectory, position only (the reference banks)
        settled &= cos >= math.cos(math.radians(study.settle_tilt))
    # Settle time: the first sample from which every later one is settled.
    last_bad = np.array(
        [t[np.nonzero(~row)[0].max()] + study.dt if (~row).any() else 0.0 for row in settled]
    )
    recovered = last_bad <= study.duration - study.hold + 1e-9
    np.testing.assert_array_equal(got["recovered"], recovered)
    if trajectory == "hover":  # neither trivial nor hopeless (a 1 s lap is too short)
        assert 0 < recovered.sum() < len(recovered)
    np.testing.assert_allclose(got["settle_time"][recovered], last_bad[recovered], atol=1e-6)
    assert np.all(np.isnan(got["settle_time"][~recovered]))
    np.testing.assert_allclose(
        got["altitude_lost"], np.maximum(0, -pos[..., 2].min(1)), rtol=1e-4, atol=1e-6
    )
    peak = np.degrees(np.arccos(np.clip(cos.min(1), -1, 1)))
    np.testing.assert_allclose(got["peak_tilt"], peak, rtol=1e-4, atol=2e-3)
    np.testing.assert_allclose(got["final_error"], err[:, -1], rtol=1e-4, atol=1e-6)
    # The trace is the altitude every 1 / trace_rate seconds.
    every = study.trace_every
    z = np.asarray(states.pos, np.float64)[:, ::every, 2]
    np.testing.assert_allclose(got["altitude"], z, rtol=1e-5, atol=1e-6)
    assert not got["diverged"].any()
    # Saturation: steps whose command (held by the 500 Hz controller) is at a speed bound.
    assert np.all(got["saturation_time"] >= 0) and got["saturation_time"].max() > 0


def test_an_undisturbed_nominal_vehicle_stays_at_hover(tmp_path):
    zero = {k: 0.0 for k in sweep.SWEPT}
    study = sweep.load_study(small_study(tmp_path, n=3)).replace(
        spread=zero, tilt=0.0, rate=0.0, velocity=0.0, yaw=0.0
    )
    got = sweep.simulate_vehicles(study)
    assert got["recovered"].all() and not got["diverged"].any()
    np.testing.assert_array_equal(got["settle_time"], 0.0)
    assert np.all(got["altitude_lost"] < 1e-5) and np.all(got["peak_tilt"] < 0.05)
    np.testing.assert_array_equal(got["saturation_time"], 0.0)


def test_a_vehicle_that_cannot_lift_itself_is_not_recovered(tmp_path):
    # Rotors that top out below hover speed: a level vehicle falls with every rotor at the
    # bound, at the net acceleration g (1 - (w_max / w_hover)^2) once the rotors are at w_max.
    study = sweep.load_study(small_study(tmp_path, n=4)).replace(
        vehicle={"preset": "crazyflie", "rotor_speed_max": 1500.0},
        tilt=0.0,
        rate=0.0,
        velocity=0.0,
        spread={"mass": 0.1},
    )
    got = sweep.simulate_vehicles(study)
    assert not got["recovered"].any() and not got["diverged"].any()
    s = sweep.sample_vehicles(study)
    w_hover = np.sqrt(s["mass"] * 9.81 / (4 * 2.3e-8))
    fall = 0.5 * 9.81 * (1 - (1500 / w_hover) ** 2) * study.duration**2
    np.testing.assert_allclose(got["altitude_lost"], fall, rtol=0.1)
    np.testing.assert_allclose(got["saturation_time"], study.duration)
    np.testing.assert_array_less(got["peak_tilt"], 0.01)


def test_results_do_not_depend_on_the_split(tmp_path):
    study = sweep.load_study(small_study(tmp_path, n=1500))
    whole = sweep.simulate_vehicles(study)
    parts = [sweep.simulate_vehicles(study, a, b) for a, b in ((0, 11), (11, 1100), (1100, 1500))]
    for key, value in whole.items():
        np.testing.assert_array_equal(np.concatenate([p[key] for p in parts]), value)


# --------------------------------------------------------------------------- the sweep


def test_run_sweep_writes_its_outputs_and_chunking_changes_nothing(tmp_path):
    study = sweep.load_study(small_study(tmp_path, n=1300))
    a = sweep.run_sweep(study, tmp_path / "a", chunk=1300, progress=False)
    b = sweep.run_sweep(study, tmp_path / "b", chunk=650, progress=False, plots=False)
    assert a == b
    assert (tmp_path / "a" / "summary.json").read_bytes() == (
        tmp_path / "b" / "summary.json"
    ).read_bytes()
    assert len(list((tmp_path / "b" / "chunks").glob("chunk-*.npz"))) == 2
    for name in ("histograms.png", "altitude.png", "drivers.png"):
        assert (tmp_path / "a" / name).stat().st_size > 10_000
    assert not (tmp_path / "b" / "histograms.png").exists()
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert summary["n"] == 1300 and summary["seed"] == 7
    assert summary["study"]["vehicle"] == {"preset": "crazyflie"}
    m = summary["metrics"]["peak_tilt"]
    assert m["count"] == 1300 - summary["diverged"]["count"]
    assert m["p5"] <= m["p50"] <= m["p95"] <= m["max"]
    assert summary["drivers"]["peak_tilt"]["driver"] in engine._REPORTED
    with np.load(tmp_path / "a" / "vehicles.npz") as data:
        assert data["index"].tolist() == list(range(1300))
        assert data["t"].shape == (26,) and data["t"][-1] == pytest.approx(1.0)
        altitude = np.load(tmp_path / "a" / "altitude.npy")
        assert altitude.shape == (1300, 26) and altitude.dtype == np.float32
        np.testing.assert_array_equal(altitude, np.load(tmp_path / "b" / "altitude.npy"))
        np.testing.assert_allclose(-altitude.min(1), data["altitude_lost"], atol=0.2)
        # The summary's percentiles are those of the per-vehicle file.
        x = data["settle_time"][data["recovered"]]
        assert float(f"{np.percentile(x, 50):.6g}") == summary["metrics"]["settle_time"]["p50"]
    # A study file written by the sweep reproduces it.
    again = sweep.load_study(tmp_path / "a" / "study.toml")
    assert again == study
    # An existing sweep is not overwritten; resuming with another study is refused.
    with pytest.raises(jq.UserError, match="--resume"):
        sweep.run_sweep(study, tmp_path / "a", progress=False)
    with pytest.raises(jq.UserError, match="study differs"):
        sweep.run_sweep(study.replace(seed=8), tmp_path / "a", resume=True, progress=False)
    with pytest.raises(jq.UserError, match="--chunk 999"):
        sweep.run_sweep(study, tmp_path / "b", chunk=999, resume=True, progress=False)
    # Resuming a finished sweep only rewrites its summary.
    assert sweep.run_sweep(study, tmp_path / "b", resume=True, progress=False, plots=False) == b


def test_spearman_matches_pearson_of_ranks_with_ties():
    x = np.array([1.0, 2.0, 2.0, 3.0, 10.0])
    y = np.array([5.0, 6.0, 7.0, 7.0, 9.0])
    rx = np.array([1, 2.5, 2.5, 4, 5])
    ry = np.array([1, 2, 3.5, 3.5, 5])
    assert sweep.spearman(x, y) == pytest.approx(np.corrcoef(rx, ry)[0, 1], rel=1e-12)
    assert math.isnan(sweep.spearman(x, np.ones(5)))


def test_a_sweep_killed_while_merging_is_finished_by_a_resume(tmp_path, monkeypatch):
    """A kill between the last chunk and the end of the merge (here: while the summary is
    computed) loses nothing: `resume` merges again and gives the uninterrupted outputs."""
    study = sweep.load_study(small_study(tmp_path, n=40))
    want = tmp_path / "want"
    sweep.run_sweep(study, want, chunk=16, progress=False, plots=False)

    def killed(*args, **kwargs):
        raise KeyboardInterrupt

    got = tmp_path / "got"
    with monkeypatch.context() as m:
        m.setattr(run_module, "summarize", killed)
        with pytest.raises(KeyboardInterrupt):
            sweep.run_sweep(study, got, chunk=16, progress=False, plots=False)
    assert len(list((got / "chunks").iterdir())) == 3 and not (got / "summary.json").exists()
    sweep.run_sweep(study, got, chunk=16, progress=False, plots=False, resume=True)
    assert (got / "summary.json").read_bytes() == (want / "summary.json").read_bytes()
    a, b = np.load(got / "vehicles.npz"), np.load(want / "vehicles.npz")
    assert sorted(a.files) == sorted(b.files)
    for key in a.files:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    np.testing.assert_array_equal(np.load(got / "altitude.npy"), np.load(want / "altitude.npy"))
    assert not any(p.name.startswith(".") for p in got.iterdir())  # no partial file left
