"""NumPy rotation helpers for the host-side code (log preparation, noise, sampling, plots).

Quaternions are body->world with the scalar last, ``(x, y, z, w)``, as in the rest of
jaxquad and `scipy.spatial.transform.Rotation`; Euler angles are roll, pitch, yaw of the ZYX
sequence. Every function takes arrays with any leading axes (..., 4) or (..., 3). The JAX
versions used inside the dynamics are in `jaxquad.multirotor.state`.
"""

from __future__ import annotations

import numpy as np


def multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a (x) b."""
    av, aw = a[..., :3], a[..., 3:]
    bv, bw = b[..., :3], b[..., 3:]
    vec = aw * bv + bw * av + np.cross(av, bv)
    return np.concatenate([vec, aw * bw - np.sum(av * bv, axis=-1, keepdims=True)], axis=-1)


def conjugate(q: np.ndarray) -> np.ndarray:
    """The conjugate (the inverse of a unit quaternion)."""
    return np.concatenate([-q[..., :3], q[..., 3:]], axis=-1)


def log(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) of unit quaternions (the shorter way round)."""
    q = np.where(q[..., 3:] < 0, -q, q)
    v = q[..., :3]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., 3:])
    scale = np.where(s > 1e-12, angle / np.where(s > 1e-12, s, 1.0), 2.0)
    return v * scale


def exp(rotvec: np.ndarray) -> np.ndarray:
    """Unit quaternions of rotation vectors (..., 3)."""
    angle = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    scale = np.where(angle > 1e-12, np.sin(0.5 * angle) / np.where(angle > 1e-12, angle, 1), 0.5)
    return np.concatenate([rotvec * scale, np.cos(0.5 * angle)], axis=-1)


def to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of unit quaternions."""
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def to_euler(q: np.ndarray) -> np.ndarray:
    """ZYX roll, pitch, yaw (..., 3) of unit quaternions."""
    x, y, z, w = np.moveaxis(q, -1, 0)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - x * z), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], -1)


def from_euler(euler: np.ndarray) -> np.ndarray:
    """Unit quaternions of ZYX roll, pitch, yaw (..., 3)."""
    cr, cp, cy = np.moveaxis(np.cos(0.5 * euler), -1, 0)
    sr, sp, sy = np.moveaxis(np.sin(0.5 * euler), -1, 0)
    return np.stack(
        [
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy,
        ],
        -1,
    )
