"""EvaluatorModule's pieces: mirrored clips are exact reflected renders; losses match float64 references."""

import math

import torch

from rlwg.data.synthetic import Scene, default_intrinsics, render, sample_trajectory
from rlwg.evaluators.tiny_geometry import photometric_consistency, rotation_6d_to_matrix
from rlwg.geometry import euler_to_matrix
from rlwg.training.evaluator import EvaluatorModule, geodesic_loss, log_depth_loss, mirror


def _clip(seed=5, family="campus", style="robot", H=32, W=32):
    traj = sample_trajectory(style, seed, num_frames=5)
    scene = Scene.sample(seed, family, camera_height=traj.camera_height, keep_clear=traj.ground_path)
    K = default_intrinsics(H, W)
    rgb, depth = render(scene, traj.R, traj.t, K, H, W)
    return scene, traj, K, rgb, depth


def test_mirror_equals_rendering_the_reflected_world_along_reflected_poses():
    scene, traj, K, rgb, depth = _clip()
    flip = torch.tensor([True, False])
    pair = lambda x: torch.stack([x, x])
    frames, d, R, t = mirror(pair(rgb), pair(depth), pair(traj.R), pair(traj.t), flip)
    rgb_m, depth_m = render(scene.reflected(), R[0], t[0], K, 32, 32)  # independent: the renderer itself
    assert (frames[0] - rgb_m).abs().max() < 1e-4
    both = torch.isfinite(depth_m) & torch.isfinite(d[0])
    assert torch.equal(torch.isfinite(depth_m), torch.isfinite(d[0]))
    assert torch.allclose(d[0][both], depth_m[both], rtol=1e-4)
    assert torch.equal(frames[1], rgb) and torch.equal(R[1], traj.R) and torch.equal(t[1], traj.t)
    assert torch.allclose(torch.linalg.det(R[0]), torch.ones(5), atol=1e-5)  # still proper rotations


def test_geodesic_loss_matches_float64_angle():
    a = torch.randn(64, 3, dtype=torch.float64)
    b = torch.randn(64, 3, dtype=torch.float64) * 0.3
    R1, R2 = euler_to_matrix(*a.unbind(-1)), euler_to_matrix(*b.unbind(-1))
    trace = (R1 @ R2.transpose(-1, -2)).diagonal(dim1=-2, dim2=-1).sum(-1)
    ref = torch.arccos(((trace - 1) / 2).clamp(-1, 1))
    got = geodesic_loss(R1.float(), R2.float())
    assert torch.allclose(got.double(), ref, atol=1e-4)
    R = R1.float().requires_grad_()
    geodesic_loss(R, R.detach()).sum().backward()  # at zero angle the gradient stays finite
    assert torch.isfinite(R.grad).all()


def test_log_depth_loss_on_known_errors_ignores_invalid_pixels():
    depth = torch.full((1, 1, 4, 4), 2.0)
    depth[..., 0, 0] = float("inf")  # sky: ignored
    log_pred = torch.full((1, 1, 4, 4), math.log(2.0) + 0.1)
    log_pred[..., 0, 0] = 100.0
    assert math.isclose(
        float(log_depth_loss(log_pred, depth)), 0.1, rel_tol=1e-5
    )  # constant error: no gradient term


def test_rotation_6d_identity_and_orthonormal():
    assert torch.allclose(rotation_6d_to_matrix(torch.tensor([1.0, 0, 0, 0, 1, 0])), torch.eye(3))
    R = rotation_6d_to_matrix(torch.randn(100, 6))
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3).expand(100, 3, 3), atol=1e-5)
    assert torch.allclose(torch.linalg.det(R), torch.ones(100), atol=1e-5)


def test_photometric_consistency_separates_true_geometry_from_noise():
    _, traj, K, rgb, depth = _clip(seed=11, H=64, W=64)
    video, D = rgb[None], depth[None]
    ratio, contrast = photometric_consistency(video, D, traj.R[None], traj.t[None], K)
    noise = torch.rand_like(video)
    ratio_noise, _ = photometric_consistency(noise, D, traj.R[None], traj.t[None], K)
    assert ratio.item() < 0.35 < 0.8 < ratio_noise.item()
    assert contrast.item() > 0.02


def test_training_step_runs_with_replay_and_all_augmentations():
    _, traj, K, rgb, depth = _clip(H=64, W=64)
    pair = lambda x: torch.stack([x, x])
    batch = {"frames": pair(rgb), "depth": pair(depth), "R": pair(traj.R), "t": pair(traj.t), "K": pair(K)}
    module = EvaluatorModule(
        net={"dim": 32, "depth": 2, "heads": 2, "widths": [8, 8, 16]},
        replay_size=4,
        replay_batch=3,
        augment={"p": 1.0, "jpeg_p": 1.0},
    )
    module._schedule = lambda: None  # no trainer attached: the LR schedule needs one
    module.log_dict = module.log = lambda *a, **k: None
    module._start = 0.0
    loss = module.training_step(batch, 0)
    loss.backward()
    assert torch.isfinite(loss) and module._replay_fill == 2
    grads = [p.grad for p in module.net.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
