"""Vectorised quaternion helpers in pybullet's (x, y, z, w) order.

All functions broadcast over leading axes: a quaternion array has shape (..., 4), a vector (..., 3).
Rotations are active (q rotates v as q v q^-1); products compose like rotation matrices
(quat_mul(a, b) applies b first).
"""

from __future__ import annotations

import numpy as np


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b, (..., 4)."""
    ax, ay, az, aw = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bx, by, bz, bw = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by + ay * bw + az * bx - ax * bz,
            aw * bz + az * bw + ax * by - ay * bx,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate (= inverse for unit quaternions), (..., 4)."""
    return q * np.array([-1.0, -1.0, -1.0, 1.0])


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4)."""
    u = q[..., :3]
    w = q[..., 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quat_normalize(q: np.ndarray) -> np.ndarray:
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_log(q: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, angle in [0, pi]) of unit quaternions, (..., 3)."""
    q = np.where(q[..., 3:4] < 0.0, -q, q)  # shortest rotation
    s = np.linalg.norm(q[..., :3], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., 3:4])
    # angle / s -> 2 as s -> 0; the series keeps the small-angle case exact
    safe = s > 1e-12
    scale = np.where(safe, angle / np.where(safe, s, 1.0), 2.0)
    return q[..., :3] * scale


def quat_from_axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Unit quaternions from axes (..., 3) (normalised here; a zero axis gives identity) and angles (...)."""
    n = np.linalg.norm(axis, axis=-1, keepdims=True)
    unit = np.where(n > 1e-12, axis / np.where(n > 1e-12, n, 1.0), 0.0)
    half = 0.5 * np.asarray(angle)[..., None]
    return np.concatenate([unit * np.sin(half), np.cos(half)], axis=-1)


def quat_slerp(q0: np.ndarray, q1: np.ndarray, f: np.ndarray | float) -> np.ndarray:
    """Spherical linear interpolation along the shortest arc, f in [0, 1]."""
    f = np.asarray(f, dtype=float)
    d = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(d < 0.0, -q1, q1)
    d = np.abs(d)
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    sin_t = np.sin(theta)
    small = sin_t < 1e-9
    fk = f[..., None] if f.ndim else f
    w0 = np.where(small, 1.0 - fk, np.sin((1.0 - fk) * theta) / np.where(small, 1.0, sin_t))
    w1 = np.where(small, fk, np.sin(fk * theta) / np.where(small, 1.0, sin_t))
    return quat_normalize(w0 * q0 + w1 * q1)


def quat_about_y(angle: np.ndarray | float) -> np.ndarray:
    """Rotation about world +y (the up axis) by `angle` (...) -> (..., 4)."""
    a = 0.5 * np.asarray(angle, dtype=float)
    z = np.zeros_like(a)
    return np.stack([z, np.sin(a), z, np.cos(a)], axis=-1)


def heading(q: np.ndarray) -> np.ndarray:
    """DeepMimic heading of root orientations (..., 4) -> (...): angle about +y of the rotated x axis.

    Counter-clockwise seen from above (+y) is positive, so in the planar (X, Y) = (x, -z) frame it is
    the yaw of the project's conventions.
    """
    v = quat_rotate(q, np.broadcast_to(np.array([1.0, 0.0, 0.0]), q.shape[:-1] + (3,)))
    return np.arctan2(-v[..., 2], v[..., 0])
