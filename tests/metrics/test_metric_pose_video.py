import pickle

import numpy as np
import pytest
import torch
from _references import small_rotations

from rlwg.metrics import RotationError, TranslationError, VideoQuality
from rlwg.metrics.functional import rotation_error, translation_error, video_quality


def numpy_translation_errors(t_est, t_cmd):
    sq = ((t_est - t_cmd) ** 2).sum(-1)
    return sq.mean(1) + sq[:, -1]


def numpy_rotation_errors(R_est, R_cmd):
    M = R_est @ np.swapaxes(R_cmd, -1, -2)
    return np.arccos(np.clip((np.trace(M, axis1=-2, axis2=-1) - 1) / 2, -1, 1)).sum(1)


def trajectories(B=9, T=12, seed=0):
    g = torch.Generator().manual_seed(seed)
    t_cmd = torch.randn(B, T, 3, generator=g, dtype=torch.float64)
    t_est = t_cmd + 0.2 * torch.randn(B, T, 3, generator=g, dtype=torch.float64)
    R_cmd = small_rotations(B * T, 1.0, g).reshape(B, T, 3, 3)
    R_est = (small_rotations(B * T, 0.2, g).reshape(B, T, 3, 3)) @ R_cmd
    return t_est, t_cmd, R_est, R_cmd


def test_translation_error_mean_std_and_accumulation():
    t_est, t_cmd, _, _ = trajectories()
    ref = numpy_translation_errors(t_est.numpy(), t_cmd.numpy())
    metric = TranslationError(return_std=True)
    for sl in (slice(0, 2), slice(2, 7), slice(7, 9)):
        metric.update(t_est[sl], t_cmd[sl])
    out = metric.compute()
    assert out["mean"].item() == pytest.approx(ref.mean(), rel=1e-6)
    assert out["std"].item() == pytest.approx(ref.std(), rel=1e-5)
    assert translation_error(t_est, t_cmd).item() == pytest.approx(ref.mean(), rel=1e-12)
    np.testing.assert_allclose(translation_error(t_est, t_cmd, reduction="none").numpy(), ref, rtol=1e-12)
    plain = TranslationError()
    plain.update(t_est, t_cmd)
    assert plain.compute().ndim == 0 and plain.compute().item() == pytest.approx(ref.mean(), rel=1e-6)


def test_translation_error_scale_modes():
    t_est, t_cmd, _, _ = trajectories(B=4)
    scale = torch.full((4,), 3.0, dtype=torch.float64)
    metric = TranslationError(scale="evaluator")
    metric.update(t_est / 3.0, t_cmd, est_scale=scale)
    ref = numpy_translation_errors(t_est.numpy(), t_cmd.numpy())
    assert metric.compute().item() == pytest.approx(ref.mean(), rel=1e-6)
    lstsq = TranslationError(scale="lstsq")
    lstsq.update(t_cmd / 7.0, t_cmd)
    assert lstsq.compute().item() == pytest.approx(0.0, abs=1e-10)
    with pytest.raises(ValueError, match="scale must be one of"):
        TranslationError(scale="median")


def test_rotation_error_matches_numpy():
    _, _, R_est, R_cmd = trajectories(seed=1)
    ref = numpy_rotation_errors(R_est.numpy(), R_cmd.numpy())
    metric = RotationError(return_std=True)
    metric.update(R_est[:4], R_cmd[:4])
    metric.update(R_est[4:], R_cmd[4:])
    out = metric.compute()
    assert out["mean"].item() == pytest.approx(ref.mean(), rel=1e-6)
    assert out["std"].item() == pytest.approx(ref.std(), rel=1e-5)
    np.testing.assert_allclose(rotation_error(R_est, R_cmd, reduction="none").numpy(), ref, rtol=1e-9)


def test_video_quality_matches_numpy():
    g = torch.Generator().manual_seed(2)
    s_vis, s_mot = torch.rand(11, generator=g), torch.rand(11, generator=g)
    ref = 0.3 * s_vis.numpy().astype(np.float64) + 0.7 * s_mot.numpy().astype(np.float64)
    metric = VideoQuality(alpha=0.3, beta=0.7, return_std=True)
    metric.update(s_vis[:5], s_mot[:5])
    metric.update(s_vis[5:], s_mot[5:])
    out = metric.compute()
    assert out["mean"].item() == pytest.approx(ref.mean(), rel=1e-6)
    assert out["std"].item() == pytest.approx(ref.std(), rel=1e-5)
    assert video_quality(s_vis, s_mot).item() == pytest.approx(0.5 * (s_vis + s_mot).mean().item(), rel=1e-6)


def test_class_attributes_and_lower_is_better():
    for cls, hib in ((TranslationError, False), (RotationError, False), (VideoQuality, True)):
        assert cls.higher_is_better is hib
        assert cls.full_state_update is False
        assert cls.is_differentiable is True


def test_forward_is_differentiable():
    t_est, t_cmd, _, _ = trajectories(B=3)
    t_est.requires_grad_(True)
    batch_value = TranslationError()(t_est, t_cmd)
    batch_value.backward()
    # d/dt_est of mean_b (mean_t ||e||^2 + ||e_T||^2) = 2 e (1/T + [t = T]) / B
    e = (t_est - t_cmd).detach()
    weight = torch.full((12,), 1 / 12, dtype=torch.float64)
    weight[-1] += 1
    torch.testing.assert_close(t_est.grad, 2 * e * weight[None, :, None] / 3)


def test_reset_and_pickle():
    t_est, t_cmd, R_est, R_cmd = trajectories(B=4, seed=3)
    for metric, args in (
        (TranslationError(), (t_est, t_cmd)),
        (RotationError(), (R_est, R_cmd)),
        (VideoQuality(), (torch.rand(4), torch.rand(4))),
    ):
        metric.update(*args)
        clone = pickle.loads(pickle.dumps(metric))
        torch.testing.assert_close(clone.compute(), metric.compute())
        value = metric.compute()
        metric.reset()
        assert metric.count.item() == 0 and metric.total.item() == 0
        metric.update(*args)
        torch.testing.assert_close(metric.compute(), value)


def test_bad_inputs():
    t_est, t_cmd, R_est, R_cmd = trajectories(B=2)
    with pytest.raises(ValueError, match=r"\(B, T, 3\)"):
        TranslationError().update(t_est[..., :2], t_cmd[..., :2])
    with pytest.raises(ValueError, match="NaN or inf"):
        TranslationError().update(torch.full_like(t_est, float("nan")), t_cmd)
    with pytest.raises(ValueError, match="metric's state is on cpu"):
        TranslationError().update(t_est.to("meta"), t_cmd.to("meta"))
    with pytest.raises(ValueError, match="not proper rotations"):
        RotationError().update(2 * R_est, R_cmd)
    with pytest.raises(ValueError, match="not proper rotations"):
        RotationError().update(-R_est, R_cmd)  # det = -1
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        VideoQuality().update(torch.tensor([0.5, 1.5]), torch.tensor([0.5, 0.5]))
    with pytest.raises(ValueError, match="floating"):
        VideoQuality().update(torch.tensor([0, 1]), torch.tensor([0, 1]))
    with pytest.raises(ValueError, match="reduction"):
        video_quality(torch.rand(2), torch.rand(2), reduction="sum")
    with pytest.raises(ValueError, match="return_std"):
        VideoQuality(return_std="yes")
