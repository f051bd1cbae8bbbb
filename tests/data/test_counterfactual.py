"""Counterfactual actions against their geometric definitions."""

import math

import numpy as np
import pytest
import torch

from rlwg.data.counterfactual import COUNTERFACTUALS, mirror_actions, reverse_turns
from rlwg.data.synthetic import sample_trajectory
from rlwg.geometry import actions_to_poses

S = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))


def _actions(seed, n=12):
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(3, n, 6, generator=g, dtype=torch.float64) * 0.4
    a[..., 4] = a[..., 4].clamp(-1.2, 1.2)
    return a


def test_reflect_mode_is_conjugation_by_the_mirror():
    a = _actions(0)
    R, t = actions_to_poses(a)
    R_m, t_m = actions_to_poses(mirror_actions(a, "reflect"))
    torch.testing.assert_close(R_m, S @ R @ S)
    torch.testing.assert_close(t_m, t @ S)
    torch.testing.assert_close(mirror_actions(mirror_actions(a)), a)


def test_paper_mode_formula():
    a = _actions(1)
    m = mirror_actions(a, "paper")
    expected = a.clone()
    expected[..., [0, 4, 5]] *= -1
    torch.testing.assert_close(m, expected)
    # both modes agree on planar motion without pitch or roll
    planar = a.clone()
    planar[..., 3:5] = 0
    torch.testing.assert_close(mirror_actions(planar, "paper"), mirror_actions(planar, "reflect"))


def _chain_np(increments):
    """Compose body increments (R, t) from the identity, float64 NumPy."""
    R, t = np.eye(3), np.zeros(3)
    out = []
    for dR, dt in increments:
        R, t = R @ dR, R @ dt + t
        out.append((R, t))
    return out


def test_reverse_turns_negates_yaw_increments_and_sideways_steps():
    traj = sample_trajectory("walk", 4)
    a = traj.actions.double()
    rev = reverse_turns(a)
    R, t = actions_to_poses(torch.cat([torch.zeros(1, 6, dtype=torch.float64), a]))
    R_rev, t_rev = actions_to_poses(rev)
    # reference: body increments with yaw negated in their Euler form, lateral step negated
    incs = []
    for k in range(12):
        dR = R[k].numpy().T @ R[k + 1].numpy()
        dt = R[k].numpy().T @ (t[k + 1] - t[k]).numpy()
        roll, pitch = math.atan2(dR[1, 0], dR[1, 1]), math.atan2(-dR[1, 2], math.hypot(dR[1, 0], dR[1, 1]))
        yaw = math.atan2(dR[0, 2], dR[2, 2])
        cy, sy, cp, sp, cr, sr = (
            math.cos(-yaw),
            math.sin(-yaw),
            math.cos(pitch),
            math.sin(pitch),
            math.cos(roll),
            math.sin(roll),
        )
        Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
        Rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
        Rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
        incs.append((Ry @ Rx @ Rz, dt * np.array([-1.0, 1, 1])))
    for k, (Rk, tk) in enumerate(_chain_np(incs)):
        np.testing.assert_allclose(R_rev[k].numpy(), Rk, atol=1e-9)
        np.testing.assert_allclose(t_rev[k].numpy(), tk, atol=1e-9)
    torch.testing.assert_close(reverse_turns(rev), a)
    assert torch.sign(rev[-1, 5]) == -torch.sign(a[-1, 5])
    # speed is kept
    speed = lambda x: x[1:, :3].sub(x[:-1, :3]).norm(dim=-1)
    torch.testing.assert_close(speed(rev), speed(a))


def test_reverse_turns_equals_mirror_for_planar_motion():
    a = _actions(2)
    a[..., 1] = 0  # on the ground plane
    a[..., 3:5] = 0  # no roll or pitch
    torch.testing.assert_close(reverse_turns(a), mirror_actions(a))


def test_registry_and_errors():
    a = _actions(3)
    assert set(COUNTERFACTUALS) == {"mirror", "mirror_paper", "reverse_turns"}
    torch.testing.assert_close(COUNTERFACTUALS["mirror"](a), mirror_actions(a, "reflect"))
    torch.testing.assert_close(COUNTERFACTUALS["mirror_paper"](a), mirror_actions(a, "paper"))
    with pytest.raises(ValueError, match="mirror mode"):
        mirror_actions(a, "vertical")
    with pytest.raises(ValueError, match=r"\(\.\.\., 6\)"):
        mirror_actions(torch.zeros(4, 5))
    with pytest.raises(ValueError, match="sequence"):
        reverse_turns(torch.zeros(6))
