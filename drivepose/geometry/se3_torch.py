"""Batched SE(3) / SO(3) in torch, for pose corrections that gradients flow through.

Same conventions as the numpy module `drivepose.geometry.se3`:

- transforms are 4x4 homogeneous matrices `T_a_from_b` of shape (..., 4, 4) mapping points of frame b into frame a;
- rotations are (..., 3, 3) matrices; rotation vectors `phi` (..., 3) are axis * angle (radians);
- the 6-vector of `se3_exp` / `se3_log` is `xi = (rho, phi)`: the translational part first, then the rotation
  vector (so `se3_exp(xi)` has translation `V(phi) @ rho`, not `rho`);
- `from_rotvec_translation(rotvec, t)` is the R3 x SO3 parametrisation: rotation `exp([rotvec]x)`, translation `t`;
- quaternions are unit (w, x, y, z) (`quat_wxyz`); `matrix_to_quat_wxyz` returns w >= 0.

Every function is batched over leading dimensions (broadcasting where two inputs meet), differentiable, and works
for float32 and float64 on any device: outputs take the dtype and device of the inputs. Near-zero angles use Taylor
series (in theta^2, so gradients at exactly zero are finite and exact), with a switch-over point chosen per dtype;
near-pi logarithms read the axis from the symmetric part of R.
"""
from __future__ import annotations

import torch

__all__ = [
    "skew", "vee", "so3_exp", "so3_log", "se3_exp", "se3_log", "from_rotvec_translation", "make", "identity",
    "inverse", "transform_points", "quat_wxyz_to_matrix", "matrix_to_quat_wxyz", "rotation_angle",
]


def _small_theta2(dtype: torch.dtype) -> float:
    """theta^2 below which the Taylor branches are used (series kept to theta^6, error < eps of the dtype)."""
    return 1e-4 if dtype == torch.float64 else 1e-2


def _eye(n: int, like: torch.Tensor) -> torch.Tensor:
    return torch.eye(n, dtype=like.dtype, device=like.device)


def skew(v: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) matrices `[v]x` with `[v]x @ w = v x w`."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([torch.stack([o, -z, y], -1), torch.stack([z, o, -x], -1), torch.stack([-y, x, o], -1)], -2)


def vee(S: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 3): the vector of the skew-symmetric part of S (inverse of `skew`)."""
    return 0.5 * torch.stack([S[..., 2, 1] - S[..., 1, 2], S[..., 0, 2] - S[..., 2, 0],
                              S[..., 1, 0] - S[..., 0, 1]], -1)


def _poly(t2: torch.Tensor, coeffs: tuple[float, ...]) -> torch.Tensor:
    """c0 + c1 t2 + c2 t2^2 + ... (Horner)."""
    out = torch.full_like(t2, coeffs[-1])
    for c in reversed(coeffs[:-1]):
        out = out * t2 + c
    return out


# Taylor coefficients in theta^2.
_A = (1.0, -1.0 / 6, 1.0 / 120, -1.0 / 5040)  # sin(t) / t
_B = (0.5, -1.0 / 24, 1.0 / 720, -1.0 / 40320)  # (1 - cos t) / t^2
_C = (1.0 / 6, -1.0 / 120, 1.0 / 5040, -1.0 / 362880)  # (t - sin t) / t^3
_D = (1.0 / 12, 1.0 / 720, 1.0 / 30240, 1.0 / 1209600)  # (1 - (t/2) cot(t/2)) / t^2
_ASIN = (1.0, 1.0 / 6, 3.0 / 40, 5.0 / 112)  # asin(s) / s


def _coefficients(phi: torch.Tensor, which: str) -> tuple[torch.Tensor, ...]:
    """A, B (and C / D when asked) of the rotation vectors `phi` (..., 3), each (..., 1, 1)."""
    theta2 = (phi * phi).sum(-1)
    small = theta2 < _small_theta2(phi.dtype)
    # The large branch sees a safe theta so neither branch produces inf/NaN (torch.where back-propagates both).
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))
    half = 0.5 * theta
    sin_t, sin_h = torch.sin(theta), torch.sin(half)
    A = torch.where(small, _poly(theta2, _A), sin_t / theta)
    B = torch.where(small, _poly(theta2, _B), 0.5 * (sin_h / half) ** 2)  # 2 sin^2(t/2) / t^2: no cancellation
    out = [A, B]
    if "C" in which:
        out.append(torch.where(small, _poly(theta2, _C), (theta - sin_t) / theta**3))
    if "D" in which:
        out.append(torch.where(small, _poly(theta2, _D), (1.0 - half * torch.cos(half) / sin_h) / theta**2))
    return tuple(c[..., None, None] for c in out)


def so3_exp(phi: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) of rotation vectors `phi` (..., 3) (Rodrigues' formula)."""
    A, B = _coefficients(phi, "")
    K = skew(phi)
    return _eye(3, phi) + A * K + B * (K @ K)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Rotation vectors (..., 3) of rotation matrices (..., 3, 3), angles in [0, pi].

    At exactly pi the sign of the axis is arbitrary (both are the same rotation).
    """
    batch = R.shape[:-2]
    Rf = R.reshape(-1, 3, 3)
    v = vee(Rf)  # sin(theta) * axis
    c = 0.5 * (Rf.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0)  # cos(theta)
    s2 = (v * v).sum(-1)
    small = s2 < _small_theta2(R.dtype)
    s = torch.sqrt(torch.where(small, torch.ones_like(s2), s2))
    factor = torch.where(small, _poly(s2, _ASIN), torch.atan2(s, c) / s)  # theta / sin(theta), theta <= pi / 2
    phi = v * factor[:, None]
    near_pi = c < 0.0  # theta > pi / 2: theta / sin(theta) amplifies errors; use the symmetric part instead
    if bool(near_pi.any()):
        idx = near_pi.nonzero(as_tuple=True)[0]
        Rn, vn, cn = Rf[idx], v[idx], c[idx]
        sym = 0.5 * (Rn + Rn.transpose(-1, -2)) - cn[:, None, None] * _eye(3, R)  # (1 - cos) axis axis^T
        col = torch.gather(sym, 2, sym.diagonal(dim1=-2, dim2=-1).argmax(-1)[:, None, None].expand(-1, 3, 1))[..., 0]
        axis = col / torch.linalg.vector_norm(col, dim=-1, keepdim=True)
        sign = torch.where((axis * vn).sum(-1) < 0, -1.0, 1.0).to(R.dtype)
        theta = torch.atan2(torch.linalg.vector_norm(vn, dim=-1), cn)
        phi = phi.index_put((idx,), axis * (sign * theta)[:, None])
    return phi.reshape(batch + (3,))


def make(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """4x4 transforms (..., 4, 4) from rotations (..., 3, 3) and translations (..., 3), batch dims broadcast."""
    batch = torch.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    R = R.expand(batch + (3, 3))
    t = t.to(R.dtype).expand(batch + (3,))
    top = torch.cat([R, t[..., None]], dim=-1)
    bottom = torch.zeros(batch + (1, 4), dtype=R.dtype, device=R.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def identity(*batch: int, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None) -> torch.Tensor:
    """Identity transforms of shape (*batch, 4, 4)."""
    return torch.eye(4, dtype=dtype, device=device).expand(batch + (4, 4)).clone()


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """SE(3) exponential (..., 4, 4) of twists `xi = (rho, phi)` (..., 6); matches `se3.exp` in numpy."""
    rho, phi = xi[..., :3], xi[..., 3:]
    A, B, C = _coefficients(phi, "C")
    K = skew(phi)
    K2 = K @ K
    I = _eye(3, xi)
    R = I + A * K + B * K2
    V = I + B * K + C * K2  # left Jacobian
    return make(R, (V @ rho[..., None])[..., 0])


def se3_log(T: torch.Tensor) -> torch.Tensor:
    """SE(3) logarithm (..., 6) = (rho, phi) of transforms (..., 4, 4); inverse of `se3_exp` for angles < pi."""
    phi = so3_log(T[..., :3, :3])
    _, _, D = _coefficients(phi, "D")
    K = skew(phi)
    V_inv = _eye(3, T) - 0.5 * K + D * (K @ K)
    rho = (V_inv @ T[..., :3, 3:4])[..., 0]
    return torch.cat([rho, phi], dim=-1)


def from_rotvec_translation(rotvec: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Transforms (..., 4, 4) with rotation `so3_exp(rotvec)` and translation `t` (R3 x SO3, not SE(3) exp)."""
    return make(so3_exp(rotvec), t)


def inverse(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms (..., 4, 4) via R^T (no general matrix inverse)."""
    R_inv = T[..., :3, :3].transpose(-1, -2)
    return make(R_inv, -(R_inv @ T[..., :3, 3:4])[..., 0])


def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply transforms (..., 4, 4) to points (..., N, 3); leading dims broadcast.

    One transform (4, 4) with points (N, 3), a batch (B, 4, 4) with (B, N, 3); for one transform per point pass
    points as (N, 1, 3).
    """
    R = T[..., :3, :3]
    return points @ R.transpose(-1, -2) + T[..., None, :3, 3]


def rotation_angle(R_or_T: torch.Tensor) -> torch.Tensor:
    """Rotation angle (radians, in [0, pi]) of rotations (..., 3, 3) or transforms (..., 4, 4)."""
    return torch.linalg.vector_norm(so3_log(R_or_T[..., :3, :3]), dim=-1)


def quat_wxyz_to_matrix(quat_wxyz: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) of quaternions (w, x, y, z) (..., 4); the input need not be normalised."""
    q = quat_wxyz / torch.linalg.vector_norm(quat_wxyz, dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def matrix_to_quat_wxyz(R: torch.Tensor) -> torch.Tensor:
    """Unit quaternions (w, x, y, z) with w >= 0 (..., 4) of rotation matrices (..., 3, 3).

    Each of the four standard formulas divides by one component; the largest component is used (Shepperd).
    """
    m = R[..., :3, :3]
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    m01, m02, m10, m12, m20, m21 = m[..., 0, 1], m[..., 0, 2], m[..., 1, 0], m[..., 1, 2], m[..., 2, 0], m[..., 2, 1]
    # 4 q_i^2 for i = w, x, y, z
    q2 = torch.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    best = q2.argmax(-1, keepdim=True)
    q_abs = torch.sqrt(torch.clamp(q2, min=0.1))  # 2 |q_i|; the clamp only affects candidates not chosen
    candidates = torch.stack([
        torch.stack([q_abs[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], -1),
        torch.stack([m21 - m12, q_abs[..., 1] ** 2, m10 + m01, m02 + m20], -1),
        torch.stack([m02 - m20, m10 + m01, q_abs[..., 2] ** 2, m12 + m21], -1),
        torch.stack([m10 - m01, m20 + m02, m21 + m12, q_abs[..., 3] ** 2], -1),
    ], -2) / (2.0 * q_abs[..., :, None])
    q = torch.gather(candidates, -2, best[..., None].expand(best.shape[:-1] + (1, 4)))[..., 0, :]
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)
