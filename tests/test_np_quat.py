"""The NumPy rotation helpers against scipy."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from jaxquad import _np_quat

unit = st.floats(-1.0, 1.0, allow_nan=False)
quats = st.tuples(unit, unit, unit, unit).filter(lambda q: np.linalg.norm(q) > 0.1)
rotvecs = st.tuples(
    st.floats(-1.8, 1.8), st.floats(-1.8, 1.8), st.floats(-1.8, 1.8)
)  # |v| < pi: log(exp(v)) is v itself
angles = st.tuples(
    st.floats(-3.1, 3.1), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1)
)  # away from gimbal lock


def _unit(q):
    q = np.asarray(q, np.float64)
    return q / np.linalg.norm(q)


def _same_rotation(p, q):
    """p and q are the same rotation (q or -q)."""
    np.testing.assert_allclose(abs(np.dot(p, q)), 1.0, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(quats, quats)
def test_product_matches_scipy(a, b):
    a, b = _unit(a), _unit(b)
    got = _np_quat.multiply(a, b)
    _same_rotation(got, (Rotation.from_quat(a) * Rotation.from_quat(b)).as_quat())
    _same_rotation(_np_quat.multiply(a, _np_quat.conjugate(a)), np.array([0.0, 0.0, 0.0, 1.0]))


@settings(max_examples=60, deadline=None)
@given(quats)
def test_matrix_matches_scipy(q):
    q = _unit(q)
    np.testing.assert_allclose(_np_quat.to_matrix(q), Rotation.from_quat(q).as_matrix(), atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(rotvecs)
def test_exp_matches_scipy_and_log_inverts_it(v):
    v = np.asarray(v)
    q = _np_quat.exp(v)
    _same_rotation(q, Rotation.from_rotvec(v).as_quat())
    np.testing.assert_allclose(_np_quat.log(q), v, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(quats)
def test_log_matches_scipy_and_exp_inverts_it(q):
    q = _unit(q)
    v = _np_quat.log(q)
    assert np.linalg.norm(v) <= np.pi + 1e-12  # the shorter way round
    np.testing.assert_allclose(
        _np_quat.to_matrix(_np_quat.exp(v)), Rotation.from_quat(q).as_matrix(), atol=1e-12
    )
    _same_rotation(_np_quat.exp(v), q)


@settings(max_examples=60, deadline=None)
@given(angles)
def test_euler_zyx_matches_scipy(euler):
    roll, pitch, yaw = euler
    ref = Rotation.from_euler("ZYX", [yaw, pitch, roll])
    q = _np_quat.from_euler(np.asarray(euler))
    _same_rotation(q, ref.as_quat())
    np.testing.assert_allclose(_np_quat.to_euler(ref.as_quat()), euler, atol=1e-9)


def test_identity_and_leading_axes():
    np.testing.assert_array_equal(_np_quat.exp(np.zeros(3)), [0.0, 0.0, 0.0, 1.0])
    np.testing.assert_array_equal(_np_quat.log(np.array([0.0, 0.0, 0.0, 1.0])), np.zeros(3))
    rot = Rotation.random(6, random_state=np.random.default_rng(0))
    q = rot.as_quat().reshape(2, 3, 4)
    assert _np_quat.multiply(q, q).shape == (2, 3, 4)
    np.testing.assert_allclose(_np_quat.to_matrix(q).reshape(6, 3, 3), rot.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(_np_quat.log(q).reshape(6, 3), rot.as_rotvec(), atol=1e-12)
    np.testing.assert_allclose(
        _np_quat.to_euler(q).reshape(6, 3), rot.as_euler("ZYX")[:, ::-1], atol=1e-12
    )
