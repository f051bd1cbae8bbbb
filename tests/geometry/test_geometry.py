"""rlwg.geometry against float64 NumPy references and exact identities."""

import math

import numpy as np
import pytest
import torch

from rlwg.geometry import (
    actions_to_poses,
    align_scale_lstsq,
    backproject,
    compose,
    consecutive_relative_poses,
    euler_to_matrix,
    invert,
    matrix_to_euler,
    poses_to_actions,
    project,
    relative_pose,
    umeyama,
)


def _np_rot(axis: str, a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _random_actions(n: int, gen: torch.Generator, max_pitch: float = 1.4) -> torch.Tensor:
    a = torch.empty(n, 6, dtype=torch.float64)
    a[:, :3] = torch.randn(n, 3, generator=gen, dtype=torch.float64) * 2
    a[:, 3] = (torch.rand(n, generator=gen, dtype=torch.float64) * 2 - 1) * 3.1
    a[:, 4] = (torch.rand(n, generator=gen, dtype=torch.float64) * 2 - 1) * max_pitch
    a[:, 5] = (torch.rand(n, generator=gen, dtype=torch.float64) * 2 - 1) * 3.1
    return a


def _random_rotations(n: int, gen: torch.Generator) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(n, 3, 3, generator=gen, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1)).unsqueeze(-2)
    return q * torch.sign(torch.linalg.det(q))[:, None, None]


def test_euler_matches_product_of_elementary_rotations():
    gen = torch.Generator().manual_seed(1)
    a = _random_actions(50, gen)
    R = euler_to_matrix(a[:, 3], a[:, 4], a[:, 5]).numpy()
    for i in range(50):
        roll, pitch, yaw = a[i, 3:].tolist()
        ref = _np_rot("y", yaw) @ _np_rot("x", pitch) @ _np_rot("z", roll)
        np.testing.assert_allclose(R[i], ref, atol=1e-12)


def test_actions_poses_round_trip():
    gen = torch.Generator().manual_seed(2)
    a = _random_actions(500, gen).reshape(10, 50, 6)
    R, t = actions_to_poses(a)
    assert R.shape == (10, 50, 3, 3) and t.shape == (10, 50, 3)
    np.testing.assert_allclose(poses_to_actions(R, t).numpy(), a.numpy(), atol=1e-10)
    # and matrix -> euler -> matrix for arbitrary rotations
    Rr = _random_rotations(200, gen)
    roll, pitch, yaw = matrix_to_euler(Rr)
    np.testing.assert_allclose(euler_to_matrix(roll, pitch, yaw).numpy(), Rr.numpy(), atol=1e-10)


def test_round_trip_float32_and_gradients():
    gen = torch.Generator().manual_seed(3)
    a = _random_actions(64, gen, max_pitch=1.0).float().requires_grad_(True)
    back = poses_to_actions(*actions_to_poses(a))
    torch.testing.assert_close(back, a, atol=1e-5, rtol=0)
    back.sum().backward()
    torch.testing.assert_close(a.grad, torch.ones_like(a), atol=1e-3, rtol=0)


def test_single_axis_signs():
    # positive yaw about the down axis turns the forward axis towards +x (the camera's right)
    R, _ = actions_to_poses(torch.tensor([0.0, 0, 0, 0, 0, 0.3]))
    fwd = R @ torch.tensor([0.0, 0, 1])
    assert fwd[0] > 0 and abs(fwd[1]) < 1e-7


def test_compose_invert_relative_identities():
    gen = torch.Generator().manual_seed(4)
    R1, R2, R3 = _random_rotations(30, gen), _random_rotations(30, gen), _random_rotations(30, gen)
    t1, t2, t3 = (torch.randn(30, 3, generator=gen, dtype=torch.float64) for _ in range(3))
    X = torch.randn(30, 3, generator=gen, dtype=torch.float64)
    # composition applies T2 first
    Rc, tc = compose(R1, t1, R2, t2)
    ref = np.einsum("nij,nj->ni", R1.numpy(), np.einsum("nij,nj->ni", R2.numpy(), X.numpy()) + t2.numpy())
    np.testing.assert_allclose(np.einsum("nij,nj->ni", Rc.numpy(), X.numpy()) + tc.numpy(), ref + t1.numpy())
    # T T^-1 = identity
    Ri, ti = compose(R1, t1, *invert(R1, t1))
    np.testing.assert_allclose(Ri.numpy(), np.broadcast_to(np.eye(3), (30, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(ti.numpy(), 0, atol=1e-12)
    # associativity
    Ra, ta = compose(*compose(R1, t1, R2, t2), R3, t3)
    Rb, tb = compose(R1, t1, *compose(R2, t2, R3, t3))
    np.testing.assert_allclose(Ra.numpy(), Rb.numpy(), atol=1e-12)
    np.testing.assert_allclose(ta.numpy(), tb.numpy(), atol=1e-12)
    # relative(s -> d) carries a camera-s point to the same world point seen from camera d
    Rr, tr = relative_pose(R1, t1, R2, t2)
    Xd = np.einsum("nij,nj->ni", Rr.numpy(), X.numpy()) + tr.numpy()
    world_from_s = np.einsum("nij,nj->ni", R1.numpy(), X.numpy()) + t1.numpy()
    world_from_d = np.einsum("nij,nj->ni", R2.numpy(), Xd) + t2.numpy()
    np.testing.assert_allclose(world_from_d, world_from_s, atol=1e-12)
    # chaining relative poses: (s -> m) then (m -> d) equals (s -> d)
    Rsd, tsd = compose(*relative_pose(R2, t2, R3, t3), *relative_pose(R1, t1, R2, t2))
    Rref, tref = relative_pose(R1, t1, R3, t3)
    np.testing.assert_allclose(Rsd.numpy(), Rref.numpy(), atol=1e-12)
    np.testing.assert_allclose(tsd.numpy(), tref.numpy(), atol=1e-12)


def test_consecutive_relative_poses_chain_back_to_poses():
    gen = torch.Generator().manual_seed(5)
    R, t = actions_to_poses(_random_actions(2 * 13, gen).reshape(2, 13, 6))
    R = R @ R[:, :1].transpose(-1, -2)
    t = t - (R @ t[:, :1].unsqueeze(-1)).squeeze(-1)  # any frame-0 pose; the chain is what is tested
    R_rel, t_rel = consecutive_relative_poses(R, t)
    assert R_rel.shape == (2, 12, 3, 3) and t_rel.shape == (2, 12, 3)
    # T_{k+1} = T_k @ (X_{k+1} = R_rel X_k + t_rel)^-1
    Rk, tk = R[:, 0], t[:, 0]
    for k in range(12):
        Rk, tk = compose(Rk, tk, *invert(R_rel[:, k], t_rel[:, k]))
        np.testing.assert_allclose(Rk.numpy(), R[:, k + 1].numpy(), atol=1e-10)
        np.testing.assert_allclose(tk.numpy(), t[:, k + 1].numpy(), atol=1e-10)


def test_backproject_project_round_trip_and_reference():
    gen = torch.Generator().manual_seed(6)
    K = torch.tensor(
        [[[50.0, 0, 15.5], [0, 45.0, 11.5], [0, 0, 1]], [[30.0, 0, 16.0], [0, 30.0, 12.0], [0, 0, 1]]]
    )
    depth = torch.rand(2, 24, 32, generator=gen) * 10 + 0.5
    P = backproject(depth, K)
    assert P.shape == (2, 24, 32, 3)
    i, j = 7, 21
    ref = np.array(
        [(j - 15.5) / 50 * depth[0, i, j].item(), (i - 11.5) / 45 * depth[0, i, j].item(), depth[0, i, j]]
    )
    np.testing.assert_allclose(P[0, i, j].numpy(), ref, rtol=1e-6)
    uv, z = project(P, K)
    v, u = torch.meshgrid(torch.arange(24.0), torch.arange(32.0), indexing="ij")
    torch.testing.assert_close(uv, torch.stack([u, v], -1).expand(2, 24, 32, 2), atol=1e-4, rtol=0)
    torch.testing.assert_close(z, depth)
    # one K for a flat list of points
    uv1, _ = project(torch.tensor([[1.0, -2.0, 4.0]]), K[0])
    torch.testing.assert_close(uv1, torch.tensor([[50 * 0.25 + 15.5, 45 * -0.5 + 11.5]]))


def test_scale_alignment_recovers_known_scale():
    gen = torch.Generator().manual_seed(7)
    t_cmd = torch.randn(4, 12, 3, generator=gen, dtype=torch.float64)
    scales = torch.tensor([0.5, 2.0, 3.3, 10.0], dtype=torch.float64)
    t_est = t_cmd / scales[:, None, None]
    np.testing.assert_allclose(align_scale_lstsq(t_est, t_cmd).numpy(), scales.numpy(), rtol=1e-12)
    # with noise it is the least-squares optimum: the derivative of the residual vanishes
    t_noisy = t_est + 0.1 * torch.randn(t_est.shape, generator=gen, dtype=torch.float64)
    s = align_scale_lstsq(t_noisy, t_cmd)
    grad = ((s[:, None, None] * t_noisy - t_cmd) * t_noisy).sum(dim=(-1, -2))
    np.testing.assert_allclose(grad.numpy(), 0, atol=1e-10)
    assert align_scale_lstsq(torch.zeros(12, 3), torch.ones(12, 3)).item() == 0.0


def test_umeyama_recovers_similarity():
    gen = torch.Generator().manual_seed(8)
    src = torch.randn(5, 20, 3, generator=gen, dtype=torch.float64)
    R_true = _random_rotations(5, gen)
    s_true = torch.tensor([0.3, 1.0, 2.5, 7.0, 1.2], dtype=torch.float64)
    t_true = torch.randn(5, 3, generator=gen, dtype=torch.float64)
    dst = s_true[:, None, None] * torch.einsum("nij,nkj->nki", R_true, src) + t_true[:, None]
    s, R, t = umeyama(src, dst)
    np.testing.assert_allclose(s.numpy(), s_true.numpy(), rtol=1e-10)
    np.testing.assert_allclose(R.numpy(), R_true.numpy(), atol=1e-10)
    np.testing.assert_allclose(t.numpy(), t_true.numpy(), atol=1e-10)
    s1, R1, t1 = umeyama(src, torch.einsum("nij,nkj->nki", R_true, src) + t_true[:, None], with_scale=False)
    np.testing.assert_allclose(s1.numpy(), 1.0)
    np.testing.assert_allclose(R1.numpy(), R_true.numpy(), atol=1e-10)
    # a reflected target still yields a proper rotation
    _, Rm, _ = umeyama(src, src * torch.tensor([-1.0, 1, 1], dtype=torch.float64))
    np.testing.assert_allclose(torch.linalg.det(Rm).numpy(), 1.0, atol=1e-10)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match=r"\(\.\.\., 6\)"):
        actions_to_poses(torch.zeros(3, 5))
    with pytest.raises(ValueError, match="3, 3"):
        matrix_to_euler(torch.zeros(3, 2, 3))
    with pytest.raises(ValueError, match="two frames"):
        consecutive_relative_poses(torch.eye(3)[None], torch.zeros(1, 3))
    with pytest.raises(ValueError, match="share a shape"):
        align_scale_lstsq(torch.zeros(4, 3), torch.zeros(5, 3))
    with pytest.raises(ValueError, match="at least 3"):
        umeyama(torch.zeros(2, 3), torch.zeros(2, 3))


def test_rotvec_to_matrix_is_the_matrix_exponential():
    """Rodrigues against torch.linalg.matrix_exp of the skew matrix (float64), from 0 through the small-angle
    branch's edge to pi; float32 within rounding; a rotation; its axis is fixed and its angle is |w|."""
    from rlwg.geometry import rotvec_to_matrix

    def skew(v):  # [v]x, with skew(v) @ u = v x u
        S = torch.zeros(*v.shape[:-1], 3, 3, dtype=v.dtype)
        S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
        return S - S.transpose(-1, -2)

    g = torch.Generator().manual_seed(0)
    axis = torch.nn.functional.normalize(torch.randn(8, 3, generator=g, dtype=torch.float64), dim=-1)
    angles = torch.tensor([0.0, 1e-9, 9e-5, 1.1e-4, 1e-3, 0.1, 1.0, math.pi], dtype=torch.float64)
    w = axis * angles[:, None]  # (8, 3)
    R = rotvec_to_matrix(w)
    assert torch.allclose(R, torch.linalg.matrix_exp(skew(w)), atol=1e-13, rtol=0)
    assert torch.allclose(
        R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(8, 3, 3), atol=1e-13
    )
    assert torch.allclose((R @ axis[..., None])[..., 0], axis, atol=1e-13)  # the axis is fixed
    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    assert torch.allclose(torch.acos(cos)[4:], angles[4:], atol=1e-9)
    R32 = rotvec_to_matrix(w.float())
    assert R32.dtype == torch.float32 and (R32.double() - R).abs().max() < 1e-6
    with pytest.raises(ValueError, match=r"w must have shape \(\.\.\., 3\)"):
        rotvec_to_matrix(torch.zeros(4, 4))
