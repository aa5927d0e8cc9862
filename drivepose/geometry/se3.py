"""Batched SE(3) in numpy, float64.

Transforms are 4x4 homogeneous matrices `T_a_from_b` (shape (..., 4, 4)) mapping points of frame b into frame a.
Rotation conversions go through `scipy.spatial.transform.Rotation`; quaternion order is always in the name.
The 6-vector of `exp`/`log` is `xi = (rho, phi)`: the translational part first, then the rotation vector.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

_SMALL = 1e-8


def make(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 transforms from rotations (..., 3, 3) and translations (..., 3)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(batch + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def identity(n: int | None = None) -> np.ndarray:
    return np.eye(4) if n is None else np.tile(np.eye(4), (n, 1, 1))


def inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms, using R^T rather than a general matrix inverse."""
    T = np.asarray(T, dtype=np.float64)
    R_inv = np.swapaxes(T[..., :3, :3], -1, -2)
    t_inv = -np.einsum("...ij,...j->...i", R_inv, T[..., :3, 3])
    return make(R_inv, t_inv)


def compose(*transforms: np.ndarray) -> np.ndarray:
    """`compose(A, B, C) = A @ B @ C` with broadcasting over batch dimensions."""
    out = np.asarray(transforms[0], dtype=np.float64)
    for T in transforms[1:]:
        out = out @ np.asarray(T, dtype=np.float64)
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply one transform `T` (4, 4) to points (N, 3), or a batch (B, 4, 4) to points (B, N, 3)."""
    T = np.asarray(T, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    if T.ndim == 2:
        return points @ T[:3, :3].T + T[:3, 3]
    return points @ np.swapaxes(T[..., :3, :3], -1, -2) + T[..., None, :3, 3]


def from_quat_wxyz(quat_wxyz: np.ndarray, t: np.ndarray) -> np.ndarray:
    q = np.asarray(quat_wxyz, dtype=np.float64)
    return make(Rotation.from_quat(q[..., [1, 2, 3, 0]].reshape(-1, 4)).as_matrix().reshape(q.shape[:-1] + (3, 3)), t)


def from_quat_xyzw(quat_xyzw: np.ndarray, t: np.ndarray) -> np.ndarray:
    q = np.asarray(quat_xyzw, dtype=np.float64)
    return make(Rotation.from_quat(q.reshape(-1, 4)).as_matrix().reshape(q.shape[:-1] + (3, 3)), t)


def to_quat_wxyz(T: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z) with w >= 0 of the rotation part."""
    T = np.asarray(T, dtype=np.float64)
    q = Rotation.from_matrix(T[..., :3, :3].reshape(-1, 3, 3)).as_quat()[:, [3, 0, 1, 2]]
    q[q[:, 0] < 0] *= -1
    return q.reshape(T.shape[:-2] + (4,))


def to_quat_xyzw(T: np.ndarray) -> np.ndarray:
    return to_quat_wxyz(T)[..., [1, 2, 3, 0]]


def from_rotvec_translation(rotvec: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Transform with rotation `exp([rotvec]x)` and translation `t` (the R3 x SO3 parametrisation)."""
    rotvec = np.asarray(rotvec, dtype=np.float64)
    R = Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_matrix().reshape(rotvec.shape[:-1] + (3, 3))
    return make(R, t)


def _skew(v: np.ndarray) -> np.ndarray:
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def _left_jacobian(phi: np.ndarray) -> np.ndarray:
    """SO(3) left Jacobian V(phi), with the Taylor expansion near zero."""
    theta = np.linalg.norm(phi, axis=-1)[..., None, None]
    K = _skew(phi)
    K2 = K @ K
    small = theta < 1e-4
    th = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(th)) / th**2)
    b = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (th - np.sin(th)) / th**3)
    return np.eye(3) + a * K + b * K2


def exp(xi: np.ndarray) -> np.ndarray:
    """SE(3) exponential of twists `xi = (rho, phi)`, shape (..., 6)."""
    xi = np.asarray(xi, dtype=np.float64)
    rho, phi = xi[..., :3], xi[..., 3:]
    R = Rotation.from_rotvec(phi.reshape(-1, 3)).as_matrix().reshape(phi.shape[:-1] + (3, 3))
    t = np.einsum("...ij,...j->...i", _left_jacobian(phi), rho)
    return make(R, t)


def log(T: np.ndarray) -> np.ndarray:
    """SE(3) logarithm, inverse of `exp` for rotation angles below pi."""
    T = np.asarray(T, dtype=np.float64)
    phi = Rotation.from_matrix(T[..., :3, :3].reshape(-1, 3, 3)).as_rotvec().reshape(T.shape[:-2] + (3,))
    rho = np.linalg.solve(_left_jacobian(phi), T[..., :3, 3][..., None])[..., 0]
    return np.concatenate([rho, phi], axis=-1)


def rotation_angle_deg(R_or_T: np.ndarray) -> np.ndarray:
    """Rotation angle in degrees of rotations (..., 3, 3) or transforms (..., 4, 4)."""
    R = np.asarray(R_or_T, dtype=np.float64)[..., :3, :3]
    # The rotation vector's norm keeps precision near 0, where arccos((tr - 1) / 2) does not.
    angle = np.linalg.norm(Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec(), axis=-1).reshape(R.shape[:-2])
    return np.degrees(angle)


def relative_error(T_estimate: np.ndarray, T_reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rotation deg, translation m) of `inv(T_reference) @ T_estimate`: the error expressed in the reference frame."""
    delta = inverse(T_reference) @ np.asarray(T_estimate, dtype=np.float64)
    return rotation_angle_deg(delta), np.linalg.norm(delta[..., :3, 3], axis=-1)


def is_rigid(T: np.ndarray, atol: float = 1e-6) -> np.ndarray:
    """True where T is a finite proper rigid transform (orthonormal R, det +1, last row 0 0 0 1)."""
    T = np.asarray(T, dtype=np.float64)
    finite = np.isfinite(T).all(axis=(-2, -1))
    R = np.where(finite[..., None, None], T, np.eye(4))[..., :3, :3]
    ortho = np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max(axis=(-2, -1)) < atol
    det = np.abs(np.linalg.det(R) - 1.0) < atol
    last = np.abs(np.where(finite[..., None], T[..., 3, :], 0) - [0, 0, 0, 1]).max(axis=-1) < atol
    return finite & ortho & det & last


def orthonormalize(T: np.ndarray) -> np.ndarray:
    """Project the rotation part onto SO(3) (SVD), e.g. after reading rounded text files."""
    T = np.array(T, dtype=np.float64)
    U, _, Vt = np.linalg.svd(T[..., :3, :3])
    d = np.sign(np.linalg.det(U @ Vt))
    U[..., :, 2] *= d[..., None]
    T[..., :3, :3] = U @ Vt
    return T


def random_perturbation(rng: np.random.Generator, angle_deg: float, distance_m: float) -> np.ndarray:
    """A transform rotating by exactly `angle_deg` about a random axis and translating by exactly `distance_m`
    along a random direction."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    return from_rotvec_translation(axis * np.radians(angle_deg), direction * distance_m)
