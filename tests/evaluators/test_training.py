"""EvaluatorModule's pieces: mirrored clips are exact reflected renders; losses match float64 references;
the device-side clip renderers give the dataset's clips and feed fixed-size batches."""

import math
import time
import types

import pytest
import torch

from rlwg.data.synthetic import (
    DeviceClipSource,
    EvaluatorDataModule,
    RenderOptions,
    Scene,
    SyntheticSequenceDataset,
    default_intrinsics,
    render,
    sample_trajectory,
)
from rlwg.evaluators.losses import depth_loss_terms, geodesic_loss, log_depth_loss, temporal_depth_loss
from rlwg.evaluators.tiny_geometry import photometric_consistency, rotation_6d_to_matrix
from rlwg.geometry import euler_to_matrix
from rlwg.training.evaluator import EvaluatorModule, mirror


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
        clips={"replay_size": 4, "replay_batch": 3},
        augment={"p": 1.0, "jpeg_p": 1.0},
    )
    module.log_dict = module.log = lambda *a, **k: None
    loss = module.training_step(batch, 0)
    loss.backward()
    assert torch.isfinite(loss) and len(module.replay) == 2
    grads = [p.grad for p in module.net.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


# ---------------------------------------------------------------- split depth loss, temporal loss


def _depth_terms_reference(log_pred, depth):
    """Float64 loops over clips and frames: the definitions of depth_loss_terms, written out."""
    log_pred, depth = log_pred.double(), depth.double()
    B, T = depth.shape[:2]
    clip_s, frame_s, shape_num, n_px, clips, frames = 0.0, 0.0, 0.0, 0, 0, 0
    for b in range(B):
        ok = torch.isfinite(depth[b]) & (depth[b] > 0)
        if not ok.any():
            continue
        e = log_pred[b][ok] - depth[b][ok].log()
        m = e.mean()
        clip_s, clips = clip_s + abs(m), clips + 1
        shape_num, n_px = shape_num + (e - m).abs().sum(), n_px + e.numel()
        for f in range(T):
            okf = ok[f]
            if okf.any():
                frame_s += abs((log_pred[b, f][okf] - depth[b, f][okf].log()).mean() - m)
                frames += 1
    return {"clip_scale": clip_s / clips, "frame_scale": frame_s / frames, "shape": shape_num / n_px}


def test_depth_loss_terms_match_float64_reference_and_split_scale_from_shape():
    g = torch.Generator().manual_seed(0)
    depth = 0.5 + 10 * torch.rand(3, 4, 6, 7, generator=g)
    depth[depth > 9.0] = float("inf")  # sky, ignored
    depth[2] = float("inf")  # a clip without any depth contributes nothing
    log_pred = depth.clamp_max(20).log() + 0.2 * torch.randn(depth.shape, generator=g)
    got, ref = depth_loss_terms(log_pred, depth), _depth_terms_reference(log_pred, depth)
    for k in ref:
        assert math.isclose(float(got[k]), float(ref[k]), rel_tol=1e-4), k
    # the truth times a per-clip constant: only the clip-scale term sees it, and it reads |log c|
    c = torch.tensor([1.3, 0.8, 1.0]).view(3, 1, 1, 1)
    scaled = depth_loss_terms(torch.where(depth.isfinite(), (depth * c).log(), 0.0), depth)
    assert max(float(scaled[k]) for k in ("shape", "frame_scale", "grad")) < 1e-5
    assert math.isclose(float(scaled["clip_scale"]), (math.log(1.3) + abs(math.log(0.8))) / 2, rel_tol=1e-4)


def _temporal_reference(log_pred, depth, R, t, K, tol):
    """Pixel loops in float64: carry each pixel with the true geometry, bilinear by hand (zero outside)."""
    log_pred, depth, R, t, K = (x.double() for x in (log_pred, depth, R, t, K))
    B, T, H, W = depth.shape
    ok = torch.isfinite(depth) & (depth > 0)
    err = torch.where(ok, log_pred - depth.clamp_min(1e-9).log(), torch.zeros_like(depth))
    Kinv = torch.linalg.inv(K)
    total, count = 0.0, 0
    for b in range(B):
        for i in range(T - 1):
            R_rel = R[b, i + 1].T @ R[b, i]  # X_{i+1} = R_{i+1}^T (R_i X_i + t_i - t_{i+1})
            t_rel = R[b, i + 1].T @ (t[b, i] - t[b, i + 1])
            for v in range(H):
                for u in range(W):
                    if not ok[b, i, v, u]:
                        continue
                    X = depth[b, i, v, u] * (Kinv @ torch.tensor([u, v, 1.0], dtype=torch.float64))
                    Y = R_rel @ X + t_rel
                    if Y[2] <= 1e-3:
                        continue
                    p = K @ Y / Y[2]
                    x, y = float(p[0]), float(p[1])
                    if not (0 <= x <= W - 1 and 0 <= y <= H - 1):
                        continue
                    x0, y0 = math.floor(x), math.floor(y)
                    acc = [0.0, 0.0, 0.0]
                    for yy, wy in ((y0, 1 - (y - y0)), (y0 + 1, y - y0)):
                        for xx, wx in ((x0, 1 - (x - x0)), (x0 + 1, x - x0)):
                            if 0 <= xx < W and 0 <= yy < H and wx * wy > 0:
                                okn = bool(ok[b, i + 1, yy, xx])
                                acc[0] += wx * wy * float(err[b, i + 1, yy, xx])
                                acc[1] += wx * wy * okn
                                acc[2] += wx * wy * (float(depth[b, i + 1, yy, xx]) if okn else 0.0)
                    if acc[1] > 1 - 1e-4 and abs(acc[2] - float(Y[2])) <= tol * float(Y[2]):
                        total += abs(acc[0] - float(err[b, i, v, u]))
                        count += 1
    return total / max(count, 1), count


def test_temporal_depth_loss_matches_float64_reference_and_ignores_clip_scale():
    _, traj, K, rgb, depth = _clip(seed=7, H=16, W=16)
    D, R, t = depth[None, :3], traj.R[None, :3], traj.t[None, :3]
    g = torch.Generator().manual_seed(1)
    log_pred = torch.where(D.isfinite(), D.log(), 0.0) + 0.05 * torch.randn(D.shape, generator=g)
    ref, count = _temporal_reference(log_pred, D, R, t, K, 0.02)
    assert count > 100  # most pixels of these slow clips are seen again
    assert math.isclose(float(temporal_depth_loss(log_pred, D, R, t, K)), ref, rel_tol=2e-3)
    truth_scaled = torch.where(D.isfinite(), (1.7 * D).log(), 0.0)
    assert float(temporal_depth_loss(truth_scaled, D, R, t, K)) < 1e-5
    flicker = truth_scaled + torch.tensor([0.0, 0.05, 0.0]).view(1, 3, 1, 1)  # frame 1 off by 5%
    assert math.isclose(float(temporal_depth_loss(flicker, D, R, t, K)), 0.05, rel_tol=1e-3)


# ---------------------------------------------------------------------- device-side clip renderers


def _wait_for(source, n, timeout=60.0):
    start = time.monotonic()
    while source.queue.qsize() < n and source.error is None and time.monotonic() - start < timeout:
        time.sleep(0.02)


@pytest.mark.parametrize("builders", [0, 1])
def test_device_clip_source_renders_the_datasets_clip_and_never_blocks(builders):
    options = RenderOptions(height=24, width=32, num_frames=4, fps=5.0)
    source = DeviceClipSource(
        ("unseen",), "cpu", threads=1, builders=builders, queue_size=2, index_range=(7, 8), options=options
    )
    try:
        _wait_for(source, 2)
        got = source.take(5)  # asks for more than there are: returns what is ready
        assert source.error is None and got is not None and 1 <= got["frames"].shape[0] <= 2
        assert got["frames"].shape[1:] == (4, 3, 24, 32)
        ref = SyntheticSequenceDataset("unseen", "train", 8, options)[7]  # the same clip through the dataset
        for k in ("frames", "depth", "R", "t"):
            assert torch.equal(got[k][0], ref[k]), k
    finally:
        source.close()
    assert all(not th.is_alive() for th in source._threads)
    with pytest.raises(ValueError, match="lo < hi"):
        DeviceClipSource(("seen",), "cpu", index_range=(5, 5))


@pytest.mark.parametrize("builders", [0, 1])
def test_device_clip_source_reports_a_failing_renderer_instead_of_raising(builders):
    source = DeviceClipSource(("no-such-regime",), "cpu", threads=1, builders=builders)
    try:
        _wait_for(source, 1, timeout=10)
        assert isinstance(source.error, ValueError) and source.take(4) is None
    finally:
        source.close()


def test_training_step_mixes_loader_and_rendered_clips_into_a_fixed_batch():
    data = EvaluatorDataModule(regimes=("seen",), num_train=2, height=32, width=32, num_frames=5)
    train = data.dataset("seen", "train")  # what the loader gives: 5 frames of 32 x 32
    batch = {k: torch.stack([train[0][k], train[1][k]]) for k in ("frames", "depth", "R", "t", "K")}
    module = EvaluatorModule(
        net={"dim": 32, "depth": 2, "heads": 2, "widths": [8, 8, 16], "image_size": 32},
        loss={"depth_form": "split", "w_temporal": 1.0},
        clips={
            "replay_size": 16,
            "batch_total": 6,
            "render_threads": 1,
            "render_builders": 1,
            "render_per_step": 3,
            "render_queue": 2,
        },
    )
    # the renderers film as the trainer's data module does (other clips would not stack with the loader's)
    module._trainer = types.SimpleNamespace(datamodule=data, optimizers=[])
    module.log_dict = module.log = lambda *a, **k: None
    sizes = []
    losses = module.losses
    module.losses = lambda frames, *a: sizes.append(frames.shape[0]) or losses(frames, *a)
    try:
        module.training_step(batch, 0)  # starts the renderer; its clips join once ready
        _wait_for(module._source, 1)
        loss = module.training_step(batch, 1)
        loss.backward()
    finally:
        module._close_source()
    assert module._source.error is None and module._source.options == data.render_options
    assert sizes == [6, 6] and module._fresh["loader"] == 4 and module._fresh["device"] >= 1
    assert len(module.replay) == 4 + module._fresh["device"]
    assert torch.isfinite(loss)
    assert all(torch.isfinite(p.grad).all() for p in module.net.parameters() if p.grad is not None)
