"""Torch SE(3): agreement with the numpy module, round trips, small/near-pi angles, gradients."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from drivepose.geometry import se3
from drivepose.geometry import se3_torch as st

DTYPES = [torch.float32, torch.float64]
TOL = {torch.float32: 2e-6, torch.float64: 1e-12}


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def rotvecs(rng, angles):
    axes = rng.normal(size=(len(angles), 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return axes * np.asarray(angles)[:, None]


ANGLES = [0.0, 1e-9, 1e-6, 1e-4, 5e-3, 0.01, 0.05, 0.1, 0.3, 1.0, 2.0, 3.0, np.pi - 1e-4, np.pi - 1e-7, np.pi]


def test_skew_vee(rng):
    v, w = torch.tensor(rng.normal(size=(5, 3))), torch.tensor(rng.normal(size=(5, 3)))
    torch.testing.assert_close((st.skew(v) @ w[..., None])[..., 0], torch.linalg.cross(v, w))
    torch.testing.assert_close(st.vee(st.skew(v)), v)


@pytest.mark.parametrize("dtype", DTYPES)
def test_so3_exp_matches_scipy(rng, dtype):
    phi = rotvecs(rng, ANGLES)
    R = st.so3_exp(torch.tensor(phi, dtype=dtype))
    assert R.dtype == dtype and R.shape == (len(ANGLES), 3, 3)
    np.testing.assert_allclose(R.double().numpy(), Rotation.from_rotvec(phi).as_matrix(), atol=TOL[dtype])


@pytest.mark.parametrize("dtype", DTYPES)
def test_so3_log_round_trip(rng, dtype):
    phi = rotvecs(rng, ANGLES)
    R = torch.tensor(Rotation.from_rotvec(phi).as_matrix(), dtype=dtype)
    back = st.so3_log(R).double().numpy()
    tol = 1e-11 if dtype == torch.float64 else 2e-6
    for i, angle in enumerate(ANGLES):
        if angle == np.pi:  # +axis and -axis are the same rotation
            np.testing.assert_allclose(np.abs(back[i]), np.abs(phi[i]), atol=tol * 10)
        elif angle >= np.pi - 1e-4 and dtype == torch.float32:
            # float32 cannot resolve the rotation better than ~1e-7 rad anywhere; near pi the axis is still good
            np.testing.assert_allclose(Rotation.from_rotvec(back[i]).as_matrix(), R[i].double().numpy(), atol=1e-6)
        else:
            np.testing.assert_allclose(back[i], phi[i], atol=tol, err_msg=f"angle {angle}")
    assert np.isfinite(back).all()


@pytest.mark.parametrize("dtype", DTYPES)
def test_se3_exp_log_match_numpy(rng, dtype):
    xi = np.concatenate([rng.normal(size=(len(ANGLES), 3)), rotvecs(rng, ANGLES)], axis=1)
    T_np = se3.exp(xi)
    T = st.se3_exp(torch.tensor(xi, dtype=dtype))
    np.testing.assert_allclose(T.double().numpy(), T_np, atol=TOL[dtype] * 4)
    back = st.se3_log(torch.tensor(T_np, dtype=dtype)).double().numpy()
    ok = np.array(ANGLES) < 3.0  # near pi rho is ill-conditioned; compare re-exponentiated transforms there
    np.testing.assert_allclose(back[ok], xi[ok], atol=1e-10 if dtype == torch.float64 else 5e-6)
    np.testing.assert_allclose(se3.exp(back), T_np, atol=1e-9 if dtype == torch.float64 else 1e-5)


def test_from_rotvec_translation_matches_numpy(rng):
    rv, t = rng.normal(size=(8, 3)), rng.normal(size=(8, 3))
    T = st.from_rotvec_translation(torch.tensor(rv), torch.tensor(t))
    np.testing.assert_allclose(T.numpy(), se3.from_rotvec_translation(rv, t), atol=1e-12)
    # broadcasting: one rotation, several translations
    assert st.from_rotvec_translation(torch.zeros(3), torch.zeros(4, 3)).shape == (4, 4, 4)


def test_make_inverse_transform_points(rng):
    T_np = se3.exp(rng.normal(size=(6, 6)))
    T = torch.tensor(T_np)
    torch.testing.assert_close(st.make(T[:, :3, :3], T[:, :3, 3]), T)
    torch.testing.assert_close(st.inverse(T).numpy(), se3.inverse(T_np))
    torch.testing.assert_close(st.inverse(T) @ T, torch.eye(4, dtype=T.dtype).expand(6, 4, 4), atol=1e-12, rtol=0)
    p = rng.normal(size=(6, 10, 3))
    np.testing.assert_allclose(st.transform_points(T, torch.tensor(p)).numpy(),
                               se3.transform_points(T_np, p), atol=1e-12)
    np.testing.assert_allclose(st.transform_points(T[0], torch.tensor(p[0])).numpy(),
                               se3.transform_points(T_np[0], p[0]), atol=1e-12)
    # one transform per point
    out = st.transform_points(T, torch.tensor(p[:, :1]))[:, 0]
    np.testing.assert_allclose(out.numpy(), np.stack([se3.transform_points(T_np[i], p[i, :1])[0] for i in range(6)]),
                               atol=1e-12)
    assert st.identity(2, 3, dtype=torch.float64).shape == (2, 3, 4, 4)


def test_quaternions_against_scipy(rng):
    R = Rotation.random(64, random_state=2)
    q_xyzw = R.as_quat()
    q_wxyz = torch.tensor(q_xyzw[:, [3, 0, 1, 2]])
    np.testing.assert_allclose(st.quat_wxyz_to_matrix(q_wxyz).numpy(), R.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(st.quat_wxyz_to_matrix(3.0 * q_wxyz).numpy(), R.as_matrix(), atol=1e-12)  # unnormalised
    q = st.matrix_to_quat_wxyz(torch.tensor(R.as_matrix())).numpy()
    assert (q[:, 0] >= 0).all()
    np.testing.assert_allclose(q, se3.to_quat_wxyz(se3.make(R.as_matrix(), np.zeros(3))), atol=1e-12)
    # each branch of Shepperd's method: identity and 180 degree turns about x, y, z
    for rv in ([0, 0, 0], [np.pi, 0, 0], [0, np.pi, 0], [0, 0, np.pi], [2.0, -1.0, 0.5]):
        Rm = Rotation.from_rotvec(rv).as_matrix()
        qq = st.matrix_to_quat_wxyz(torch.tensor(Rm))
        np.testing.assert_allclose(st.quat_wxyz_to_matrix(qq).numpy(), Rm, atol=1e-12)


@pytest.mark.parametrize("dtype", DTYPES)
def test_dtype_and_shape_follow_input(dtype):
    xi = torch.zeros(2, 3, 6, dtype=dtype)
    for out in (st.se3_exp(xi), st.from_rotvec_translation(xi[..., 3:], xi[..., :3]), st.so3_exp(xi[..., 3:])):
        assert out.dtype == dtype
    assert st.se3_exp(xi).shape == (2, 3, 4, 4)
    assert st.se3_log(st.se3_exp(xi)).shape == (2, 3, 6)
    assert st.matrix_to_quat_wxyz(st.so3_exp(xi[..., 3:])).shape == (2, 3, 4)
    assert st.se3_exp(torch.zeros(6, dtype=dtype)).shape == (4, 4)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu(rng):
    xi = torch.tensor(rng.normal(size=(32, 6)), dtype=torch.float32)
    T = st.se3_exp(xi.cuda())
    assert T.is_cuda
    torch.testing.assert_close(T.cpu(), st.se3_exp(xi), atol=1e-5, rtol=0)
    torch.testing.assert_close(st.se3_log(T).cpu(), st.se3_log(st.se3_exp(xi)), atol=1e-4, rtol=0)
    torch.testing.assert_close(st.matrix_to_quat_wxyz(T[:, :3, :3]).cpu(), st.matrix_to_quat_wxyz(T[:, :3, :3].cpu()))


# --- gradients -------------------------------------------------------------------------------------------------

def _points(n=4):
    return torch.tensor(np.random.default_rng(5).normal(size=(n, 3)), dtype=torch.float64)


@pytest.mark.parametrize("scale", [0.0, 1e-7, 3e-3, 0.7, 2.5])
def test_gradcheck_so3_exp(scale):
    phi = (torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64) * scale).requires_grad_()
    assert torch.autograd.gradcheck(st.so3_exp, (phi,))


@pytest.mark.parametrize("scale", [0.0, 1e-7, 0.7])
def test_gradcheck_se3_exp_and_rotvec(scale):
    xi = (torch.tensor([0.1, -0.2, 0.3, 0.3, -0.5, 0.8], dtype=torch.float64) * scale).requires_grad_()
    p = _points()
    assert torch.autograd.gradcheck(lambda x: st.transform_points(st.se3_exp(x), p), (xi,))
    assert torch.autograd.gradcheck(lambda x: st.transform_points(st.from_rotvec_translation(x[3:], x[:3]), p), (xi,))


@pytest.mark.parametrize("angle", [0.0, 1e-6, 0.5, 2.0, 3.0])
def test_gradcheck_logs(angle):
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    T = torch.tensor(se3.exp(np.r_[0.4, -0.1, 0.2, axis * angle])).requires_grad_()
    assert torch.autograd.gradcheck(st.so3_log, (T[:3, :3].detach().clone().requires_grad_(),))
    assert torch.autograd.gradcheck(st.se3_log, (T,))


def test_gradient_at_zero_is_the_generator():
    """d/dphi (R(phi) p) at phi = 0 is -[p]x; d/drho is I: exact values, not just finite."""
    p = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    for fn in (lambda x: st.transform_points(st.se3_exp(x), p[None])[0],
               lambda x: st.transform_points(st.from_rotvec_translation(x[3:], x[:3]), p[None])[0]):
        J = torch.autograd.functional.jacobian(fn, torch.zeros(6, dtype=torch.float64))
        torch.testing.assert_close(J[:, :3], torch.eye(3, dtype=torch.float64))
        torch.testing.assert_close(J[:, 3:], -st.skew(p))
    for dtype in DTYPES:
        phi = torch.zeros(3, dtype=dtype, requires_grad=True)
        st.so3_exp(phi).sum().backward()
        assert torch.isfinite(phi.grad).all()
        R = torch.eye(3, dtype=dtype, requires_grad=True)
        st.so3_log(R).sum().backward()
        assert torch.isfinite(R.grad).all()


def test_near_pi_log_has_finite_gradients():
    R = torch.tensor(Rotation.from_rotvec([np.pi, 0, 0]).as_matrix(), requires_grad=True)
    st.so3_log(R).square().sum().backward()
    assert torch.isfinite(R.grad).all()


@pytest.mark.parametrize("angle", [1e-3, 0.099, 0.101, 1.0])
def test_float32_gradients_agree_with_float64(angle):
    """Around the float32 switch-over (theta = 0.1) both branches give the same Jacobian."""
    xi = np.r_[0.1, -0.2, 0.3, np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8]) * angle]
    p = _points()

    def jac(dtype):
        fn = lambda x: st.transform_points(st.se3_exp(x), p.to(dtype))  # noqa: E731
        return torch.autograd.functional.jacobian(fn, torch.tensor(xi, dtype=dtype)).double()

    torch.testing.assert_close(jac(torch.float32), jac(torch.float64), atol=2e-5, rtol=1e-5)


def test_rotation_angle():
    rv = rotvecs(np.random.default_rng(2), [0.0, 1e-5, 0.5, 3.1])
    R = torch.tensor(Rotation.from_rotvec(rv).as_matrix())
    np.testing.assert_allclose(st.rotation_angle(R).numpy(), [0.0, 1e-5, 0.5, 3.1], atol=1e-12)
    np.testing.assert_allclose(st.rotation_angle(st.make(R, torch.zeros(4, 3, dtype=R.dtype))).numpy(),
                               [0.0, 1e-5, 0.5, 3.1], atol=1e-12)
