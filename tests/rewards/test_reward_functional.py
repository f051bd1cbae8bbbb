import math

import numpy as np
import pytest
import torch
from _references import intrinsics, numpy_dtri_ratio

from rlwg.geometry import euler_to_matrix
from rlwg.rewards import (
    dtri_pair_ratios,
    dtri_reward,
    rotation_reward,
    translation_reward,
    translation_scale,
    video_quality_reward,
)


def random_rotations(*shape, scale=1.0, generator=None):
    angles = (torch.rand(*shape, 3, generator=generator, dtype=torch.float64) * 2 - 1) * math.pi * scale
    return euler_to_matrix(angles[..., 0], angles[..., 1], angles[..., 2])


def numpy_translation_reward(t_est, t_cmd, s):
    e = s[:, None, None] * t_est - t_cmd
    sq = (e**2).sum(-1)
    return -(sq.mean(1) + sq[:, -1])


# ---- translation -------------------------------------------------------------------------------


@pytest.mark.parametrize("scale", ["none", "evaluator", "lstsq"])
def test_translation_matches_numpy(scale):
    g = torch.Generator().manual_seed(0)
    t_cmd = torch.randn(4, 12, 3, generator=g, dtype=torch.float64)
    t_est = 0.6 * t_cmd + 0.1 * torch.randn(4, 12, 3, generator=g, dtype=torch.float64)
    est_scale = torch.rand(4, generator=g, dtype=torch.float64) + 0.5
    r = translation_reward(t_est, t_cmd, scale=scale, est_scale=est_scale)
    a, b = t_est.numpy(), t_cmd.numpy()
    if scale == "none":
        s = np.ones(4)
    elif scale == "evaluator":
        s = est_scale.numpy()
    else:
        s = np.array(
            [np.linalg.lstsq(a[i].reshape(-1, 1), b[i].reshape(-1), rcond=None)[0][0] for i in range(4)]
        )
    np.testing.assert_allclose(r.numpy(), numpy_translation_reward(a, b, s), rtol=1e-12)
    np.testing.assert_allclose(translation_scale(t_est, t_cmd, scale=scale, est_scale=est_scale).numpy(), s)


def test_translation_scale_modes_recover_a_scaled_estimate():
    t_cmd = torch.randn(3, 12, 3, dtype=torch.float64)
    t_est = t_cmd / 2.5
    assert (translation_reward(t_est, t_cmd, scale="none") < 0).all()
    torch.testing.assert_close(
        translation_reward(t_est, t_cmd, scale="lstsq"), torch.zeros(3, dtype=torch.float64)
    )
    exact = translation_reward(
        t_est, t_cmd, scale="evaluator", est_scale=torch.full((3,), 2.5, dtype=torch.float64)
    )
    torch.testing.assert_close(exact, torch.zeros(3, dtype=torch.float64))
    # Without an evaluator scale the estimate is taken as metric.
    torch.testing.assert_close(
        translation_reward(t_est, t_cmd, scale="evaluator"), translation_reward(t_est, t_cmd, scale="none")
    )


def test_translation_known_value_and_final_frame_weight():
    t_cmd = torch.zeros(1, 4, 3)
    t_est = torch.zeros(1, 4, 3)
    t_est[0, -1, 0] = 2.0  # only the final frame is off, by 2 m: mean 4/4 + final 4
    assert translation_reward(t_est, t_cmd).item() == pytest.approx(-5.0)
    t_est = torch.zeros(1, 4, 3)
    t_est[0, 0, 1] = 2.0  # the first frame off by 2 m: mean only
    assert translation_reward(t_est, t_cmd).item() == pytest.approx(-1.0)


def test_lstsq_of_a_motionless_estimate_is_zero_scale():
    t_cmd = torch.randn(2, 5, 3)
    s = translation_scale(torch.zeros(2, 5, 3), t_cmd, scale="lstsq")
    assert torch.equal(s, torch.zeros(2))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"t_est": torch.zeros(2, 5, 3), "t_cmd": torch.zeros(2, 4, 3)}, "differ in shape"),
        ({"t_est": torch.zeros(2, 5), "t_cmd": torch.zeros(2, 5)}, r"\(B, T, 3\)"),
        ({"t_est": torch.zeros(2, 5, 3, dtype=torch.long), "t_cmd": torch.zeros(2, 5, 3)}, "floating"),
        ({"t_est": torch.zeros(2, 5, 3), "t_cmd": torch.zeros(2, 5, 3), "scale": "metric"}, "one of"),
        (
            {
                "t_est": torch.zeros(2, 5, 3),
                "t_cmd": torch.zeros(2, 5, 3),
                "scale": "evaluator",
                "est_scale": torch.ones(3),
            },
            r"\(B,\)",
        ),
    ],
)
def test_translation_bad_inputs(kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        translation_reward(**kwargs)


# ---- rotation ----------------------------------------------------------------------------------


def test_rotation_matches_numpy_arccos():
    g = torch.Generator().manual_seed(1)
    R_cmd = random_rotations(5, 12, generator=g)
    R_est = random_rotations(5, 12, scale=0.2, generator=g) @ R_cmd
    r = rotation_reward(R_est, R_cmd)
    M = R_est.numpy() @ np.swapaxes(R_cmd.numpy(), -1, -2)
    angles = np.arccos(np.clip((np.trace(M, axis1=-2, axis2=-1) - 1) / 2, -1, 1))
    np.testing.assert_allclose(r.numpy(), -angles.sum(1), rtol=1e-9, atol=1e-9)


def test_rotation_known_angles():
    theta = torch.tensor([0.1, 0.2, 0.3])
    zero = torch.zeros(3)
    R_est = euler_to_matrix(zero, zero, theta)[None]  # yaw errors of 0.1, 0.2, 0.3 rad
    R_cmd = torch.eye(3).expand(1, 3, 3, 3)
    assert rotation_reward(R_est, R_cmd).item() == pytest.approx(-0.6, abs=1e-6)
    assert rotation_reward(R_cmd.clone(), R_cmd).item() == pytest.approx(0.0, abs=1e-7)


def test_rotation_bad_inputs():
    with pytest.raises(ValueError, match=r"\(B, T, 3, 3\)"):
        rotation_reward(torch.zeros(2, 3, 3), torch.zeros(2, 3, 3))


# ---- DTRI --------------------------------------------------------------------------------------


def test_dtri_matches_per_pixel_numpy_loop():
    g = torch.Generator().manual_seed(2)
    B, T, H, W = 2, 4, 9, 11
    K = intrinsics(H, W)
    depth = 2.0 + torch.rand(B, T, H, W, generator=g, dtype=torch.float64)
    depth[0, 1, 2, 3] = float("nan")
    depth[1, 2, :2] = 0.0
    R_rel = random_rotations(B, T - 1, scale=0.02, generator=g)
    t_rel = 0.05 * torch.randn(B, T - 1, 3, generator=g, dtype=torch.float64)
    ratios = dtri_pair_ratios(depth, R_rel, t_rel, K, gamma=0.1)
    ref = np.array(
        [
            [
                numpy_dtri_ratio(
                    depth[b, p].numpy(),
                    depth[b, p + 1].numpy(),
                    R_rel[b, p].numpy(),
                    t_rel[b, p].numpy(),
                    K.numpy(),
                    K.numpy(),
                    0.1,
                    1e-3,
                )  # fmt: skip
                for p in range(T - 1)
            ]
            for b in range(B)
        ]
    )
    np.testing.assert_allclose(ratios.numpy(), ref, rtol=1e-12)
    np.testing.assert_allclose(
        dtri_reward(depth, R_rel, t_rel, K, gamma=0.1).numpy(), ref.mean(1), rtol=1e-12
    )


def test_dtri_sideways_plane_known_counts():
    # A fronto-parallel plane at 4 m, the camera stepping sideways so that it shifts by exactly 2 px.
    H, W = 8, 10
    K = intrinsics(H, W)
    fx = K[0, 0].item()
    depth = torch.full((1, 3, H, W), 4.0, dtype=torch.float64)
    R_rel = torch.eye(3, dtype=torch.float64).expand(1, 2, 3, 3)
    t_rel = torch.tensor([2 * 4.0 / fx, 0.0, 0.0], dtype=torch.float64).expand(1, 2, 3)
    torch.testing.assert_close(
        dtri_pair_ratios(depth, R_rel, t_rel, K), torch.ones(1, 2, dtype=torch.float64)
    )
    depth[0, 2] = 4.5  # the last frame's plane is off by 12.5 %: that pair has no inlier
    torch.testing.assert_close(dtri_reward(depth, R_rel, t_rel, K), torch.tensor([0.5], dtype=torch.float64))
    depth[0, 1] = float("nan")  # no valid pixel in either pair: no evidence, NaN (an invalid rollout)
    assert torch.isnan(dtri_pair_ratios(depth, R_rel, t_rel, K)).all()
    assert torch.isnan(dtri_reward(depth, R_rel, t_rel, K)).all()


def test_dtri_accepts_shared_and_per_frame_intrinsics():
    g = torch.Generator().manual_seed(3)
    B, T, H, W = 2, 3, 6, 7
    K = intrinsics(H, W)
    depth = 3.0 + torch.rand(B, T, H, W, generator=g, dtype=torch.float64)
    R_rel = random_rotations(B, T - 1, scale=0.01, generator=g)
    t_rel = 0.02 * torch.randn(B, T - 1, 3, generator=g, dtype=torch.float64)
    shared = dtri_reward(depth, R_rel, t_rel, K, gamma=0.05)
    torch.testing.assert_close(dtri_reward(depth, R_rel, t_rel, K.expand(B, 3, 3), gamma=0.05), shared)
    torch.testing.assert_close(dtri_reward(depth, R_rel, t_rel, K.expand(B, T, 3, 3), gamma=0.05), shared)


@pytest.mark.parametrize(
    ("depth", "R", "t", "K", "kw", "match"),
    [
        (torch.ones(2, 1, 4, 4), torch.zeros(2, 0, 3, 3), torch.zeros(2, 0, 3), torch.eye(3), {}, "T >= 2"),
        (torch.ones(2, 3, 4, 4), torch.zeros(2, 3, 3, 3), torch.zeros(2, 3, 3), torch.eye(3), {}, "R_rel"),
        (torch.ones(2, 3, 4, 4), torch.zeros(2, 2, 3, 3), torch.zeros(2, 2, 3), torch.eye(4), {}, "K must"),
        (
            torch.ones(2, 3, 4, 4),
            torch.zeros(2, 2, 3, 3),
            torch.zeros(2, 2, 3),
            torch.eye(3),
            {"gamma": 0},
            "gamma",
        ),
        (
            torch.ones(2, 3, 4, 4),
            torch.zeros(2, 2, 3, 3),
            torch.zeros(2, 2, 3),
            torch.eye(3),
            {"sampling": "cubic"},
            "sampling",
        ),  # fmt: skip
    ],
)
def test_dtri_bad_inputs(depth, R, t, K, kw, match):
    with pytest.raises(ValueError, match=match):
        dtri_reward(depth, R, t, K, **kw)


# ---- video quality -----------------------------------------------------------------------------


def test_video_quality():
    s_vis, s_mot = torch.tensor([0.2, 0.9]), torch.tensor([0.6, 0.1])
    torch.testing.assert_close(video_quality_reward(s_vis, s_mot), torch.tensor([0.4, 0.5]))
    torch.testing.assert_close(video_quality_reward(s_vis, s_mot, alpha=1.0, beta=0.0), s_vis)
    with pytest.raises(ValueError, match=">= 0"):
        video_quality_reward(s_vis, s_mot, alpha=-0.5, beta=1.5)
    with pytest.raises(ValueError, match=r"\(B,\)"):
        video_quality_reward(s_vis, s_mot[:1])
