"""CosmosActionWorldModel and WanAutoencoder on CPU with diffusers' own tiny test sizes.

The references are diffusers itself: its ``CosmosTransformer3DModel.forward`` (with hooks adding the
action embeddings where NVIDIA's action-conditioned Cosmos-Predict2 adds them), its Video2World
pipeline's EDM preconditioning, and ``AutoencoderKLWan`` with the normalisation written out here.
"""

from __future__ import annotations

import types

import pytest
import torch
import torch.nn.functional as F

pytest.importorskip("diffusers")

import diffusers.models.transformers.transformer_cosmos as diffusers_cosmos  # noqa: E402

from rlwg.models.cosmos import (  # noqa: E402
    COSMOS_PRESETS,
    CosmosActionWorldModel,
    WanAutoencoder,
    conditioning_timestep,
    transformer_flops,
)

B, T, H, W = 2, 13, 64, 64
LATENT = (16, 4, 8, 8)


def _nearest_resize(img, size, interpolation=None):
    return F.interpolate(img, size=size, mode="nearest")


@pytest.fixture
def diffusers_forward(monkeypatch):
    """diffusers' forward; its padding-mask resize needs torchvision, which the venv lacks: a stand-in."""
    if not hasattr(diffusers_cosmos, "transforms"):
        stand_in = types.SimpleNamespace(
            functional=types.SimpleNamespace(resize=_nearest_resize),
            InterpolationMode=types.SimpleNamespace(NEAREST="nearest"),
        )
        monkeypatch.setattr(diffusers_cosmos, "transforms", stand_in, raising=False)

    def run(model, x_t, sigma, context, actions=None):
        # A plain diffusers transformer with the same weights (the wrapper re-classes its own blocks).
        tr = diffusers_cosmos.CosmosTransformer3DModel(**model.transformer.config).eval()
        tr.load_state_dict(model.transformer.state_dict())
        b, c, tl, h, w = x_t.shape
        x = torch.cat([context, x_t[:, :, 1:]], dim=2)
        cond = torch.zeros(b, 1, tl, h, w)
        cond[:, :, 0] = 1.0
        t = sigma.clone()
        t[:, 0] = conditioning_timestep(1e-4)
        handles = []
        if actions is not None:
            a_D, a_3D = _reference_action_mlps(model, actions)  # (B, D), (B, 3D)
            # diffusers flattens (B, T') to B * T' rows, batch-major: one action row per latent frame.
            rep = lambda a: a.repeat_interleave(tl, dim=0)
            handles.append(tr.time_embed.norm.register_forward_pre_hook(lambda m, inp: (inp[0] + rep(a_D),)))
            handles.append(tr.time_embed.t_embedder.register_forward_hook(lambda m, i, out: out + rep(a_3D)))
        try:
            out = tr(
                hidden_states=x,
                timestep=t.view(b, 1, tl, 1, 1),
                encoder_hidden_states=torch.zeros(b, 7, tr.config.text_embed_dim),
                fps=model.fps,
                condition_mask=cond,
                padding_mask=torch.zeros(1, 1, h, w),
                return_dict=False,
            )[0]
        finally:
            for hd in handles:
                hd.remove()
        return out

    return run


def _reference_action_mlps(model, actions):
    """The two MLPs written out: Linear -> GELU(tanh) -> Linear on the flattened 6 x 12 actions."""
    a = actions.flatten(1)

    def mlp(seq):
        return F.linear(
            F.gelu(F.linear(a, seq[0].weight, seq[0].bias), approximate="tanh"), seq[2].weight, seq[2].bias
        )

    return mlp(model.action_embedder.mlp_D), mlp(model.action_embedder.mlp_3D)


def _inputs(seed=0):
    g = torch.Generator().manual_seed(seed)
    x_t = torch.randn(B, *LATENT, generator=g)
    sigma = torch.rand(B, 1, generator=g).expand(B, LATENT[1]).contiguous()
    context = torch.randn(B, LATENT[0], 1, *LATENT[2:], generator=g)
    actions = torch.randn(B, 12, 6, generator=g)
    return x_t, sigma, context, actions


@pytest.fixture
def model():
    return CosmosActionWorldModel("cosmos_tiny").eval()


def test_no_action_path_equals_diffusers_forward(model, diffusers_forward):
    for lin in (model.action_embedder.mlp_D[2], model.action_embedder.mlp_3D[2]):
        torch.nn.init.zeros_(lin.weight)
        torch.nn.init.zeros_(lin.bias)
    x_t, sigma, context, actions = _inputs()
    with torch.no_grad():
        ours = model(x_t, sigma, context, actions)
        ref = diffusers_forward(model, x_t, sigma, context)
    torch.testing.assert_close(ours[:, :, 1:], ref[:, :, 1:], rtol=1e-5, atol=1e-5)


def test_action_injection_equals_hooked_diffusers_forward(model, diffusers_forward):
    x_t, sigma, context, actions = _inputs(1)
    with torch.no_grad():
        ours = model(x_t, sigma, context, actions)
        ref = diffusers_forward(model, x_t, sigma, context, actions)
        other = model(x_t, sigma, context, actions.flip(1))
    torch.testing.assert_close(ours[:, :, 1:], ref[:, :, 1:], rtol=1e-5, atol=1e-5)
    assert (ours - other).abs().max() > 1e-4, "the actions must change the prediction"


def test_per_frame_sigma_reaches_each_latent_frame(model, diffusers_forward):
    x_t, _, context, actions = _inputs(2)
    sigma = torch.tensor([[0.0, 0.2, 0.5, 0.9], [0.0, 0.7, 0.3, 0.1]])
    with torch.no_grad():
        ours = model(x_t, sigma, context, actions)
        ref = diffusers_forward(model, x_t, sigma, context, actions)
    torch.testing.assert_close(ours[:, :, 1:], ref[:, :, 1:], rtol=1e-5, atol=1e-5)


def test_rectified_flow_is_cosmos_edm_preconditioning(model):
    """Cosmos' x0_hat = c_skip x_s + c_out F(c_in x_s, t), t = s / (1 + s), equals x_t - t v(x_t, t)."""
    g = torch.Generator().manual_seed(3)
    x0 = torch.randn(B, *LATENT, generator=g, dtype=torch.float64)
    eps = torch.randn(B, *LATENT, generator=g, dtype=torch.float64)
    s = torch.tensor([0.5, 30.0], dtype=torch.float64).view(B, 1, 1, 1, 1)
    x_s = x0 + s * eps  # EDM state
    t = s / (s + 1.0)
    c_in, c_skip, c_out = 1.0 - t, 1.0 - t, -t
    x_t = (1.0 - t) * x0 + t * eps  # rlwg's rectified-flow state
    torch.testing.assert_close(c_in * x_s, x_t, rtol=1e-12, atol=1e-12)
    # With the exact velocity eps - x0 as F, Cosmos' denoiser recovers x0 exactly.
    torch.testing.assert_close(c_skip * x_s + c_out * (eps - x0), x0, rtol=1e-12, atol=1e-12)
    # The timestep fed to the network is t itself: the wrapper passes sigma through unscaled.
    _, _, context, actions = _inputs(3)
    sigma = t.view(B, 1).expand(B, LATENT[1]).float()
    seen = []
    hook = model.transformer.time_embed.time_proj.register_forward_hook(lambda m, i, o: seen.append(i[0]))
    with torch.no_grad():
        model(x_t.float(), sigma, context, actions)
    hook.remove()
    expected = sigma.clone()
    expected[:, 0] = 1e-4 / (1 + 1e-4)
    torch.testing.assert_close(seen[0], expected.flatten())


def test_context_frame_is_replaced_and_kept(model):
    x_t, sigma, context, actions = _inputs(4)
    noisy_first = x_t.clone()
    noisy_first[:, :, 0] = torch.randn_like(noisy_first[:, :, 0]) * 5
    with torch.no_grad():
        a = model(x_t, sigma, context, actions)
        b = model(noisy_first, sigma, context, actions)
        c = model(x_t, sigma, context + 1.0, actions)
    torch.testing.assert_close(a, b)  # only the context latent is seen at frame 0
    assert torch.all(a[:, :, 0] == 0)  # its velocity is 0: a sampler step leaves it in place
    assert (a - c).abs().max() > 1e-4


def test_batch_rows_are_independent(model):
    x_t, sigma, context, actions = _inputs(5)
    with torch.no_grad():
        full = model(x_t, sigma, context, actions)
        single = model(x_t[1:], sigma[1:], context[1:], actions[1:])
    torch.testing.assert_close(full[1:], single, rtol=1e-5, atol=1e-6)


def test_action_mask_zeroes_masked_actions(model):
    x_t, sigma, context, actions = _inputs(6)
    mask = torch.tensor([True, False])
    with torch.no_grad():
        masked = model(x_t, sigma, context, actions, action_mask=mask)
        zeroed = model(x_t, sigma, context, actions * mask.view(B, 1, 1))
    torch.testing.assert_close(masked, zeroed)


def test_gradients_reach_all_trainable_parameters_and_checkpointing_matches(model):
    x_t, sigma, context, actions = _inputs(7)
    model.train()

    def grads(ckpt):
        model.gradient_checkpointing = ckpt
        model.zero_grad()
        out = model(x_t, sigma, context, actions)
        out.square().mean().backward()
        return out.detach(), {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}

    out_a, g_a = grads(False)
    out_b, g_b = grads(True)
    torch.testing.assert_close(out_a, out_b)
    trainable = {n for mod in model.trainable_modules() for n, _ in mod.named_parameters()}
    assert trainable and len(g_a) > 0
    assert any(n.startswith("action_embedder.") and g.abs().sum() > 0 for n, g in g_a.items())
    # Cross-attention is exactly zero for zero text, so its weights get no gradient; all else does.
    missing = {
        n for n, p in model.named_parameters() if n not in g_a and ".attn2." not in n and ".norm2." not in n
    }
    assert not missing, missing
    for n in g_a:
        torch.testing.assert_close(g_a[n], g_b[n], rtol=1e-5, atol=1e-7)


def test_latent_shape_and_input_errors(model):
    assert model.latent_shape(13, 64, 64) == LATENT
    assert model.latent_shape(13, 480, 640) == (16, 4, 60, 80)
    with pytest.raises(ValueError, match="13 frames -> 4 latent frames"):
        model.latent_shape(12, 64, 64)
    x_t, sigma, context, actions = _inputs()
    with pytest.raises(ValueError, match="actions must be"):
        model(x_t, sigma, context, actions[:, :, :5])
    with pytest.raises(ValueError, match="sigma must be"):
        model(x_t, sigma[:, 0], context, actions)
    with pytest.raises(ValueError, match="context_latent must be"):
        model(x_t, sigma, context[:, :, :, :4], actions)


def test_bad_construction_errors(tmp_path):
    with pytest.raises(ValueError, match="exactly one of preset"):
        CosmosActionWorldModel()
    with pytest.raises(ValueError, match="unknown Cosmos preset"):
        CosmosActionWorldModel("cosmos_huge")
    with pytest.raises(FileNotFoundError, match="transformer/config.json"):
        CosmosActionWorldModel(path=str(tmp_path / "nowhere"))
    text2image = dict(COSMOS_PRESETS["cosmos_tiny"], in_channels=16)
    diffusers_cosmos.CosmosTransformer3DModel(**text2image).save_pretrained(tmp_path / "t2i" / "transformer")
    with pytest.raises(ValueError, match="condition-mask channel"):
        CosmosActionWorldModel.from_pretrained(tmp_path / "t2i")


def test_save_load_round_trip_and_new_action_mlps(model, tmp_path):
    x_t, sigma, context, actions = _inputs(8)
    model.save_pretrained(tmp_path / "ckpt")
    loaded = CosmosActionWorldModel.from_pretrained(tmp_path / "ckpt").eval()
    with torch.no_grad():
        torch.testing.assert_close(loaded(x_t, sigma, context, actions), model(x_t, sigma, context, actions))
    sd_a, sd_b = model.state_dict(), loaded.state_dict()
    assert sd_a.keys() == sd_b.keys() and all(torch.equal(sd_a[k], sd_b[k]) for k in sd_a)

    # A plain diffusers checkpoint (no action_embedder/) loads, with new action MLPs.
    model.transformer.save_pretrained(tmp_path / "plain" / "transformer")
    fresh = CosmosActionWorldModel.from_pretrained(tmp_path / "plain")
    assert all(
        torch.equal(p, q) for p, q in zip(fresh.transformer.parameters(), model.transformer.parameters())
    )
    assert not torch.equal(fresh.action_embedder.mlp_D[0].weight, model.action_embedder.mlp_D[0].weight)

    with pytest.raises(ValueError, match="action_dim / num_actions"):
        CosmosActionWorldModel.from_pretrained(tmp_path / "ckpt", action_dim=7)


def test_2b_preset_size_and_flops_match_torch_flop_counter():
    """On meta tensors: the 2B architecture (1.96 B transformer parameters, issue 10) and its FLOPs at
    480 x 640, 13 frames (latent 4 x 60 x 80) as torch's own FLOP counter sees the whole forward."""
    from torch.utils.flop_counter import FlopCounterMode

    with torch.device("meta"):
        big = CosmosActionWorldModel("cosmos_predict2_2b")
        inputs = (
            torch.randn(1, 16, 4, 60, 80),
            torch.rand(1, 4),
            torch.randn(1, 16, 1, 60, 80),
            torch.randn(1, 12, 6),
        )
        counter = FlopCounterMode(display=False)
        with counter, torch.no_grad():
            big(*inputs)
    assert sum(p.numel() for p in big.transformer.parameters()) == pytest.approx(1.956e9, rel=1e-3)
    expected = counter.get_total_flops()  # includes the action MLPs and per-frame modulation (< 0.1 %)
    assert transformer_flops(COSMOS_PRESETS["cosmos_predict2_2b"], 4, 60, 80) == pytest.approx(
        expected, rel=1e-3
    )


# ---- WanAutoencoder ---------------------------------------------------------------------------------


@pytest.fixture
def autoencoder():
    return WanAutoencoder("wan_tiny")


def test_wan_encode_is_normalised_posterior_mean(autoencoder):
    video = torch.rand(1, T, 3, 32, 32, generator=torch.Generator().manual_seed(9))
    z = autoencoder.encode(video)
    assert z.shape == (1, 16, 4, 4, 4) and z.dtype == torch.float32
    vae = autoencoder.vae
    cfg = vae.config
    with torch.no_grad():
        raw = vae.encode(video.permute(0, 2, 1, 3, 4) * 2 - 1).latent_dist.mean
    mean = torch.tensor(cfg.latents_mean).view(1, -1, 1, 1, 1)
    std = torch.tensor(cfg.latents_std).view(1, -1, 1, 1, 1)
    torch.testing.assert_close(z, (raw - mean) / std)


def test_wan_decode_inverts_the_normalisation(autoencoder):
    z = torch.randn(1, 16, 4, 4, 4, generator=torch.Generator().manual_seed(10))
    video = autoencoder.decode(z)
    assert video.shape == (1, T, 3, 32, 32)
    assert video.min() >= 0 and video.max() <= 1
    cfg = autoencoder.vae.config
    mean = torch.tensor(cfg.latents_mean).view(1, -1, 1, 1, 1)
    std = torch.tensor(cfg.latents_std).view(1, -1, 1, 1, 1)
    with torch.no_grad():
        ref = autoencoder.vae.decode(z * std + mean).sample
    torch.testing.assert_close(video, ((ref.clamp(-1, 1) + 1) / 2).permute(0, 2, 1, 3, 4))


def test_wan_is_frozen(autoencoder):
    autoencoder.train()
    assert not autoencoder.vae.training
    assert not any(p.requires_grad for p in autoencoder.parameters())
    video = torch.rand(1, 5, 3, 32, 32, requires_grad=True)
    assert not autoencoder.encode(video).requires_grad


def test_wan_errors_and_round_trip(autoencoder, tmp_path):
    with pytest.raises(ValueError, match="T - 1 must be a multiple of 4"):
        autoencoder.encode(torch.rand(1, 12, 3, 32, 32))
    with pytest.raises(ValueError, match=r"\(B, T, 3, H, W\)"):
        autoencoder.encode(torch.rand(1, 13, 32, 32))
    with pytest.raises(FileNotFoundError, match="vae/config.json"):
        WanAutoencoder(path=str(tmp_path))
    autoencoder.save_pretrained(tmp_path)
    loaded = WanAutoencoder.from_pretrained(tmp_path)
    z = torch.randn(1, 16, 2, 4, 4)
    torch.testing.assert_close(loaded.decode(z), autoencoder.decode(z))


# ---- fit with the rest of rlwg ----------------------------------------------------------------------


def test_protocol_conformance(model, autoencoder):
    protocols = pytest.importorskip("rlwg.models.protocols")
    assert isinstance(model, protocols.WorldModel) and model.prediction_type == "velocity"
    assert isinstance(autoencoder, protocols.Autoencoder)
    assert autoencoder.latent_shape(T, H, W) == model.latent_shape(T, H, W) == LATENT


def test_checkpoint_wrapped_blocks_match(model):
    """GRPOModule's activation checkpointing wraps ``model.blocks`` in place: same outputs and grads."""
    from torch.distributed.algorithms._checkpoint.checkpoint_wrapper import checkpoint_wrapper

    x_t, sigma, context, actions = _inputs(11)
    out = model(x_t, sigma, context, actions)
    out.square().mean().backward()
    ref_grads = [p.grad.clone() for p in model.parameters() if p.requires_grad]
    state = {k: v.clone() for k, v in model.state_dict().items()}
    model.zero_grad()
    for i, block in enumerate(model.blocks):
        model.blocks[i] = checkpoint_wrapper(block)
    wrapped = model(x_t, sigma, context, actions)
    wrapped.square().mean().backward()
    torch.testing.assert_close(wrapped, out)
    for g, p in zip(ref_grads, (p for p in model.parameters() if p.requires_grad)):
        torch.testing.assert_close(p.grad, g)
    assert model.state_dict().keys() == state.keys()


def test_sde_rollout_log_probs_are_reproduced(model, autoencoder):
    """rlwg's sampler drives the Cosmos model: the update's recomputed log-probs equal the stored ones."""
    rollout_mod = pytest.importorskip("rlwg.diffusion.rollout")
    sde_mod = pytest.importorskip("rlwg.diffusion.sde")
    frames = torch.rand(1, 3, 32, 32, generator=torch.Generator().manual_seed(12))
    actions = torch.randn(1, 12, 6, generator=torch.Generator().manual_seed(13)) * 0.1
    traj = rollout_mod.rollout(model, autoencoder, frames, actions, 2, num_steps=3, eta=1.0, seed=0)
    assert traj.states.shape == (4, 2, 16, 4, 4, 4) and traj.video.shape == (2, T, 3, 32, 32)
    assert torch.isfinite(traj.log_probs).all()
    # The context frame stays the encoded context through every step.
    torch.testing.assert_close(
        traj.states[-1, :, :, :1], autoencoder.encode(frames[:, None]).expand(2, -1, -1, -1, -1)
    )
    for k in range(3):
        mean, std = rollout_mod.recompute_transition(model, traj, k)
        log_prob = sde_mod.transition_log_prob(traj.states[k + 1], mean, std)
        torch.testing.assert_close(log_prob, traj.log_probs[k], rtol=1e-4, atol=1e-4)


def test_one_diffusers_folder_holds_both_and_mismatched_vae_config_is_named(model, autoencoder, tmp_path):
    model.save_pretrained(tmp_path / "pipe")
    autoencoder.save_pretrained(tmp_path / "pipe")
    assert {p.name for p in (tmp_path / "pipe").iterdir()} == {"transformer", "vae", "action_embedder"}
    ae = WanAutoencoder(path=str(tmp_path / "pipe"))
    wm = CosmosActionWorldModel(path=str(tmp_path / "pipe"))
    assert ae.latent_shape(T, H, W) == wm.latent_shape(T, H, W)

    from diffusers import AutoencoderKLWan

    AutoencoderKLWan(
        base_dim=3, z_dim=16, dim_mult=[1, 1, 1, 1], num_res_blocks=1, latents_mean=[0.0] * 4
    ).save_pretrained(tmp_path / "bad" / "vae")
    with pytest.raises(ValueError, match="z_dim=16"):
        WanAutoencoder.from_pretrained(tmp_path / "bad")


def test_bfloat16_weights_track_float32(model):
    """``torch_dtype="bfloat16"`` (the checkpoint's dtype): same architecture and output to bf16 precision."""
    half = CosmosActionWorldModel("cosmos_tiny", torch_dtype="bfloat16").eval()
    half.load_state_dict({k: v.to(torch.bfloat16) for k, v in model.state_dict().items()})
    assert all(p.dtype == torch.bfloat16 for p in half.parameters() if p.is_floating_point())
    x_t, sigma, context, actions = _inputs(14)
    with torch.no_grad():
        ref = model(x_t, sigma, context, actions)
        out = half(x_t, sigma, context, actions)
    err = (out.float() - ref).norm() / ref.norm()
    assert err < 0.05, float(err)
    with pytest.raises(ValueError, match="torch_dtype must be one of"):
        CosmosActionWorldModel("cosmos_tiny", torch_dtype="fp8")
