"""Parameter files, presets, and the controls / initial-state readers of jaxquad.

Every bad input of the documented file formats must be refused with a `UserError` whose one-line
message names the file and the key (parameter files, init files) or the line (CSV files).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from decimal import Decimal
from pathlib import Path
from typing import Any

import chex
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings

import jaxquad
from jaxquad.errors import UserError
from jaxquad.io import controls_to_steps, read_controls, read_csv_table, read_init
from jaxquad.multirotor.params import (
    Terms,
    load_params,
    params_from_dict,
    params_to_dict,
    validate_dict,
    write_params_toml,
)

REQUIRED = ("mass", "inertia", "rotor_positions", "rotor_directions", "k_thrust", "k_torque")
ALL_KEYS = REQUIRED + (
    "drag",
    "rotor_drag",
    "motor_tau",
    "rotor_inertia",
    "rotor_speed_min",
    "rotor_speed_max",
    "gravity",
)
PRESET_NAMES = ("seed004", "luukkonen", "crazyflie", "hexacopter", "octocopter")
L_ARM = 0.225

VALID: dict[str, Any] = {
    "mass": 0.45,
    "inertia": [4.85e-3, 4.85e-3, 8.80e-3],
    "rotor_positions": [
        [L_ARM, 0.0, 0.0],
        [0.0, -L_ARM, 0.0],
        [-L_ARM, 0.0, 0.0],
        [0.0, L_ARM, 0.0],
    ],
    "rotor_directions": [1, -1, 1, -1],
    "k_thrust": 2.98e-6,
    "k_torque": 1.14e-7,
}

FUZZ = settings(
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


# --------------------------------------------------------------------------- helpers


def toml_value(value: Any) -> str:
    """A TOML rendering of a Python value (enough for parameter files, good or bad)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(value)


def write_file(path: Path, values: dict[str, Any]) -> Path:
    if path.suffix == ".toml":
        path.write_text("".join(f"{k} = {toml_value(v)}\n" for k, v in values.items()))
    else:
        path.write_text(json.dumps(values, indent=1))
    return path


def changed(**changes: Any) -> dict[str, Any]:
    values = copy.deepcopy(VALID)
    for key, value in changes.items():
        if value is DELETE:
            del values[key]
        else:
            values[key] = value
    return values


DELETE = object()


def refusal(fn: Any, *args: Any, **kwargs: Any) -> str:
    """The message of the UserError that fn raises; it must be a single line."""
    with pytest.raises(UserError) as info:
        fn(*args, **kwargs)
    message = str(info.value)
    assert "\n" not in message, message
    assert message.strip(), "empty message"
    return message


def assert_params_equal(a: jaxquad.Params, b: jaxquad.Params) -> None:
    assert a.terms == b.terms
    chex.assert_trees_all_equal(a, b)  # same structure (terms included), dtypes and values
    assert a.num_rotors == b.num_rotors
    for key in ALL_KEYS:
        np.testing.assert_array_equal(np.asarray(getattr(a, key)), np.asarray(getattr(b, key)))


# --------------------------------------------------------------------------- bad parameter files

# (changes to the valid file, key the message must name)
BAD_PARAMS: list[tuple[str, dict[str, Any], str]] = [
    ("unknown key", {"masss": 0.45}, "masss"),
    ("unknown key beside valid ones", {"Drag": [0.1, 0.1, 0.1]}, "Drag"),
    ("zero mass", {"mass": 0.0}, "mass"),
    ("negative mass", {"mass": -0.45}, "mass"),
    ("mass as a list", {"mass": [0.45]}, "mass"),
    ("zero k_thrust", {"k_thrust": 0.0}, "k_thrust"),
    ("negative k_torque", {"k_torque": -1e-7}, "k_torque"),
    (
        "non-symmetric inertia",
        {"inertia": [[1e-3, 1e-4, 0], [0, 1e-3, 0], [0, 0, 2e-3]]},
        "inertia",
    ),
    (
        "indefinite inertia",
        {"inertia": [[1e-3, 2e-3, 0], [2e-3, 1e-3, 0], [0, 0, 2e-3]]},
        "inertia",
    ),
    ("negative diagonal inertia", {"inertia": [1e-3, -1e-3, 2e-3]}, "inertia"),
    ("zero inertia", {"inertia": [0.0, 0.0, 0.0]}, "inertia"),
    ("inertia 2x2", {"inertia": [[1e-3, 0], [0, 1e-3]]}, "inertia"),
    ("inertia of two numbers", {"inertia": [1e-3, 1e-3]}, "inertia"),
    ("inertia of four numbers", {"inertia": [1e-3, 1e-3, 1e-3, 1e-3]}, "inertia"),
    ("inertia 3x4", {"inertia": [[1e-3, 0, 0, 0], [0, 1e-3, 0, 0], [0, 0, 1e-3, 0]]}, "inertia"),
    ("inertia ragged", {"inertia": [[1e-3, 0, 0], [0, 1e-3], [0, 0, 1e-3]]}, "inertia"),
    ("inertia scalar", {"inertia": 1e-3}, "inertia"),
    ("fewer directions", {"rotor_directions": [1, -1, 1]}, "rotor_directions"),
    ("more directions", {"rotor_directions": [1, -1, 1, -1, 1]}, "rotor_directions"),
    ("more positions", {"rotor_positions": VALID["rotor_positions"] + [[0, 0, 0]]}, "rotor_"),
    ("positions of two numbers", {"rotor_positions": [[1, 0]] * 4}, "rotor_positions"),
    ("positions flat", {"rotor_positions": [0.2, 0.0, 0.0]}, "rotor_positions"),
    ("no rotors", {"rotor_positions": [], "rotor_directions": []}, "rotor_positions"),
    ("direction 2", {"rotor_directions": [1, -1, 2, -1]}, "rotor_directions"),
    ("direction 0", {"rotor_directions": [1, -1, 0, -1]}, "rotor_directions"),
    ("direction 0.5", {"rotor_directions": [1, -1, 0.5, -1]}, "rotor_directions"),
    ("directions nested", {"rotor_directions": [[1, -1, 1, -1]]}, "rotor_directions"),
    ("negative drag", {"drag": [0.1, -0.1, 0.1]}, "drag"),
    ("negative rotor_drag", {"rotor_drag": [-1e-6, 1e-6, 1e-6]}, "rotor_drag"),
    ("drag of two numbers", {"drag": [0.1, 0.1]}, "drag"),
    ("drag of four numbers", {"drag": [0.1, 0.1, 0.1, 0.1]}, "drag"),
    ("drag scalar", {"drag": 0.1}, "drag"),
    ("rotor_drag of one number", {"rotor_drag": [1e-6]}, "rotor_drag"),
    ("negative motor_tau", {"motor_tau": -0.01}, "motor_tau"),
    ("negative rotor_inertia", {"rotor_inertia": -1e-5}, "rotor_inertia"),
    ("negative rotor_speed_min", {"rotor_speed_min": -1.0}, "rotor_speed_min"),
    (
        "rotor_speed_max = min",
        {"rotor_speed_min": 100.0, "rotor_speed_max": 100.0},
        "rotor_speed_max",
    ),
    (
        "rotor_speed_max < min",
        {"rotor_speed_min": 200.0, "rotor_speed_max": 100.0},
        "rotor_speed_max",
    ),
    ("zero rotor_speed_max", {"rotor_speed_max": 0.0}, "rotor_speed_max"),
    ("negative gravity", {"gravity": -9.81}, "gravity"),
    ("mass as a string", {"mass": "0.45"}, "mass"),
    ("k_thrust a bool", {"k_thrust": True}, "k_thrust"),
    ("string in inertia", {"inertia": [4.85e-3, "4.85e-3", 8.8e-3]}, "inertia"),
    ("bool in directions", {"rotor_directions": [True, -1, True, -1]}, "rotor_directions"),
    ("strings in drag", {"drag": ["a", "b", "c"]}, "drag"),
    ("table for gravity", {"gravity": {"value": 9.81}}, "gravity"),
    ("empty list for k_torque", {"k_torque": []}, "k_torque"),
    ("nan mass", {"mass": math.nan}, "mass"),
    ("infinite k_thrust", {"k_thrust": math.inf}, "k_thrust"),
    (
        "nan in positions",
        {"rotor_positions": [[math.nan, 0, 0]] + VALID["rotor_positions"][1:]},
        "rotor_positions",
    ),
] + [(f"missing {key}", {key: DELETE}, key) for key in REQUIRED]

JSON_ONLY_BAD: list[tuple[str, dict[str, Any], str]] = [
    ("null mass", {"mass": None}, "mass"),
    ("null in inertia", {"inertia": [4.85e-3, None, 8.8e-3]}, "inertia"),
    ("huge integer", {"mass": 10**400}, "mass"),
]


@pytest.mark.parametrize("suffix", [".toml", ".json"])
@pytest.mark.parametrize(("case", "changes", "key"), BAD_PARAMS, ids=[c[0] for c in BAD_PARAMS])
def test_bad_parameter_file_names_file_and_key(tmp_path, suffix, case, changes, key):
    path = write_file(tmp_path / f"vehicle{suffix}", changed(**changes))
    message = refusal(load_params, path)
    assert str(path) in message
    assert f"'{key}" in message, message


@pytest.mark.parametrize(
    ("case", "changes", "key"), JSON_ONLY_BAD, ids=[c[0] for c in JSON_ONLY_BAD]
)
def test_bad_json_only_values(tmp_path, case, changes, key):
    path = write_file(tmp_path / "vehicle.json", changed(**changes))
    message = refusal(load_params, path)
    assert str(path) in message and f"'{key}'" in message, message


@pytest.mark.parametrize(("case", "changes", "key"), BAD_PARAMS, ids=[c[0] for c in BAD_PARAMS])
def test_bad_values_refused_by_validate_dict_and_make_params(case, changes, key):
    values = changed(**changes)
    assert f"'{key}" in refusal(validate_dict, values, "somewhere.toml")
    assert f"'{key}" in refusal(params_from_dict, values)
    assert f"'{key}" in refusal(jaxquad.make_params, **values)


def test_mismatched_rotor_lists_name_both_keys(tmp_path):
    path = write_file(tmp_path / "v.toml", changed(rotor_directions=[1, -1]))
    message = refusal(load_params, path)
    assert "rotor_directions" in message and "rotor_positions" in message


def test_toml_syntax_error_names_file_and_line(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text("mass = 0.45\nk_thrust = 2.98e-6\ninertia = [1, 2, 3\nk_torque = 1e-7\n")
    message = refusal(load_params, path)
    assert str(path) in message and "TOML" in message
    assert "line 3" in message or "line 4" in message, message

    path.write_text("mass = 0.45\nmass = 0.5\n")
    message = refusal(load_params, path)
    assert str(path) in message and "line 2" in message, message


def test_json_syntax_error_names_file_and_line(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text('{\n "mass": 0.45,\n "k_thrust": 2.98e-6,\n "inertia": [1, 2, 3,]\n}\n')
    message = refusal(load_params, path)
    assert str(path) in message and "JSON" in message and "line 4" in message, message

    path.write_text("")
    assert "line 1" in refusal(load_params, path)


def test_json_duplicate_key_refused(tmp_path):
    path = tmp_path / "dup.json"
    values = json.dumps(VALID, indent=1)
    path.write_text(values[:-2] + ',\n "mass": 0.5\n}')
    message = refusal(load_params, path)
    assert str(path) in message and "'mass'" in message, message


def test_json_top_level_not_an_object(tmp_path):
    path = tmp_path / "list.json"
    path.write_text("[1, 2, 3]")
    assert str(path) in refusal(load_params, path)


def test_missing_file_wrong_suffix_and_undecodable(tmp_path):
    missing = tmp_path / "nope.toml"
    message = refusal(load_params, missing)
    assert str(missing) in message and "no such" in message

    wrong = tmp_path / "vehicle.yaml"
    wrong.write_text("mass: 0.45\n")
    message = refusal(load_params, wrong)
    assert str(wrong) in message and ".toml" in message and ".json" in message

    no_suffix = tmp_path / "vehicle"
    no_suffix.write_text(json.dumps(VALID))
    assert str(no_suffix) in refusal(load_params, no_suffix)

    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"mass = \xff\xfe\n")
    assert str(binary) in refusal(load_params, binary)

    folder = tmp_path / "folder.toml"
    folder.mkdir()
    assert str(folder) in refusal(load_params, folder)


@pytest.mark.parametrize("suffix", [".toml", ".json"])
def test_valid_file_loads_with_defaults(tmp_path, suffix):
    p = load_params(write_file(tmp_path / f"v{suffix}", VALID), dtype=jnp.float64)
    assert p.num_rotors == 4
    np.testing.assert_array_equal(p.drag, np.zeros(3))
    np.testing.assert_array_equal(p.rotor_drag, np.zeros(3))
    assert float(p.motor_tau) == 0.0 and float(p.rotor_inertia) == 0.0
    assert float(p.rotor_speed_min) == 0.0 and np.isposinf(float(p.rotor_speed_max))
    assert float(p.gravity) == 9.81
    assert p.terms == Terms()


def test_dtype_of_loaded_params(tmp_path):
    path = write_file(tmp_path / "v.toml", VALID)
    assert load_params(path, dtype=jnp.float32).mass.dtype == jnp.float32
    assert load_params(path, dtype=jnp.float64).inertia.dtype == jnp.float64
    with jax.enable_x64(False):  # float64 unavailable: float32, with jnp.asarray's warning
        with pytest.warns(UserWarning, match="float64 is not available with x64 off"):
            p = load_params(path, dtype=jnp.float64)
        assert p.mass.dtype == jnp.float32
        with pytest.warns(UserWarning, match="jax_enable_x64"):
            assert jaxquad.preset("crazyflie", dtype="float64").mass.dtype == jnp.float32


# --------------------------------------------------------------------------- round trip


@st.composite
def vehicles(draw: Any) -> dict[str, Any]:
    finite = {"allow_nan": False, "allow_infinity": False}
    rotors = draw(st.integers(1, 8))
    coord = st.floats(-2.0, 2.0, **finite)
    positive = st.floats(1e-9, 1e3, **finite)
    a = np.array(draw(st.lists(st.floats(-1.0, 1.0, **finite), min_size=9, max_size=9)))
    a = a.reshape(3, 3)
    inertia = a @ a.T + draw(st.floats(1e-4, 1.0)) * np.eye(3)
    inertia = 0.5 * (inertia + inertia.T)
    values: dict[str, Any] = {
        "mass": draw(positive),
        "inertia": inertia.tolist() if draw(st.booleans()) else np.diag(inertia).tolist(),
        "rotor_positions": draw(
            st.lists(st.lists(coord, min_size=3, max_size=3), min_size=rotors, max_size=rotors)
        ),
        "rotor_directions": draw(
            st.lists(st.sampled_from([1, -1]), min_size=rotors, max_size=rotors)
        ),
        "k_thrust": draw(positive),
        "k_torque": draw(st.just(0.0) | positive),
    }
    optional = {
        "drag": st.lists(st.just(0.0) | positive, min_size=3, max_size=3),
        "rotor_drag": st.lists(st.just(0.0) | positive, min_size=3, max_size=3),
        "motor_tau": st.just(0.0) | positive,
        "rotor_inertia": st.just(0.0) | positive,
        "gravity": st.just(0.0) | positive,
    }
    for key, strategy in optional.items():
        if draw(st.booleans()):
            values[key] = draw(strategy)
    lo = draw(st.none() | st.floats(0.0, 1e3, **finite))
    hi = draw(st.none() | st.floats(1e3 + 1.0, 1e5, **finite) | st.just(math.inf))
    if lo is not None:
        values["rotor_speed_min"] = lo
    if hi is not None:
        values["rotor_speed_max"] = hi
    return values


_SUBNORMAL = 1.1125369292536e-309  # its last bit is lost when halved


@FUZZ
@given(values=vehicles())
@example(
    values={
        "mass": 1.0,
        "inertia": [[1.25, _SUBNORMAL, 0.0], [_SUBNORMAL, 1.0, 0.0], [0.0, 0.0, 1.0]],
        "rotor_positions": [[0.0, 0.0, 0.0]],
        "rotor_directions": [1],
        "k_thrust": 1.0,
        "k_torque": 0.0,
    }
)
def test_round_trip_toml_and_json(tmp_path, values):
    p = params_from_dict(values, dtype=jnp.float64)
    toml_path = tmp_path / "rt.toml"
    write_params_toml(p, toml_path)
    assert_params_equal(load_params(toml_path, dtype=jnp.float64), p)

    json_path = tmp_path / "rt.json"
    json_path.write_text(json.dumps(params_to_dict(p)))
    assert_params_equal(load_params(json_path, dtype=jnp.float64), p)

    # The values that went in are the values that come out.
    np.testing.assert_array_equal(p.mass, values["mass"])
    np.testing.assert_array_equal(p.rotor_positions, values["rotor_positions"])
    np.testing.assert_array_equal(p.rotor_directions, values["rotor_directions"])
    expected_inertia = np.asarray(values["inertia"])
    if expected_inertia.ndim == 1:
        expected_inertia = np.diag(expected_inertia)
    np.testing.assert_array_equal(p.inertia, expected_inertia)


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_presets_round_trip(tmp_path, name):
    p = jaxquad.preset(name, dtype=jnp.float64)
    path = tmp_path / f"{name}.toml"
    write_params_toml(p, path)
    assert_params_equal(load_params(path, dtype=jnp.float64), p)


# --------------------------------------------------------------------------- fuzzing


def json_values() -> st.SearchStrategy[Any]:
    leaves = (
        st.none()
        | st.booleans()
        | st.integers(-(10**400), 10**400)
        | st.floats()
        | st.text(max_size=8)
    )
    return st.recursive(
        leaves,
        lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=5), inner),
        max_leaves=12,
    )


def check_load(path: Path) -> None:
    """load_params either succeeds or raises a one-line UserError naming the file."""
    try:
        p = load_params(path)
    except UserError as exc:
        message = str(exc)
        assert "\n" not in message and str(path) in message, message
    else:
        assert isinstance(p, jaxquad.Params)


@FUZZ
@given(
    key=st.sampled_from(ALL_KEYS + ("extra", "")),
    value=json_values(),
    delete=st.booleans(),
    suffix=st.sampled_from([".json", ".toml"]),
)
def test_mutated_values_raise_only_user_error(tmp_path, key, value, delete, suffix):
    values = copy.deepcopy(VALID)
    if delete:
        values.pop(key, None)
    else:
        values[key] = value
    path = tmp_path / f"fuzz{suffix}"
    if suffix == ".json":
        path.write_text(json.dumps(values))
    else:
        try:
            write_file(path, values)
        except TypeError:  # TOML has no null
            path.write_text(json.dumps(values))
    check_load(path)
    try:
        validate_dict(values, "x")
    except UserError:
        pass


@FUZZ
@given(
    data=st.data(),
    suffix=st.sampled_from([".json", ".toml"]),
    garbage=st.text(max_size=12) | st.binary(max_size=12).map(lambda b: b.decode("latin-1")),
)
def test_mutated_text_raises_only_user_error(tmp_path, data, suffix, garbage):
    path = write_file(tmp_path / f"text{suffix}", VALID)
    text = path.read_text()
    start = data.draw(st.integers(0, len(text)))
    stop = data.draw(st.integers(start, min(len(text), start + 20)))
    mode = data.draw(st.sampled_from(["replace", "insert", "delete", "truncate"]))
    if mode == "replace":
        text = text[:start] + garbage + text[stop:]
    elif mode == "insert":
        text = text[:start] + garbage + text[start:]
    elif mode == "delete":
        text = text[:start] + text[stop:]
    else:
        text = text[:start]
    raw = text.encode("utf-8", "surrogatepass")
    if data.draw(st.booleans()):
        raw = raw[: len(raw) // 2] + data.draw(st.binary(max_size=4)) + raw[len(raw) // 2 :]
    path.write_bytes(raw)
    check_load(path)


@FUZZ
@given(
    values=st.dictionaries(st.sampled_from(ALL_KEYS), json_values())
    | st.builds(lambda v: {**VALID, **v}, st.dictionaries(st.sampled_from(ALL_KEYS), json_values()))
)
def test_validate_dict_raises_only_user_error(values):
    try:
        validate_dict(values, "x.toml")
    except UserError as exc:
        assert "\n" not in str(exc)


# --------------------------------------------------------------------------- inertia, terms


def test_diagonal_inertia_equals_matrix(tmp_path):
    diag = [4.85e-3, 4.86e-3, 8.80e-3]
    a = params_from_dict(changed(inertia=diag), dtype=jnp.float64)
    b = params_from_dict(changed(inertia=np.diag(diag).tolist()), dtype=jnp.float64)
    np.testing.assert_array_equal(a.inertia, np.diag(diag))
    assert_params_equal(a, b)
    c = load_params(write_file(tmp_path / "d.toml", changed(inertia=diag)), dtype=jnp.float64)
    assert_params_equal(a, c)


def test_terms_follow_values():
    assert params_from_dict(VALID).terms == Terms()
    explicit_zero = changed(
        drag=[0, 0, 0], rotor_drag=[0, 0, 0], motor_tau=0, rotor_inertia=0, rotor_speed_min=0
    )
    assert params_from_dict(explicit_zero).terms == Terms()
    assert params_from_dict(changed(drag=[0, 0, 0.1])).terms == Terms(drag=True)
    assert params_from_dict(changed(rotor_drag=[1e-6, 0, 0])).terms == Terms(rotor_drag=True)
    assert params_from_dict(changed(motor_tau=0.02)).terms == Terms(motor_lag=True)
    assert params_from_dict(changed(rotor_inertia=3e-5)).terms == Terms(gyroscopic=True)
    assert params_from_dict(changed(rotor_speed_max=900.0)).terms == Terms(saturation=True)
    assert params_from_dict(changed(rotor_speed_min=10.0)).terms == Terms(saturation=True)
    assert params_from_dict(changed(rotor_speed_max=math.inf)).terms == Terms()
    forced = Terms(drag=True)
    assert params_from_dict(VALID, terms=forced).terms is forced


def test_replace_switches_terms():
    p = params_from_dict(VALID, dtype=jnp.float64)
    assert p.replace(drag=jnp.array([0.1, 0.1, 0.1])).terms == Terms(drag=True)
    q = jaxquad.preset("luukkonen")
    assert q.terms.drag and q.terms.gyroscopic
    r = q.replace(drag=jnp.zeros(3), rotor_inertia=jnp.asarray(0.0))
    assert r.terms == Terms()
    assert p.replace(rotor_drag=jnp.array([1e-6, 1e-6, 0.0])).terms.rotor_drag
    assert p.replace(motor_tau=jnp.asarray(0.05)).terms.motor_lag
    assert not p.replace(motor_tau=jnp.asarray(0.05)).replace(motor_tau=0.0).terms.motor_lag
    s = p.replace(rotor_speed_max=jnp.asarray(800.0))
    assert s.terms.saturation
    assert not s.replace(rotor_speed_max=jnp.asarray(jnp.inf)).terms.saturation
    assert p.replace(rotor_speed_min=jnp.asarray(5.0)).terms.saturation
    # Changing a field without a switch leaves the switches alone.
    assert q.replace(mass=jnp.asarray(1.0)).terms == q.terms
    # Explicit terms win over the values.
    forced = p.replace(terms=Terms(drag=True))
    assert forced.terms.drag and float(jnp.sum(forced.drag)) == 0.0
    assert p.replace(drag=jnp.ones(3), terms=Terms()).terms == Terms()
    # The original is unchanged (immutable).
    assert p.terms == Terms()
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.mass = 1.0  # type: ignore[misc]


def test_replace_with_traced_value_keeps_switch():
    p = jaxquad.preset("seed004")
    seen: list[Terms] = []

    @jax.jit
    def f(drag):
        new = p.replace(drag=drag)
        seen.append(new.terms)
        return new.drag

    f(jnp.ones(3))
    assert seen == [p.terms]


# --------------------------------------------------------------------------- presets


def test_preset_names_and_sources():
    assert tuple(jaxquad.preset_names()) == PRESET_NAMES
    for name in PRESET_NAMES:
        p = jaxquad.preset(name)
        assert isinstance(p, jaxquad.Params)
        assert jaxquad.preset_source(name).strip()
        assert bool(jnp.all(jnp.isfinite(jaxquad.hover_speed(p))))
    assert jaxquad.preset("hexacopter").num_rotors == 6
    assert jaxquad.preset("octocopter").num_rotors == 8
    message = refusal(jaxquad.preset, "bogus")
    assert "bogus" in message and "seed004" in message


def test_seed004_matches_interface():
    p = jaxquad.preset("seed004", dtype=jnp.float64)
    np.testing.assert_array_equal(p.mass, 0.450)
    np.testing.assert_array_equal(p.inertia, np.diag([4.85e-3, 4.85e-3, 8.80e-3]))
    np.testing.assert_array_equal(
        p.rotor_positions,
        [[0.225, 0, 0], [0, -0.225, 0], [-0.225, 0, 0], [0, 0.225, 0]],
    )
    np.testing.assert_array_equal(p.rotor_directions, [1, -1, 1, -1])
    np.testing.assert_array_equal(p.k_thrust, 2.98e-6)
    np.testing.assert_array_equal(p.k_torque, 1.14e-7)
    np.testing.assert_array_equal(p.drag, np.zeros(3))
    np.testing.assert_array_equal(p.rotor_drag, np.zeros(3))
    np.testing.assert_array_equal(p.motor_tau, 0.0)
    np.testing.assert_array_equal(p.rotor_inertia, 0.0)
    np.testing.assert_array_equal(p.gravity, 9.81)
    assert p.terms == Terms()


def test_luukkonen_and_crazyflie_match_interface():
    p = jaxquad.preset("luukkonen", dtype=jnp.float64)
    np.testing.assert_array_equal(p.mass, 0.468)
    np.testing.assert_array_equal(p.inertia, np.diag([4.856e-3, 4.856e-3, 8.801e-3]))
    np.testing.assert_array_equal(p.k_thrust, 2.980e-6)
    np.testing.assert_array_equal(p.k_torque, 1.140e-7)
    np.testing.assert_array_equal(p.drag, [0.25, 0.25, 0.25])
    np.testing.assert_array_equal(p.rotor_inertia, 3.357e-5)
    np.testing.assert_array_equal(p.rotor_directions, [1, -1, 1, -1])
    np.testing.assert_array_equal(
        p.rotor_positions,
        [[0.225, 0, 0], [0, -0.225, 0], [-0.225, 0, 0], [0, 0.225, 0]],
    )

    c = jaxquad.preset("crazyflie", dtype=jnp.float64)
    np.testing.assert_array_equal(c.mass, 0.03)
    np.testing.assert_array_equal(c.inertia, np.diag([1.43e-5, 1.43e-5, 2.89e-5]))
    signs = np.array([[1, 1, 0], [1, -1, 0], [-1, -1, 0], [-1, 1, 0]])
    np.testing.assert_allclose(c.rotor_positions, 0.043 * 0.7071 * signs, rtol=1e-4)
    np.testing.assert_array_equal(c.rotor_directions, [1, -1, 1, -1])
    np.testing.assert_array_equal(c.k_thrust, 2.3e-8)
    np.testing.assert_array_equal(c.k_torque, 7.8e-10)
    np.testing.assert_array_equal(c.rotor_drag, [1.02506e-6, 1.02506e-6, 7.553e-7])
    np.testing.assert_array_equal(c.motor_tau, 0.072)
    np.testing.assert_array_equal(c.rotor_speed_min, 0.0)
    np.testing.assert_array_equal(c.rotor_speed_max, 2500.0)
    assert c.terms == Terms(rotor_drag=True, motor_lag=True, saturation=True)


@settings(max_examples=40, deadline=None)
@given(w=st.lists(st.floats(0.0, 2000.0), min_size=4, max_size=4))
def test_seed004_allocation_gives_plus_formulas(w):
    p = jaxquad.preset("seed004", dtype=jnp.float64)
    w = np.asarray(w)
    k, b, l = 2.98e-6, 1.14e-7, 0.225
    thrust, roll, pitch, yaw = np.asarray(jaxquad.allocation_matrix(p)) @ (w**2)
    w1, w2, w3, w4 = w**2
    scale = k * l * max(np.max(w**2), 1.0)
    # atol: relative to the largest term, so that subnormal squares do not count.
    np.testing.assert_allclose(thrust, k * (w1 + w2 + w3 + w4), rtol=1e-12, atol=1e-15 * scale)
    np.testing.assert_allclose(roll, k * l * (w4 - w2), rtol=1e-12, atol=1e-15 * scale)
    np.testing.assert_allclose(pitch, k * l * (w3 - w1), rtol=1e-12, atol=1e-15 * scale)
    np.testing.assert_allclose(yaw, b * (w1 - w2 + w3 - w4), rtol=1e-12, atol=1e-15 * scale)
    # The force model agrees with the allocation matrix.
    force, torque = jaxquad.body_wrench(p, jnp.asarray(w), jnp.zeros(3), jnp.zeros(3))
    np.testing.assert_allclose(force, [0.0, 0.0, thrust], rtol=1e-12, atol=1e-15 * scale)
    np.testing.assert_allclose(torque, [roll, pitch, yaw], rtol=1e-9, atol=1e-12 * scale)


# --------------------------------------------------------------------------- controls CSV

HEADER = "t,w1,w2,w3,w4\n"

# (file text, line the message must name, fragment it must contain)
BAD_CONTROLS: list[tuple[str, str, int, str]] = [
    ("empty file", "", 1, "empty"),
    ("header only", HEADER, 2, "no data"),
    ("header and blank lines", HEADER + "\n\n", 2, "no data"),
    ("missing t", "time,w1,w2,w3,w4\n0,1,1,1,1\n", 1, "'t'"),
    ("missing w3", "t,w1,w2,w4\n0,1,1,1\n", 1, "'w3'"),
    ("three rotors", "t,w1,w2,w3\n0,1,1,1\n", 1, "'w4'"),
    ("five rotors", "t,w1,w2,w3,w4,w5\n0,1,1,1,1,1\n", 1, "'w5'"),
    ("duplicate column", "t,w1,w2,w3,w4,w4\n0,1,1,1,1,1\n", 1, "duplicate"),
    ("nan", HEADER + "0,1,1,1,1\n0.1,1,nan,1,1\n", 3, "'w2'"),
    ("inf", HEADER + "0,1,1,1,1\n0.1,1,1,1,1\n0.2,1,1,1,inf\n", 4, "'w4'"),
    ("-inf time", HEADER + "-inf,1,1,1,1\n", 2, "'t'"),
    ("repeated time", HEADER + "0,1,1,1,1\n0.1,1,1,1,1\n0.1,2,2,2,2\n", 4, "time"),
    ("decreasing time", HEADER + "0,1,1,1,1\n0.2,1,1,1,1\n0.1,2,2,2,2\n", 4, "time"),
    ("late start", HEADER + "0.5,1,1,1,1\n", 2, "t"),
    ("ragged short", HEADER + "0,1,1,1,1\n0.1,1,1,1\n", 3, "4 values"),
    ("ragged long", HEADER + "0,1,1,1,1\n0.1,1,1,1,1,1\n", 3, "6 values"),
    ("trailing comma", HEADER + "0,1,1,1,1,\n", 2, "6 values"),
    ("word", HEADER + "0,1,1,1,1\n0.1,1,fast,1,1\n", 3, "'fast'"),
    ("empty field", HEADER + "0,1,,1,1\n", 2, "not a number"),
    ("negative speed", HEADER + "0,1,1,1,1\n0.1,1,-5,1,1\n", 3, "non-negative"),
    ("blank lines count", HEADER + "0,1,1,1,1\n\n\n0.2,1,1,1,1\n0.1,1,1,1,1\n", 6, "time"),
    ("blank line before nan", HEADER + "\n0,1,1,1,1\n0.1,nan,1,1,1\n", 4, "'w1'"),
    ("blank line before negative", HEADER + "0,1,1,1,1\n\n0.1,-1,1,1,1\n", 4, "non-negative"),
    ("crlf", HEADER.replace("\n", "\r\n") + "0,1,1,1,1\r\n0,1,1,1,1\r\n", 3, "time"),
]


@pytest.mark.parametrize(
    ("case", "text", "line", "fragment"), BAD_CONTROLS, ids=[c[0] for c in BAD_CONTROLS]
)
def test_bad_controls_name_file_and_line(tmp_path, case, text, line, fragment):
    path = tmp_path / "controls.csv"
    path.write_bytes(text.encode())
    message = refusal(read_controls, path, 4)
    assert str(path) in message
    assert f"line {line}:" in message, message
    assert fragment in message, message


def test_controls_undecodable_and_missing(tmp_path):
    path = tmp_path / "bytes.csv"
    path.write_bytes(b"t,w1\n0,1\n0.1,\xff\n")
    message = refusal(read_controls, path, 1)
    assert str(path) in message and "line 3:" in message, message
    missing = tmp_path / "missing.csv"
    message = refusal(read_controls, missing, 4)
    assert str(missing) in message and "--controls" in message


def test_controls_valid_file(tmp_path):
    path = tmp_path / "ok.csv"
    path.write_text("\ufeff t , w1 ,w2\r\n-0.5,100,200\r\n0.25, 300 ,400\r\n\r\n")
    t, w = read_controls(path, 2)
    np.testing.assert_array_equal(t, [-0.5, 0.25])
    np.testing.assert_array_equal(w, [[100, 200], [300, 400]])
    # Extra, non-rotor columns are allowed (a trajectory file is a valid controls file).
    path.write_text("w2,t,w1,note\n200,0,100,1\n")
    t, w = read_controls(path, 2)
    np.testing.assert_array_equal(w, [[100, 200]])


def test_read_csv_table(tmp_path):
    path = tmp_path / "table.csv"
    path.write_text("a,b\n1,2\n3,4\n")
    header, data = read_csv_table(path, "--log")
    assert header == ["a", "b"]
    np.testing.assert_array_equal(data, [[1, 2], [3, 4]])
    path.write_text("a,b\n1,2\n3,x\n")
    message = refusal(read_csv_table, path, "--log")
    assert f"--log {path}" in message and "line 3:" in message


@settings(max_examples=50, deadline=None)
@given(
    first=st.floats(-1.0, 0.0),
    gaps=st.lists(st.floats(1e-4, 0.3), min_size=0, max_size=12),
    dt=st.floats(1e-3, 0.1),
    steps=st.integers(1, 300),
)
def test_controls_to_steps_is_zero_order_hold(first, gaps, dt, steps):
    t_rows = first + np.concatenate([[0.0], np.cumsum(gaps)])
    assert np.all(np.diff(t_rows) > 0)
    w_rows = np.arange(len(t_rows))[:, None] * np.array([1.0, 10.0, 100.0])
    out = controls_to_steps(t_rows, w_rows, steps, dt)
    assert out.shape == (steps, 3)
    index = out[:, 0].astype(int)
    np.testing.assert_array_equal(out, w_rows[index])
    slack = 1e-6 * dt
    for k in range(steps):
        s, i = k * dt, index[k]
        assert t_rows[i] <= s + slack, (k, i)  # row i has started
        assert i == len(t_rows) - 1 or t_rows[i + 1] > s - slack, (k, i)  # row i+1 has not
    after = np.arange(steps) * dt > t_rows[-1] + slack
    np.testing.assert_array_equal(index[after], len(t_rows) - 1)  # last row to the end


@settings(max_examples=50, deadline=None)
@given(
    starts=st.lists(st.integers(1, 400), min_size=0, max_size=10, unique=True).map(sorted),
    dt=st.sampled_from(["0.1", "0.05", "0.02", "0.01", "0.005", "0.002", "0.001", "0.0001"]),
    steps=st.integers(1, 500),
)
def test_controls_on_the_step_grid_switch_at_that_step(tmp_path_factory, starts, dt, steps):
    """Rows written in decimal at multiples of dt take effect exactly at that step."""
    starts = [0] + starts
    path = tmp_path_factory.mktemp("grid") / "grid.csv"
    lines = ["t,w1"] + [f"{Decimal(n) * Decimal(dt)},{i}" for i, n in enumerate(starts)]
    path.write_text("\n".join(lines) + "\n")
    t_rows, w_rows = read_controls(path, 1)
    out = controls_to_steps(t_rows, w_rows, steps, float(dt))
    expected = [sum(1 for n in starts if n <= k) - 1 for k in range(steps)]
    np.testing.assert_array_equal(out[:, 0], expected)


# --------------------------------------------------------------------------- init JSON

BAD_INIT: list[tuple[str, str, str]] = [
    ("unknown key", '{"position": [0, 0, 0]}', "'position'"),
    ("pos of two", '{"pos": [0, 0]}', "'pos'"),
    ("vel of four", '{"vel": [0, 0, 0, 0]}', "'vel'"),
    ("quat of three", '{"quat": [0, 0, 1]}', "'quat'"),
    ("omega scalar", '{"omega": 0}', "'omega'"),
    ("rotor_speed of three", '{"rotor_speed": [600, 600, 600]}', "'rotor_speed'"),
    ("rotor_speed of five", '{"rotor_speed": [600, 600, 600, 600, 600]}', "'rotor_speed'"),
    ("negative rotor_speed", '{"rotor_speed": [600, -1, 600, 600]}', "'rotor_speed'"),
    ("non-unit quaternion", '{"quat": [0, 0, 0, 2]}', "'quat'"),
    ("zero quaternion", '{"quat": [0, 0, 0, 0]}', "'quat'"),
    ("slightly off quaternion", '{"quat": [0, 0, 0, 1.001]}', "'quat'"),
    ("string in pos", '{"pos": [0, "1", 0]}', "'pos'"),
    ("bool in vel", '{"vel": [0, true, 0]}', "'vel'"),
    ("null omega", '{"omega": null}', "'omega'"),
    ("nested pos", '{"pos": [[0, 0, 0]]}', "'pos'"),
    ("NaN in pos", '{"pos": [NaN, 0, 0]}', "'pos'"),
    ("Infinity in vel", '{"vel": [Infinity, 0, 0]}', "'vel'"),
    ("huge integer", '{"pos": [' + "9" * 400 + ", 0, 0]}", "'pos'"),
    ("duplicate key", '{"pos": [0, 0, 0], "pos": [1, 0, 0]}', "'pos'"),
    ("a list", "[0, 0, 0]", "object"),
]


@pytest.mark.parametrize(("case", "text", "fragment"), BAD_INIT, ids=[c[0] for c in BAD_INIT])
def test_bad_init_names_file_and_key(tmp_path, case, text, fragment):
    path = tmp_path / "init.json"
    path.write_text(text)
    message = refusal(read_init, path, 4)
    assert f"--init {path}" in message
    assert fragment in message, message


def test_init_json_syntax_error_names_line(tmp_path):
    path = tmp_path / "init.json"
    path.write_text('{\n  "pos": [0, 0, 1],\n  "vel": [0, 0 0]\n}\n')
    message = refusal(read_init, path, 4)
    assert str(path) in message and "line 3:" in message, message
    path.write_text("")
    assert "line 1:" in refusal(read_init, path, 4)
    missing = tmp_path / "none.json"
    assert str(missing) in refusal(read_init, missing, 4)


def test_init_valid(tmp_path):
    path = tmp_path / "init.json"
    path.write_text(json.dumps({"pos": [1, 2, 3], "quat": [0, 0, math.sin(0.1), math.cos(0.1)]}))
    init = read_init(path, 4)
    assert set(init) == {"pos", "quat"}
    np.testing.assert_array_equal(init["pos"], [1.0, 2.0, 3.0])
    np.testing.assert_allclose(np.linalg.norm(init["quat"]), 1.0, rtol=1e-15)
    path.write_text("{}")
    assert read_init(path, 4) == {}
    path.write_text(json.dumps({"rotor_speed": [1, 2, 3, 4, 5, 6]}))
    np.testing.assert_array_equal(read_init(path, 6)["rotor_speed"], [1, 2, 3, 4, 5, 6])
