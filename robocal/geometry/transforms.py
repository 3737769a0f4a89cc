"""Rigid transforms: 4x4 homogeneous matrices named ``T_a_b`` (``p_a = T_a_b @ p_b``).

See ROBOT.md: on the wire a transform is 16 numbers, row-major, with a proper rotation.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

# A rotation whose R^T R differs from I by more than this, or whose determinant differs from
# +1 by more than this, is rejected: float32 round trips stay far inside it, a scaled or
# mirrored matrix (Unity's left-handed pose sent as is) does not.
ROTATION_TOL = 1e-3


class TransformError(ValueError):
    """A matrix that is not a proper rigid transform."""


def make_T(R: np.ndarray, t: Sequence[float] | np.ndarray) -> np.ndarray:
    """(3,3) rotation and (3,) translation -> (4,4) float64."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (4,4), using R^T rather than a general inverse."""
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def compose(*Ts: np.ndarray) -> np.ndarray:
    """compose(T_a_b, T_b_c, ...) = T_a_b @ T_b_c @ ..."""
    out = np.eye(4)
    for T in Ts:
        out = out @ T
    return out


def transform_points(T_a_b: np.ndarray, p_b: np.ndarray) -> np.ndarray:
    """(N,3) points in frame b -> (N,3) in frame a; keeps the input dtype."""
    R = T_a_b[:3, :3].astype(p_b.dtype)
    t = T_a_b[:3, 3].astype(p_b.dtype)
    return p_b @ R.T + t


def validate_T(T: np.ndarray, tol: float = ROTATION_TOL) -> np.ndarray:
    """Return T as float64 (4,4) if it is a proper rigid transform, else raise TransformError."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise TransformError(f"a transform is 4x4, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise TransformError("transform has NaN or infinite entries")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=tol):
        raise TransformError(f"last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=tol):
        if not np.any(R):
            raise TransformError("rotation is all zeros (an unlocated pose)")
        raise TransformError("rotation is not orthonormal (scaled or sheared matrix)")
    det = float(np.linalg.det(R))
    if abs(det - 1.0) > tol:
        raise TransformError(f"rotation has det {det:+.3f}: a mirrored (left-handed) matrix")
    return T


def T_from_list(values: Sequence[float], validate: bool = True) -> np.ndarray:
    """16 numbers, row-major (the protocol's form) -> (4,4) float64."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.shape != (16,):
        raise TransformError(f"a transform is 16 numbers, got {arr.size}")
    T = arr.reshape(4, 4)
    return validate_T(T) if validate else T


def T_to_list(T: np.ndarray) -> list[float]:
    """(4,4) -> 16 floats, row-major."""
    return [float(x) for x in np.asarray(T, dtype=np.float64).reshape(16)]


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def axis_angle_to_R(axis: Sequence[float] | np.ndarray, angle: float) -> np.ndarray:
    """(3,3) rotation by ``angle`` (rad, right-handed) about ``axis`` (any length > 0):
    Rodrigues' formula."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def rpy_to_R(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """URDF convention: R = Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def yaw_of(R: np.ndarray) -> float:
    """Yaw (about +z, CCW from above) of base x under R; exact for z-up-preserving rotations."""
    return float(np.arctan2(R[1, 0], R[0, 0]))


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix (geodesic distance to identity), degrees."""
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
