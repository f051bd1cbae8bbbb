"""Shared converter pieces against independent references: quaternions (Rodrigues), resizing + K (a
projected dot found again in the resized image), frame-rate grid, windows over gaps, splits."""

import numpy as np
import pytest
import torch

from rlwg.data.convert.common import (
    ConversionError,
    Options,
    check_rigid,
    nearest,
    resize_to,
    rotations_from_quaternions,
    split_windows,
    subsample,
    windows,
)
from rlwg.geometry import quaternion_to_matrix


def _rodrigues(axis, angle):
    n = np.asarray(axis, float) / np.linalg.norm(axis)
    N = np.array([[0, -n[2], n[1]], [n[2], 0, -n[0]], [-n[1], n[0], 0]])
    return np.eye(3) + np.sin(angle) * N + (1 - np.cos(angle)) * N @ N


def test_quaternion_to_matrix_matches_rodrigues_and_sign():
    rng = np.random.default_rng(0)
    for _ in range(20):
        axis, angle = rng.normal(size=3), rng.uniform(-np.pi, np.pi)
        n = axis / np.linalg.norm(axis)
        q = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * n])
        R = quaternion_to_matrix(torch.from_numpy(q)).numpy()
        np.testing.assert_allclose(R, _rodrigues(axis, angle), atol=1e-12)
        np.testing.assert_allclose(quaternion_to_matrix(torch.from_numpy(-q)).numpy(), R, atol=1e-12)


def test_quaternion_rows_are_checked_by_row():
    q = np.array([[1.0, 0, 0, 0], [0.9, 0.1, 0, 0], [np.nan, 0, 0, 1]])
    with pytest.raises(
        ConversionError, match=r"poses.txt: row 2: .*not a finite unit quaternion.*2 such rows"
    ):
        rotations_from_quaternions(q, "poses.txt")


def test_rigid_transform_checks():
    T = np.eye(4)
    T[0, 1] = 0.2
    with pytest.raises(ConversionError, match="calib.yaml: the rotation part is not orthonormal"):
        check_rigid(T, "calib.yaml")
    T = np.eye(4)
    T[1, 3] = np.inf
    with pytest.raises(ConversionError, match="NaN or inf"):
        check_rigid(T, "calib.yaml")


@pytest.mark.parametrize("size", [(64, 64), (24, 32), (50, 20)])
def test_resize_keeps_the_projection_of_a_point(size):
    """Draw a dot where K projects a 3D point, resize + crop, find the dot: it sits where K' projects it."""
    h, w = 240, 320
    K = np.array([[250.0, 0, 161.3], [0, 245.0, 118.7], [0, 0, 1]])
    X = np.array([0.05, -0.04, 2.0])  # near the centre, inside every crop
    u, v = (K @ X)[:2] / X[2]
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    img = 255 * np.exp(
        -((jj - u) ** 2 + (ii - v) ** 2) / (2 * 12.0**2)
    )  # a wide blob: resampling keeps its centre
    img = np.repeat(img[..., None], 3, -1).astype(np.float32)
    small, K2 = resize_to(img, K, size)
    assert small.shape[:2] == size
    u2, v2 = (K2 @ X)[:2] / X[2]
    g = small[..., 0].astype(np.float64)
    jj, ii = np.meshgrid(np.arange(size[1]), np.arange(size[0]))
    # centroid over a neighbourhood of the expected position (the blob may be cut by the crop elsewhere)
    near = (np.abs(jj - u2) < 6) & (np.abs(ii - v2) < 6)
    cu, cv = (g * jj)[near].sum() / g[near].sum(), (g * ii)[near].sum() / g[near].sum()
    assert abs(cu - u2) < 0.15 and abs(cv - v2) < 0.15, (cu, u2, cv, v2)
    assert K2[0, 1] == 0 and K2[2].tolist() == [0, 0, 1]


def test_subsample_grid_and_nearest():
    ts = np.arange(0, 10, 0.1) + 100.0  # 10 Hz
    kept = subsample(ts, 4.0)
    dt = np.diff(ts[kept])
    assert abs(dt.mean() - 0.25) < 0.01 and dt.min() >= 0.2 - 1e-9 and dt.max() <= 0.3 + 1e-9
    np.testing.assert_array_equal(subsample(ts, None), np.arange(100))
    pick, ok = nearest(np.array([0.0, 1.0, 2.0]), np.array([-0.3, 0.4, 0.6, 2.04, 5.0]), 0.05)
    assert pick.tolist() == [0, 0, 1, 2, 2] and ok.tolist() == [False, False, False, True, False]


def test_windows_do_not_span_gaps():
    ts = np.concatenate([np.arange(30) * 0.1, 10 + np.arange(20) * 0.1])
    wins = windows(ts, np.arange(50), 13)
    assert [w[0] for w in wins] == [0, 13, 30]
    for w in wins:
        assert np.diff(ts[w]).max() < 0.15


def test_splits_share_no_frames_and_caps_are_seeded():
    opts = Options(eval_fraction=0.2, max_sequences=5, max_eval_sequences=3, seed=1)
    parts = split_windows(40, opts)
    assert len(parts["train"]) == 5 and len(parts["eval"]) == 3
    assert max(parts["train"]) < min(parts["eval"]) - 1  # a window of gap between the splits
    assert parts == split_windows(40, opts)
    assert parts != split_windows(
        40, Options(eval_fraction=0.2, max_sequences=5, max_eval_sequences=3, seed=2)
    )
    assert split_windows(2, opts)["eval"] == []
