"""Studies with a [sensors] table: the controller flies on measurements, each vehicle on its
own noise; the table's keys are checked at the boundary."""

import numpy as np
import pytest
from helpers import run, small_study

from jaxquad import sweep
from jaxquad.sweep.sampling import sample_vehicles


def _study(tmp_path, n=24, **sensors):
    """The small study without parameter spread or disturbed start: every vehicle alike but
    for the noise it flies on."""
    return small_study(
        tmp_path,
        n=n,
        seed=5,
        duration=1.5,
        spread={},
        tilt=0.0,
        yaw=0.0,
        rate=0.0,
        velocity=0.0,
        trace_rate=0.0,
        sensors=sensors,
    )


def test_a_sensors_table_round_trips_and_draws_apart(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text("n = 8\n\n[sensors]\nposition = 0.01\n")
    study = sweep.load_study(path)
    assert study.sensors == sweep.SENSOR_KEYS | {"position": 0.01}
    again = tmp_path / "again.toml"
    again.write_text(sweep.study_to_toml(study))
    assert sweep.load_study(again) == study
    empty = tmp_path / "empty.toml"
    empty.write_text("n = 8\n\n[sensors]\n")
    assert sweep.load_study(empty).sensors == sweep.SENSOR_KEYS  # the defaults
    assert "[sensors]" not in sweep.study_to_toml(sweep.default_study())
    s = sample_vehicles(study)
    plain = sample_vehicles(study.replace(sensors={}))
    assert "sensor_key" not in plain and len(np.unique(s["sensor_key"], axis=0)) == 8
    for key in plain:  # the keys change no other draw
        np.testing.assert_array_equal(plain[key], s[key], err_msg=key)
    # A vehicle's key is its own, whatever the range it is drawn in.
    np.testing.assert_array_equal(sample_vehicles(study, 3, 8)["sensor_key"], s["sensor_key"][3:])


def test_vehicles_fly_on_their_own_noise_and_it_costs_accuracy(tmp_path):
    """Alike vehicles, started at hover: on the true state each holds the point exactly; on
    position fixes with 1 cm of noise each ends off it by a distance of its own (centimetres),
    the same whatever the split of the study."""
    exact = sweep.simulate_vehicles(sweep.load_study(_study(tmp_path)))
    assert np.max(exact["final_error"]) < 1e-4
    study = sweep.load_study(_study(tmp_path, position=0.01, velocity=0.02))
    noisy = sweep.simulate_vehicles(study)
    assert not noisy["diverged"].any() and noisy["recovered"].all()
    assert 1e-3 < np.median(noisy["final_error"]) < 0.05
    assert len(set(np.round(noisy["final_error"], 7))) == len(noisy["final_error"])
    parts = [sweep.simulate_vehicles(study, a, b) for a, b in ((0, 9), (9, 24))]
    for key in ("final_error", "peak_tilt"):
        np.testing.assert_array_equal(np.concatenate([p[key] for p in parts]), noisy[key])


@pytest.mark.parametrize(
    "line, needle",
    [
        ("gyro = 0.1", "'sensors.gyro': unknown key"),
        ("position = -0.01", "'sensors.position': must be at least 0"),
        ('velocity = "high"', "'sensors.velocity': expected a number"),
    ],
)
def test_bad_sensors_tables_are_one_line(tmp_path, line, needle):
    path = tmp_path / "bad.toml"
    path.write_text(f"n = 8\n\n[sensors]\n{line}\n")
    rc, _, err = run(["sweep", "--config", path, "--out", tmp_path / "out", "--quiet"])
    assert rc == 2 and needle in err and err.count("\n") == 1, err
