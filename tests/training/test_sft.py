import csv
import json
import math
from pathlib import Path

import pytest
import torch

from rlwg.models import ActionDiT, PixelAutoencoder, load_pretrained
from rlwg.training import EMA, AdamWOptions, FlowMatchingLoss, SFTModule, build_adamw, load_world_model
from rlwg.training.sft import edm_velocity_weight, video_psnr

REPO = Path(__file__).resolve().parents[2]


def test_edm_weight_equals_edm_lambda_on_the_denoiser_error():
    t = torch.linspace(0.01, 0.99, 50, dtype=torch.float64)
    for sigma_data in (0.5, 1.0):
        sigma = t / (1 - t)
        lam = (sigma**2 + sigma_data**2) / (sigma * sigma_data) ** 2
        # D - x_0 = -t (v_hat - v): EDM's loss on the denoiser is lam * t^2 * ||v_hat - v||^2
        torch.testing.assert_close(edm_velocity_weight(t, sigma_data), lam * t**2)


class _Oracle(torch.nn.Module):
    """Knows x_0, so it returns the exact velocity on generated frames and garbage on the context."""

    def __init__(self, x_0):
        super().__init__()
        self.x_0 = x_0

    def forward(self, x_t, sigma, context_latent, actions, *, action_mask=None):
        t = sigma[:, None, :, None, None]
        eps = (x_t - (1 - t) * self.x_0) / t.clamp_min(1e-12)
        v = eps - self.x_0
        v[:, :, 0] = 1e3
        return v


@pytest.mark.parametrize("weighting", ["edm", "uniform"])
def test_loss_is_zero_for_the_exact_velocity_and_ignores_the_context_frame(weighting):
    x_0 = torch.randn(3, 3, 5, 8, 8, dtype=torch.float64)
    loss = FlowMatchingLoss(weighting)(_Oracle(x_0), x_0, torch.zeros(3, 4, 6))
    assert loss.shape == (3,) and loss.abs().max() < 1e-8


def test_loss_value_matches_a_naive_reference():
    torch.manual_seed(0)
    x_0 = torch.randn(2, 3, 4, 8, 8)
    zero = lambda x_t, sigma, ctx, a, action_mask=None: torch.zeros_like(x_t)  # noqa: E731
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    loss = FlowMatchingLoss("edm", loss_scale=10.0)(zero, x_0, torch.zeros(2, 3, 6), generator=g1)
    t = torch.sigmoid(torch.randn(2, generator=g2))
    eps = torch.randn(x_0.shape, generator=g2)
    mse = ((eps - x_0)[:, :, 1:] ** 2).mean(dim=(1, 2, 3, 4))
    torch.testing.assert_close(loss, 10.0 * (t**2 + (1 - t) ** 2) * mse)


@pytest.mark.parametrize("shift", [1.0, 3.0])
def test_training_times_follow_the_shifted_logit_normal(shift):
    """The flow times the loss draws, against the closed-form quantiles of the shifted logit-normal."""
    seen = []

    def record(x_t, sigma, ctx, a, action_mask=None):
        seen.append(sigma[:, 1].clone())
        return torch.zeros_like(x_t)

    x_0 = torch.zeros(4096, 1, 2, 1, 1)
    FlowMatchingLoss(p_mean=0.3, p_std=1.2, shift=shift)(
        record, x_0, torch.zeros(4096, 1, 6), generator=torch.Generator().manual_seed(0)
    )
    t = seen[0].double().sort().values
    q = torch.tensor([0.05, 0.25, 0.5, 0.75, 0.95, 0.99], dtype=torch.float64)
    base = torch.sigmoid(0.3 + 1.2 * math.sqrt(2) * torch.erfinv(2 * q - 1))
    expected = shift * base / (1 + (shift - 1) * base)
    torch.testing.assert_close(t[(q * 4096).long()], expected, atol=0.02, rtol=0)
    with pytest.raises(ValueError, match="shift"):
        FlowMatchingLoss(shift=0.0)


def test_loss_decreases_on_a_tiny_overfit_set():
    torch.manual_seed(0)
    module = SFTModule(
        ActionDiT(patch_size=4, dim=32, depth=1, heads=2), optimizer={"lr": 3e-3}, ema_decay=None
    )
    module.log = lambda *args, **kwargs: None  # no Trainer attached
    ramp = torch.linspace(0, 1, 8)
    colours = [(torch.tensor([1.0, 0.5, 0.2]), 0.1), (torch.tensor([0.2, 0.9, 0.4]), -0.1)]
    frames = torch.stack(
        [
            (ramp * c[:, None, None] + s * torch.arange(3.0)[:, None, None, None] / 3).expand(3, 3, 8, 8)
            for c, s in colours
        ]
    ).clamp(0, 1)  # (2, 3, 3, 8, 8): two smooth videos that drift in brightness
    actions = torch.randn(2, 2, 6) * 0.2
    x_0 = PixelAutoencoder().encode(frames)

    def fixed_loss():
        with torch.no_grad():
            g = torch.Generator().manual_seed(123)
            return module.loss_fn(
                module.world_model, x_0.repeat(16, 1, 1, 1, 1), actions.repeat(16, 1, 1), generator=g
            ).mean()

    before = fixed_loss()
    opt = module.configure_optimizers()
    batch = {"frames": frames.repeat(4, 1, 1, 1, 1), "actions": actions.repeat(4, 1, 1)}
    for _ in range(60):
        opt.zero_grad()
        module.training_step(batch, 0).backward()
        opt.step()
    after = fixed_loss()
    assert after < 0.6 * before, (before, after)


def test_adamw_defaults_are_the_papers_and_decay_skips_vectors():
    assert AdamWOptions().as_dict() == {"lr": 1e-4, "weight_decay": 0.1, "betas": [0.9, 0.99], "eps": 1e-8}
    model = ActionDiT(patch_size=4, dim=32, depth=1, heads=2)
    opt = build_adamw([model])
    decay, no_decay = opt.param_groups
    assert decay["weight_decay"] == 0.1 and no_decay["weight_decay"] == 0.0
    assert all(p.ndim >= 2 for p in decay["params"]) and all(p.ndim < 2 for p in no_decay["params"])
    assert sum(len(g["params"]) for g in opt.param_groups) == len(list(model.parameters()))
    assert opt.defaults["lr"] == 1e-4 and opt.defaults["betas"] == (0.9, 0.99) and opt.defaults["eps"] == 1e-8


def test_ema_update_matches_the_formula_and_warms_up():
    model = torch.nn.Linear(3, 2)
    ema = EMA(model, decay=0.9)
    before = [p.detach().clone() for p in ema.module.parameters()]
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
    ema.update(model)
    for b, e, p in zip(before, ema.module.parameters(), model.parameters()):
        torch.testing.assert_close(e, 0.9 * b + 0.1 * p)
    before = [p.detach().clone() for p in ema.module.parameters()]
    ema.update(model, step=0)  # warm-up decay min(0.9, 1/10) = 0.1
    for b, e, p in zip(before, ema.module.parameters(), model.parameters()):
        torch.testing.assert_close(e, 0.1 * b + 0.9 * p)
        assert not e.requires_grad
    with pytest.raises(ValueError, match="decay"):
        EMA(model, decay=1.0)


def test_video_psnr_against_numpy():
    a, b = torch.rand(2, 3, 3, 4, 4), torch.rand(2, 3, 3, 4, 4)
    mse = ((a - b) ** 2).reshape(2, -1).mean(1)
    torch.testing.assert_close(video_psnr(a, b), 10 * torch.log10(1 / mse))
    assert math.isclose(video_psnr(a, a.clone() + 0.1)[0].item(), 20.0, rel_tol=1e-4)


def test_two_step_cpu_run_of_configs_sft_yaml_through_the_cli(tmp_path, capsys):
    from rlwg.fit import main

    root = tmp_path / "run"
    main([
        "--config", str(REPO / "configs" / "sft.yaml"),
        "--trainer.max_steps", "2", "--trainer.val_check_interval", "2", "--trainer.limit_val_batches", "1",
        "--trainer.accelerator", "cpu", "--trainer.enable_progress_bar", "false",
        "--trainer.default_root_dir", str(root),
        "--data.init_args.height", "8", "--data.init_args.width", "8", "--data.init_args.num_frames", "3",
        "--data.init_args.num_train", "4", "--data.init_args.num_val", "2",
        "--data.init_args.batch_size", "2",
        "--data.init_args.num_workers", "0", "--data.init_args.cache_dir", "null",
        "--model.init_args.validation.num_rollouts", "2", "--model.init_args.validation.num_steps", "2",
    ])  # fmt: skip
    # the config's checkpoint, logs and export all follow default_root_dir, and the export says where it went
    export = root / "sft_world_model.safetensors"
    assert f"exported the SFT world model to {export}" in capsys.readouterr().out
    rows = list(csv.DictReader(open(next((root / "csv").rglob("metrics.csv")))))
    val = [r for r in rows if r.get("val/psnr_gain")]
    assert (
        val
        and math.isfinite(float(val[-1]["val/psnr"]))
        and math.isfinite(float(val[-1]["val/psnr_copy_x0"]))
    )
    record = json.loads(export.with_suffix(".json").read_text())
    assert record["global_step"] == record["total_steps"] == 2  # a fresh preset: no earlier steps
    training = record["training"]
    assert training["steps"] == 2 and training["batch_size"] == 2 and training["train_clips"] == 4
    assert training["device"] == "cpu" and training["train_seconds"] > 0
    exported = load_pretrained(export)
    from_ckpt = load_world_model(root / "checkpoints" / "last.ckpt")
    for a, b in zip(exported.state_dict().values(), from_ckpt.state_dict().values()):
        torch.testing.assert_close(a, b.half().float())


def test_shipped_weights_load_and_roll_out():
    from rlwg.diffusion import rollout

    model = load_pretrained("sft_default")
    assert sum(p.numel() for p in model.parameters()) < 10_000_000
    traj = rollout(
        model, PixelAutoencoder(), torch.rand(1, 3, 64, 64), torch.zeros(1, 12, 6), num_steps=2, seed=0
    )
    assert traj.video.shape == (1, 13, 3, 64, 64) and torch.isfinite(traj.video).all()


def test_counterfactual_start_frames_are_the_seen_ones_checked_by_what_defines_the_view():
    from rlwg.data.synthetic import SyntheticSequenceDataset
    from rlwg.training.sft import _stack, share_start_frames

    small = dict(height=16, width=16, num_frames=3)
    seen = _stack(SyntheticSequenceDataset("seen", "eval", 2, **small), 2)
    mirrored = _stack(SyntheticSequenceDataset("counterfactual", "eval", 2, **small), 2)
    # two renders of one view agree to float rounding, not necessarily bit for bit
    torch.testing.assert_close(mirrored["frames"][:, 0], seen["frames"][:, 0], atol=1e-4, rtol=0)
    later = mirrored["frames"][:, 1:].clone()
    share_start_frames(seen, mirrored)
    assert torch.equal(mirrored["frames"][:, 0], seen["frames"][:, 0])
    assert torch.equal(mirrored["frames"][:, 1:], later)  # only the start frame is shared
    other = _stack(SyntheticSequenceDataset("unseen", "eval", 2, **small), 2)
    with pytest.raises(RuntimeError, match="scene seeds"):
        share_start_frames(seen, other)


def test_sft_grows_exported_weights_with_camera_rays_and_refuses_other_kwargs(tmp_path):
    from rlwg.models import save_pretrained

    torch.manual_seed(0)
    base = ActionDiT(patch_size=8, dim=48, depth=1, heads=2)
    save_pretrained(base, tmp_path / "base", dtype=torch.float32)
    module = SFTModule(
        world_model=str(tmp_path / "base"), world_model_kwargs={"camera_rays": True}, ema_decay=None
    )
    grown = module.world_model
    assert grown.camera_rays and torch.count_nonzero(grown.ray_embed.weight) == 0
    shared = {k: v for k, v in grown.state_dict().items() if not k.startswith("ray_embed.")}
    assert all(torch.equal(v, base.state_dict()[k]) for k, v in shared.items())
    trained = [p for m in grown.trainable_modules() for p in m.parameters() if p.requires_grad]
    assert any(p is grown.ray_embed.weight for p in trained)
    with pytest.raises(ValueError, match="architecture is fixed except"):
        SFTModule(world_model="sft_default", world_model_kwargs={"dim": 64})
    # the shipped model already has rays: growing it again is a no-op
    assert SFTModule(
        world_model="sft_default", world_model_kwargs={"camera_rays": True}
    ).world_model.camera_rays


def test_sft_retargets_exported_weights_to_another_parametrisation(tmp_path):
    from rlwg.models import save_pretrained

    torch.manual_seed(0)
    base = ActionDiT(patch_size=8, dim=48, depth=1, heads=2, parametrisation="context_edm")
    save_pretrained(base, tmp_path / "base", dtype=torch.float32)
    module = SFTModule(
        world_model=str(tmp_path / "base"),
        world_model_kwargs={"camera_rays": True, "parametrisation": "context_x"},
        ema_decay=None,
    )
    model = module.world_model
    assert model.parametrisation == "context_x" and model.camera_rays and model.training
    assert torch.count_nonzero(model.final_layer.linear.weight) == 0
    with pytest.raises(ValueError, match="and the parametrisation"):
        SFTModule(world_model=str(tmp_path / "base"), world_model_kwargs={"depth": 2})
