"""Cross-check against RotorPy 3.0.0's Crazyflie.

`rotorpy_reference.crazyflie_reference` flies RotorPy's own Crazyflie model open loop for 2 s
under rotor speed commands held for 10 ms each, integrated with DOP853 at rtol = atol = 1e-12,
and returns the vehicle in jaxquad's parameter-file vocabulary. jaxquad flies the same vehicle
from the same initial state under the same per-step commands with fixed-step RK4 at
dt = 1 ms; the trajectories must agree far below anything a modelling difference would give.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("rotorpy")

import rotorpy_reference as ref_mod  # noqa: E402  (needs rotorpy)
from rotorpy.vehicles.crazyflie_params import quad_params as ROTORPY_CRAZYFLIE  # noqa: E402

import jaxquad  # noqa: E402

DT = 1e-3

# Max abs difference allowed over the whole 2 s flight. RK4 at 1 ms reaches about 1e-10 m.
# About five times the largest difference seen over the three variants, so a regression shows.
TOLERANCES = {
    "pos": 1e-9,  # m
    "vel": 1.5e-9,  # m/s
    "quat": 1e-10,
    "omega": 1e-9,  # rad/s
    "rotor_speed": 3e-8,  # rad/s (of about 1800)
}


@pytest.fixture(autouse=True)
def _x64():
    with jax.enable_x64(True):
        yield


@functools.cache
def _reference(variant: str) -> dict:
    return ref_mod.crazyflie_reference(variant)


def _initial_state(ref: dict) -> jaxquad.State:
    return jaxquad.State(
        pos=jnp.asarray(ref["pos"][0]),
        vel=jnp.asarray(ref["vel"][0]),
        quat=jnp.asarray(ref["quat"][0]),
        omega=jnp.asarray(ref["omega"][0]),
        rotor_speed=jnp.asarray(ref["rotor_speed"][0]),
    )


def _fly(params: jaxquad.Params, ref: dict) -> jaxquad.State:
    return jaxquad.rollout(
        params,
        _initial_state(ref),
        jnp.asarray(ref["commands"]),
        DT,
        method="rk4",
        save="all",
    )


def _max_errors(states: jaxquad.State, ref: dict) -> dict[str, float]:
    errors = {}
    for name in TOLERANCES:
        got = np.asarray(getattr(states, name))
        assert got.dtype == np.float64, name
        assert got.shape == ref[name].shape, name
        errors[name] = float(np.max(np.abs(got - ref[name])))
    return errors


def _assert_agrees(states: jaxquad.State, ref: dict) -> None:
    errors = _max_errors(states, ref)
    failed = {k: v for k, v in errors.items() if not v <= TOLERANCES[k]}
    assert not failed, f"max abs differences {errors} exceed {TOLERANCES}"


@pytest.mark.parametrize("variant", ref_mod.VARIANTS)
def test_matches_rotorpy(variant):
    ref = _reference(variant)
    params = jaxquad.params_from_dict(ref["params"], dtype=jnp.float64)
    states = _fly(params, ref)
    assert np.all(np.asarray(jaxquad.is_finite(states)))
    np.testing.assert_allclose(np.asarray(states.pos[0]), 0.0)
    _assert_agrees(states, ref)


def test_reference_flight_is_exciting():
    """The flight moves and tilts the vehicle, and the variants differ far beyond tolerance."""
    refs = {v: _reference(v) for v in ref_mod.VARIANTS}
    rigid = refs["rigid"]
    assert np.max(np.abs(rigid["pos"])) > 0.1  # m
    assert np.max(np.abs(rigid["omega"])) > 0.1  # rad/s
    assert np.max(np.abs(rigid["quat"][:, :3])) > 0.01  # a few degrees of tilt
    for a, b in [("rigid", "motor_lag"), ("motor_lag", "motor_lag_rotor_drag")]:
        gap = np.max(np.abs(refs[a]["pos"] - refs[b]["pos"]))
        assert gap > 1e3 * TOLERANCES["pos"], (a, b, gap)


def test_wrong_model_is_detected():
    """Dropping the rotor drag from the vehicle breaks the agreement."""
    ref = _reference("motor_lag_rotor_drag")
    params = jaxquad.params_from_dict(ref["params"], dtype=jnp.float64)
    states = _fly(params.replace(rotor_drag=jnp.zeros(3)), ref)
    assert _max_errors(states, ref)["pos"] > 1e3 * TOLERANCES["pos"]


def test_crazyflie_preset_equals_rotorpy():
    """The `crazyflie` preset is RotorPy's Crazyflie with motor lag and rotor drag."""
    # Terms of RotorPy's model that jaxquad has no field for are zero for the Crazyflie.
    for key in ("c_Dx", "c_Dy", "c_Dz", "k_h", "k_flap", "motor_noise_std"):
        assert ROTORPY_CRAZYFLIE[key] == 0.0, key
    assert ROTORPY_CRAZYFLIE["num_rotors"] == 4

    expected = ref_mod.crazyflie_params("motor_lag_rotor_drag")
    params = jaxquad.preset("crazyflie", dtype=jnp.float64)
    got = jaxquad.params_to_dict(params)
    assert set(got) == set(expected)
    for key, value in expected.items():
        # RotorPy writes the arm as 0.043 * 0.70710678118 (sqrt(1/2) to 11 digits).
        np.testing.assert_allclose(got[key], value, rtol=1e-10, atol=0.0, err_msg=key)
    assert got["motor_tau"] == 0.072
    assert params.terms.motor_lag and params.terms.rotor_drag and params.terms.saturation
    assert not params.terms.drag and not params.terms.gyroscopic


def test_crazyflie_preset_flies_like_rotorpy():
    ref = _reference("motor_lag_rotor_drag")
    _assert_agrees(_fly(jaxquad.preset("crazyflie", dtype=jnp.float64), ref), ref)
