"""The synthetic renderer against an independent float64 ray caster, exact mirror symmetry and DTRI."""

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from rlwg.data.counterfactual import mirror_actions
from rlwg.data.synthetic import FAMILIES, Scene, default_intrinsics, render, sample_trajectory
from rlwg.geometry import actions_to_poses, consecutive_relative_poses, euler_to_matrix


def _reference_depth(scene: Scene, R: np.ndarray, t: np.ndarray, K: np.ndarray, H: int, W: int) -> np.ndarray:
    """Naive float64 ray caster: one primitive at a time, z-depth of the nearest hit (inf for sky)."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    c, s = math.cos(scene.layout_yaw), math.sin(scene.layout_yaw)
    Ry = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    d = d_cam @ (Ry.T @ R).T  # (H, W, 3) layout frame, unit camera z
    o = Ry.T @ t
    best = np.full((H, W), np.inf)
    h = scene.ground_y

    def keep(s_hit, ok):
        np.copyto(best, np.minimum(best, np.where(ok & (s_hit > 1e-4), s_hit, np.inf)))

    with np.errstate(all="ignore"):
        keep((h - o[1]) / d[..., 1], d[..., 1] > 0)
        for ctr, half in zip(scene.box_center.double().numpy(), scene.box_half.double().numpy()):
            t0, t1 = (ctr - half - o) / d, (ctr + half - o) / d
            near, far = np.minimum(t0, t1).max(-1), np.maximum(t0, t1).min(-1)
            keep(near, far >= near)
        for ctr, r, top in zip(
            scene.cyl_center.double().numpy(), scene.cyl_radius.double().numpy(), scene.cyl_top
        ):
            ox, oz = o[0] - ctr[0], o[2] - ctr[2]
            a = d[..., 0] ** 2 + d[..., 2] ** 2
            b = d[..., 0] * ox + d[..., 2] * oz
            disc = b * b - a * (ox * ox + oz * oz - r * r)
            s_hit = (-b - np.sqrt(disc)) / a
            y = o[1] + s_hit * d[..., 1]
            keep(s_hit, (disc > 0) & (y >= float(top)) & (y <= h))
        for ctr, r in zip(scene.sph_center.double().numpy(), scene.sph_radius.double().numpy()):
            oc = o - ctr
            a = (d * d).sum(-1)
            b = d @ oc
            cc = oc @ oc - r * r
            disc = b * b - a * cc
            keep((-b - np.sqrt(disc)) / a, (disc > 0) & (cc > 0))
    return best


def _scene_and_path(seed: int, family: str, style: str = "walk"):
    traj = sample_trajectory(style, seed)
    path = torch.cat([traj.ground_path, traj.ground_path * torch.tensor([-1.0, 1.0])])
    return Scene.sample(seed, family, camera_height=traj.camera_height, keep_clear=path), traj


@pytest.mark.parametrize("family", FAMILIES)
def test_depth_matches_float64_reference_caster(family):
    scene, traj = _scene_and_path(11, family)
    H, W = 40, 56
    K = default_intrinsics(H, W, 80.0)
    frames = [0, 7, 12]
    _, depth = render(scene, traj.R[frames], traj.t[frames], K, H, W)
    for k, f in enumerate(frames):
        ref = _reference_depth(
            scene, traj.R[f].double().numpy(), traj.t[f].double().numpy(), K.double().numpy(), H, W
        )
        got = depth[k].double().numpy()
        same_hit = np.isfinite(ref) == np.isfinite(got)
        assert same_hit.mean() > 0.995  # only silhouette pixels may flip between float32 and float64
        both = np.isfinite(ref) & np.isfinite(got)
        rel = np.abs(got[both] - ref[both]) / ref[both]
        assert np.quantile(rel, 0.99) < 1e-4 and both.mean() > 0.3


def test_known_geometry_exact_depth():
    """A wall 5.5 m ahead, the ground below and sky above: closed-form z-depths."""
    base = Scene.sample(0, "campus", camera_height=1.2)
    empty = torch.zeros(0, 3)
    scene = replace(
        base,
        layout_yaw=0.0,
        box_center=torch.tensor([[0.0, 0.2, 6.0]]),
        box_half=torch.tensor([[1.5, 1.0, 0.5]]),
        box_mat=torch.zeros(1, dtype=torch.int64),
        cyl_center=empty,
        cyl_radius=torch.zeros(0),
        cyl_top=torch.zeros(0),
        cyl_mat=torch.zeros(0, dtype=torch.int64),
        sph_center=empty,
        sph_radius=torch.zeros(0),
        sph_mat=torch.zeros(0, dtype=torch.int64),
    )
    H = W = 64
    K = default_intrinsics(H, W)
    rgb, depth = render(scene, torch.eye(3), torch.zeros(3), K, H, W)
    f, c = K[0, 0].item(), K[0, 2].item()
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    X, Y = (u - c) / f * 5.5, (v - c) / f * 5.5
    wall = (np.abs(X) < 1.45) & (Y > -0.75) & (Y < 1.15)
    np.testing.assert_allclose(depth.numpy()[wall], 5.5, rtol=1e-6)
    ground = (v > c) & (np.abs(X) > 1.6) & (Y > 0)
    np.testing.assert_allclose(depth.numpy()[ground], (f * 1.2 / (v - c))[ground], rtol=1e-5)
    sky = (v < c) & ~((np.abs(X) < 1.55) & (Y > -0.85))
    assert np.isinf(depth.numpy()[sky]).all()
    assert rgb.shape == (3, H, W) and rgb.min() >= 0 and rgb.max() <= 1


@pytest.mark.parametrize("seed,ssaa", [(0, 1), (1, 1), (2, 1), (3, 1), (4, 2), (5, 3)])
def test_reflected_scene_along_mirrored_actions_is_flipped_video(seed, ssaa):
    family = FAMILIES[seed % len(FAMILIES)]
    scene, traj = _scene_and_path(seed, family, "walk" if seed % 2 else "robot")
    H, W = (36, 52) if ssaa == 1 else (20, 28)
    K = default_intrinsics(H, W)  # cx = (W - 1) / 2
    frames = slice(0, None, 2) if ssaa == 1 else slice(0, None, 4)
    R_m, t_m = actions_to_poses(torch.cat([torch.zeros(1, 6), mirror_actions(traj.actions, "reflect")]))
    rgb, depth = render(scene, traj.R[frames], traj.t[frames], K, H, W, ssaa=ssaa)
    rgb_m, depth_m = render(scene.reflected(), R_m[frames], t_m[frames], K, H, W, ssaa=ssaa)
    assert (rgb_m - rgb.flip(-1)).abs().max() < 1e-4
    assert torch.equal(torch.isinf(depth_m), torch.isinf(depth.flip(-1)))
    finite = torch.isfinite(depth)
    assert torch.allclose(depth_m.flip(-1)[finite], depth[finite], rtol=1e-5)
    # and the mirror is not trivially satisfied: the video itself is not left-right symmetric
    assert (rgb - rgb.flip(-1)).abs().mean() > 0.02


def test_reflected_twice_is_the_scene():
    scene, traj = _scene_and_path(3, "park")
    K = default_intrinsics(24, 24)
    a, _ = render(scene, traj.R[:3], traj.t[:3], K, 24, 24)
    b, _ = render(scene.reflected().reflected(), traj.R[:3], traj.t[:3], K, 24, 24)
    assert torch.equal(a, b)


def _dtri_bilinear(Ds, Dt, R, t, K, gamma=0.03):
    """Naive float64 DTRI with bilinear sampling of the target depth (four valid, consistent taps)."""
    H, W = Ds.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    with np.errstate(all="ignore"):
        P = np.stack([(u - K[0, 2]) / K[0, 0] * Ds, (v - K[1, 2]) / K[1, 1] * Ds, Ds], -1)
        Q = P @ R.T + t
        z = Q[..., 2]
        up, vp = K[0, 0] * Q[..., 0] / z + K[0, 2], K[1, 1] * Q[..., 1] / z + K[1, 2]
    j0, i0 = np.floor(up), np.floor(vp)
    ok = np.isfinite(Ds) & (z > 1e-3) & (j0 >= 0) & (j0 < W - 1) & (i0 >= 0) & (i0 < H - 1)
    a, b = (up - j0)[ok], (vp - i0)[ok]
    J, I = j0[ok].astype(int), i0[ok].astype(int)
    taps = np.stack([Dt[I, J], Dt[I, J + 1], Dt[I + 1, J], Dt[I + 1, J + 1]])
    sample = taps[0] * (1 - a) * (1 - b) + taps[1] * a * (1 - b) + taps[2] * (1 - a) * b + taps[3] * a * b
    # taps that disagree by more than gamma straddle an occlusion boundary: the border of what both see
    good = np.isfinite(taps).all(0) & (taps.max(0) < (1 + gamma) * taps.min(0))
    inliers = good & (np.abs(sample - z[ok]) / z[ok] < gamma)
    return inliers.sum() / max(good.sum(), 1)


@pytest.mark.parametrize(
    "style,family,seed", [("robot", "campus", 1), ("robot", "park", 2), ("walk", "old_town", 3)]
)
def test_true_relative_pose_reprojects_depth(style, family, seed):
    """DTRI >= 0.9 with the true relative pose; 5 degrees of yaw error gives clearly less.

    Bilinear sampling: at 64 x 64 a low camera sees the ground so obliquely that one pixel spans more
    than 3 % of depth, which nearest sampling would count against a perfect pose. Pixels whose taps
    straddle a silhouette are hidden by occlusion and left out.
    """
    scene, traj = _scene_and_path(seed, family, style)
    K = default_intrinsics(64, 64)
    _, depth = render(scene, traj.R, traj.t, K, 64, 64)
    R_rel, t_rel = consecutive_relative_poses(traj.R.double(), traj.t.double())
    yaw_err = euler_to_matrix(*torch.tensor([0.0, 0.0, math.radians(5.0)], dtype=torch.float64)).numpy()
    D, Kn = depth.double().numpy(), K.double().numpy()
    good = [_dtri_bilinear(D[k], D[k + 1], R_rel[k].numpy(), t_rel[k].numpy(), Kn) for k in range(12)]
    bad = [
        _dtri_bilinear(D[k], D[k + 1], yaw_err @ R_rel[k].numpy(), t_rel[k].numpy(), Kn) for k in range(12)
    ]
    assert np.mean(good) >= 0.9
    assert np.mean(bad) < np.mean(good) - 0.08


def test_frames_have_texture_and_motion():
    scene, traj = _scene_and_path(5, "campus", "robot")
    K = default_intrinsics(64, 64)
    rgb, _ = render(scene, traj.R, traj.t, K, 64, 64)
    # the same scene with every material flat (colour A, no pattern, no grain)
    flat_mats = scene.materials.clone()
    flat_mats[:, 3:6] = flat_mats[:, 0:3]
    flat_mats[:, 9] = 0.0
    flat_mats[:, 15] = 0.0
    flat, _ = render(replace(scene, materials=flat_mats, clouds=0.0), traj.R, traj.t, K, 64, 64)
    grad = lambda x: (x[..., 1:] - x[..., :-1]).abs().mean() + (x[..., 1:, :] - x[..., :-1, :]).abs().mean()
    assert grad(rgb) > 1.5 * grad(flat)  # the textures, not just the silhouettes, carry the detail
    assert (rgb[1:] - rgb[:-1]).abs().mean() > 0.02  # consecutive frames differ


def test_per_frame_intrinsics_and_single_pose():
    scene, traj = _scene_and_path(2, "industrial")
    K = default_intrinsics(20, 30)
    rgb, depth = render(scene, traj.R[:2], traj.t[:2], K.expand(2, 3, 3), 20, 30)
    rgb1, depth1 = render(scene, traj.R[1], traj.t[1], K, 20, 30)
    assert rgb1.shape == (3, 20, 30) and depth1.shape == (20, 30)
    assert torch.equal(rgb[1], rgb1) and torch.equal(depth[1], depth1)


def test_bad_inputs_raise():
    scene, traj = _scene_and_path(0, "campus")
    K = default_intrinsics(8, 8)
    with pytest.raises(ValueError, match=r"R \(T, 3, 3\)"):
        render(scene, traj.R[:, :2], traj.t, K, 8, 8)
    with pytest.raises(ValueError, match="K must be"):
        render(scene, traj.R, traj.t, torch.eye(4), 8, 8)
    with pytest.raises(ValueError, match="ssaa"):
        render(scene, traj.R, traj.t, K, 8, 8, ssaa=0)
    with pytest.raises(ValueError, match="unknown scene family"):
        Scene.sample(0, "moon")
    with pytest.raises(ValueError, match="hfov"):
        default_intrinsics(8, 8, 180.0)


@pytest.mark.gpu
def test_cuda_matches_cpu():
    scene, traj = _scene_and_path(4, "park")
    K = default_intrinsics(64, 64)
    rgb, depth = render(scene, traj.R, traj.t, K, 64, 64)
    rgb_c, depth_c = render(scene, traj.R.cuda(), traj.t.cuda(), K.cuda(), 64, 64)
    assert (rgb_c.cpu() - rgb).abs().max() < 1e-3
    finite = torch.isfinite(depth)
    assert torch.equal(torch.isfinite(depth_c.cpu()), finite)
    assert torch.allclose(depth_c.cpu()[finite], depth[finite], rtol=1e-5)
