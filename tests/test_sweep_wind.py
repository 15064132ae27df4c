"""Studies with a [wind] table: the draws, the flights in each vehicle's own air, the drivers,
and the keys checked at the boundary."""

import numpy as np
import pytest
from helpers import run, small_study

from jaxquad import sweep
from jaxquad.sweep.sampling import sample_vehicles


def _study(tmp_path, n=48, direction="random", turbulence="none", gust=()):
    """The small study without parameter spread or disturbed start, in a wind of 3 +- 1 m/s
    (its file, written with a [wind] table, is read back through load_study)."""
    return small_study(
        tmp_path,
        n=n,
        seed=3,
        duration=1.5,
        spread={},
        tilt=0.0,
        yaw=0.0,
        rate=0.0,
        velocity=0.0,
        trace_rate=0.0,
        wind_mean=[3.0, 0.0, 0.0],
        wind_speed_spread=1.0,
        wind_direction=direction,
        turbulence=turbulence,
        gust=list(gust),
    )


def test_wind_draws_and_round_trip(tmp_path):
    study = sweep.load_study(_study(tmp_path, n=4000, gust=(0.5, 0.2, 0.0, 1.0, 0.0)))
    assert study.has_wind and study.gust == (0.5, 0.2, 0.0, 1.0, 0.0)
    again = tmp_path / "again.toml"
    again.write_text(sweep.study_to_toml(study))
    assert sweep.load_study(again) == study
    s = sample_vehicles(study)
    np.testing.assert_allclose(s["wind_speed"].mean(), 3.0, atol=0.05)
    np.testing.assert_allclose(s["wind_speed"].std(), 1.0, rtol=0.05)
    np.testing.assert_allclose(np.hypot(s["wind_mean"][:, 0], s["wind_mean"][:, 1]),
                               s["wind_speed"], rtol=1e-12)  # fmt: skip
    counts, _ = np.histogram(s["wind_direction"], bins=8, range=(-180, 180))
    assert counts.min() > 0.8 * 4000 / 8  # uniform headings
    # A [wind] table draws from its own stream: every other draw is as without it.
    calm = sample_vehicles(study.replace(wind_mean=[0.0, 0.0, 0.0], wind_speed_spread=0.0,
                                         wind_direction="fixed", gust=[]))  # fmt: skip
    assert "wind_speed" not in calm
    for key in calm:
        np.testing.assert_array_equal(calm[key], s[key], err_msg=key)
    # A calm study writes no [wind] table (its file and fingerprint are those of before).
    assert "[wind]" not in sweep.study_to_toml(sweep.default_study())


def test_vehicles_fly_in_their_own_wind_and_the_speed_drives_the_error(tmp_path):
    """SE(3) without an integrator holds each vehicle off its point by a distance that grows
    with the wind speed: the driver of the final error is the wind speed; with turbulence
    each vehicle's field is its own and the results do not depend on the split."""
    study = sweep.load_study(_study(tmp_path, direction="fixed"))
    out = sweep.simulate_vehicles(study)
    assert not out["diverged"].any()
    rho = sweep.spearman(out["wind_speed"], out["final_error"])
    assert rho > 0.95
    summary = sweep.summarize(study, out)
    assert summary["drivers"]["final_error"]["driver"] == "wind_speed"
    turbulent = sweep.load_study(_study(tmp_path, n=40, turbulence="light"))
    whole = sweep.simulate_vehicles(turbulent)
    parts = [sweep.simulate_vehicles(turbulent, a, b) for a, b in ((0, 13), (13, 40))]
    for key in ("final_error", "peak_tilt", "wind_speed"):
        np.testing.assert_array_equal(np.concatenate([p[key] for p in parts]), whole[key])
    assert len(set(np.round(whole["final_error"], 6))) > 30  # one field per vehicle


@pytest.mark.parametrize(
    "line, needle",
    [
        ("speed = 3.0", "'wind.speed': unknown key"),
        ("mean = [1.0, 2.0]", "'wind.mean': expected a list of 3 numbers"),
        ('mean = [1.0, "x", 0.0]', "'wind.mean': expected numbers"),
        ('turbulence = "strong"', "'wind.turbulence': expected one of none, light"),
        ("gust = [1.0, -0.5, 0.0, 1.0, 0.0]", "'wind.gust': the duration"),
        ("speed_spread = -1.0", "'wind.speed_spread': must be at least 0"),
        ('direction = "north"', "'wind.direction': expected one of fixed, random"),
    ],
)
def test_bad_wind_tables_are_one_line(tmp_path, line, needle):
    path = tmp_path / "bad.toml"
    path.write_text(f"n = 8\n\n[wind]\n{line}\n")
    rc, _, err = run(["sweep", "--config", path, "--out", tmp_path / "out", "--quiet"])
    assert rc == 2 and needle in err and err.count("\n") == 1, err


def test_a_study_vehicle_keeps_its_ground_effect(tmp_path):
    """ground_effect in a study's [vehicle] table switches the term on for every vehicle and
    survives the study's TOML round trip."""
    path = tmp_path / "ground.toml"
    path.write_text('n = 4\n\n[vehicle]\npreset = "crazyflie"\nrotor_radius = 0.023\n'
                    "ground_effect = true\n")  # fmt: skip
    study = sweep.load_study(path)
    assert sweep.nominal_vehicle(study).terms.ground_effect
    again = tmp_path / "again.toml"
    again.write_text(sweep.study_to_toml(study))
    assert sweep.nominal_vehicle(sweep.load_study(again)).terms.ground_effect
