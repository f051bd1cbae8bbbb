import pytest
import torch

from rlwg.models import (
    ACTIONDIT_PRESETS,
    ActionDiT,
    ActionDiT_CPU,
    Autoencoder,
    PixelAutoencoder,
    WorldModel,
    load_pretrained,
    read_pretrained_config,
    save_pretrained,
)


def _randomise(model: torch.nn.Module) -> torch.nn.Module:
    # adaLN-Zero makes a fresh model output exactly 0; give every weight a value so that the
    # conditioning paths can be observed.
    torch.manual_seed(1)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0, 0.05)
    return model.eval()


def _inputs(B=2, C=3, T=13, h=16, w=16, temporal_compression=1):
    Tl = 1 + (T - 1) // temporal_compression
    x = torch.randn(B, C, Tl, h, w)
    sigma = torch.rand(B, Tl)
    sigma[:, 0] = 0
    ctx = torch.randn(B, C, 1, h, w)
    actions = torch.randn(B, T - 1, 6) * 0.3
    return x, sigma, ctx, actions


@pytest.mark.parametrize(
    "kwargs, T, H, W",
    [
        (dict(patch_size=8, dim=48, depth=1, heads=2), 13, 64, 64),
        (dict(patch_size=4, dim=32, depth=2, heads=2, attention="full"), 5, 16, 24),
        (dict(patch_size=2, dim=32, depth=1, heads=4, latent_channels=16, spatial_compression=8), 13, 64, 32),
        (dict(patch_size=2, dim=32, depth=1, heads=2, temporal_compression=4), 13, 16, 16),
    ],
)
def test_shapes_for_several_sizes(kwargs, T, H, W):
    model = _randomise(ActionDiT(**kwargs))
    C, Tl, h, w = model.latent_shape(T, H, W)
    assert C == kwargs.get("latent_channels", 3)
    assert Tl == 1 + (T - 1) // kwargs.get("temporal_compression", 1)
    assert (h, w) == (H // kwargs.get("spatial_compression", 1), W // kwargs.get("spatial_compression", 1))
    x, sigma, ctx, actions = _inputs(2, C, T, h, w, kwargs.get("temporal_compression", 1))
    out = model(x, sigma, ctx, actions)
    assert out.shape == x.shape
    assert torch.isfinite(out).all()


def test_presets_are_registered_and_cpu_preset_is_a_few_million_parameters():
    assert set(ACTIONDIT_PRESETS) == {"ActionDiT_CPU", "ActionDiT_S", "ActionDiT_B"}
    n = sum(p.numel() for p in ActionDiT_CPU().parameters())
    assert 2e6 < n < 8e6


def test_fresh_model_predicts_zero_and_satisfies_protocol():
    model = ActionDiT_CPU(dim=48, depth=1, heads=2)
    assert isinstance(model, WorldModel) and model.prediction_type == "velocity"
    assert isinstance(PixelAutoencoder(), Autoencoder)
    x, sigma, ctx, actions = _inputs(h=64, w=64)
    assert torch.equal(model(x, sigma, ctx, actions), torch.zeros_like(x))


def test_frame_replacement_ignores_the_noisy_context_frame():
    model = _randomise(ActionDiT(patch_size=4, dim=32, depth=2, heads=2))
    x, sigma, ctx, actions = _inputs()
    x2 = x.clone()
    x2[:, :, 0] = torch.randn_like(x2[:, :, 0]) * 5
    torch.testing.assert_close(model(x, sigma, ctx, actions), model(x2, sigma, ctx, actions))
    ctx2 = ctx + 1.0
    assert not torch.allclose(model(x, sigma, ctx, actions), model(x, sigma, ctx2, actions))


def test_actions_condition_the_output_and_the_mask_drops_them():
    model = _randomise(ActionDiT(patch_size=4, dim=32, depth=2, heads=2))
    x, sigma, ctx, actions = _inputs()
    other = actions.flip(0)
    assert not torch.allclose(model(x, sigma, ctx, actions), model(x, sigma, ctx, other))
    drop = torch.zeros(2, dtype=torch.bool)
    torch.testing.assert_close(
        model(x, sigma, ctx, actions, action_mask=drop), model(x, sigma, ctx, other, action_mask=drop)
    )
    keep = torch.ones(2, dtype=torch.bool)
    torch.testing.assert_close(model(x, sigma, ctx, actions, action_mask=keep), model(x, sigma, ctx, actions))


def test_batch_elements_are_independent():
    model = _randomise(ActionDiT(patch_size=4, dim=32, depth=2, heads=2))
    x, sigma, ctx, actions = _inputs(B=3)
    full = model(x, sigma, ctx, actions)
    one = model(x[1:2], sigma[1:2], ctx[1:2], actions[1:2])
    torch.testing.assert_close(full[1:2], one, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(sigma=torch.zeros(2, 12)), "sigma must be"),
        (dict(actions=torch.zeros(2, 11, 6)), "actions must be"),
        (dict(ctx=torch.zeros(2, 3, 2, 16, 16)), "context_latent"),
        (dict(x=torch.zeros(2, 4, 13, 16, 16)), "x_t must be"),
        (dict(x=torch.zeros(2, 3, 13, 18, 16)), "not divisible"),
    ],
)
def test_bad_inputs_raise_clear_errors(change, match):
    model = ActionDiT(patch_size=4, dim=32, depth=1, heads=2)
    x, sigma, ctx, actions = _inputs()
    args = dict(x=x, sigma=sigma, ctx=ctx, actions=actions) | change
    with pytest.raises(ValueError, match=match):
        model(args["x"], args["sigma"], args["ctx"], args["actions"])
    with pytest.raises(ValueError, match="bool"):
        model(x, sigma, ctx, actions, action_mask=torch.ones(2))
    with pytest.raises(ValueError, match="divisible"):
        model.latent_shape(13, 30, 32)
    with pytest.raises(ValueError, match="attention must be"):
        ActionDiT(attention="axial")


def test_pixel_autoencoder_round_trip_and_range():
    ae = PixelAutoencoder()
    video = torch.rand(2, 13, 3, 8, 8)
    z = ae.encode(video)
    assert z.shape == (2, 3, 13, 8, 8) == (2, *ae.latent_shape(13, 8, 8))
    assert z.min() >= -1 and z.max() <= 1
    torch.testing.assert_close(z[:, :, 4], video[:, 4] * 2 - 1)
    torch.testing.assert_close(ae.decode(z), video)
    assert ae.decode(torch.full_like(z, 3.0)).max() == 1.0
    with pytest.raises(ValueError, match=r"\(B, T, 3, H, W\)"):
        ae.encode(torch.rand(2, 3, 8, 8))


def test_save_and_load_pretrained_round_trip(tmp_path):
    model = _randomise(ActionDiT_CPU(dim=48, depth=1, heads=2))
    save_pretrained(model, tmp_path / "m", metadata={"note": 1})
    loaded = load_pretrained(tmp_path / "m.safetensors")
    assert read_pretrained_config(tmp_path / "m")["note"] == 1
    for (k, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        torch.testing.assert_close(b, a.half().float(), msg=k)
    assert loaded.config == model.config and loaded.config["dim"] == 48
    with pytest.raises(FileNotFoundError, match="shipped names"):
        load_pretrained("no_such_model")


def test_a_difference_from_a_base_keeps_a_small_update_that_half_precision_rounds_away(tmp_path):
    """save_pretrained(base=...) stores model - base in fp16 and load_pretrained adds the base back: an update
    of 1e-5 per weight (one Adam step at lr 1e-5, a subnormal in fp16) survives to within 4e-8, where the
    fp16 weights lose half of it or more; a changed base is refused by name."""
    base = _randomise(ActionDiT_CPU(dim=48, depth=1, heads=2))
    save_pretrained(base, tmp_path / "base")
    base = load_pretrained(tmp_path / "base")  # the base as it is stored (fp16 values)
    g = torch.Generator().manual_seed(1)
    step = {k: 1e-5 * torch.randn(v.shape, generator=g).sign() for k, v in base.state_dict().items()}
    policy = load_pretrained(tmp_path / "base")
    with torch.no_grad():
        for k, p in policy.state_dict().items():
            p.add_(step[k])
    save_pretrained(policy, tmp_path / "delta", base=tmp_path / "base", metadata={"iterations": 3})
    save_pretrained(policy, tmp_path / "plain")
    assert read_pretrained_config(tmp_path / "delta")["delta_of"]["name"] == str(tmp_path / "base")
    delta, plain = load_pretrained(tmp_path / "delta"), load_pretrained(tmp_path / "plain")
    for k, b in base.state_dict().items():
        kept = delta.state_dict()[k] - b
        assert (kept - step[k]).abs().max() <= 4e-8, k
    lost = [(plain.state_dict()[k] - b - step[k]).abs().max() for k, b in base.state_dict().items()]
    assert max(lost) > 0.5e-5  # rounding the weights themselves loses half a step or more somewhere
    with torch.no_grad():
        base.state_dict()["final_layer.linear.bias"].add_(1.0)
    save_pretrained(base, tmp_path / "base")  # the base changed after the difference was taken
    with pytest.raises(ValueError, match="is a difference from .*restore that base"):
        load_pretrained(tmp_path / "delta")
    with pytest.raises(ValueError, match="not the same architecture"):
        save_pretrained(ActionDiT_CPU(dim=32, depth=1, heads=2), tmp_path / "x", base=tmp_path / "base")


def _naive_attention(attn, x):
    # x (L, D) float64: per-head softmax(q k^T / sqrt(d)) v with explicit loops over heads
    L, D = x.shape
    h = attn.heads
    d = D // h
    qkv = x @ attn.qkv.weight.T + attn.qkv.bias
    q, k, v = qkv[:, :D], qkv[:, D : 2 * D], qkv[:, 2 * D :]
    out = torch.zeros(L, D, dtype=x.dtype)
    for i in range(h):
        s = slice(i * d, (i + 1) * d)
        w = torch.softmax(q[:, s] @ k[:, s].T / d**0.5, dim=-1)
        out[:, s] = w @ v[:, s]
    return out @ attn.proj.weight.T + attn.proj.bias


def test_factorised_block_matches_a_naive_space_then_time_reference():
    from rlwg.models.action_dit import ActionDiTBlock

    torch.manual_seed(0)
    B, Tl, N, D = 2, 3, 4, 8
    block = ActionDiTBlock(D, heads=2, mlp_ratio=2.0, axes=("space", "time"), adaln_rank=4).double()
    with torch.no_grad():
        for p in block.parameters():
            p.normal_(0, 0.3)
    x = torch.randn(B, Tl, N, D, dtype=torch.float64)
    c = torch.randn(B, Tl, D, dtype=torch.float64)
    a_mod = torch.randn(B, Tl, 9 * D, dtype=torch.float64)
    got = block(x, c, a_mod)

    def ln(z):
        return (z - z.mean(-1, keepdim=True)) / torch.sqrt(z.var(-1, unbiased=False, keepdim=True) + 1e-6)

    lin1, lin2 = block.adaLN_modulation[1], block.adaLN_modulation[2]
    silu = c * torch.sigmoid(c)
    mod = (silu @ lin1.weight.T) @ lin2.weight.T + lin2.bias + a_mod  # (B, T', 9D)
    m = [mod[..., i * D : (i + 1) * D] for i in range(9)]
    ref = x.clone()
    for b in range(B):
        h = ln(ref[b]) * (1 + m[1][b][:, None]) + m[0][b][:, None]  # space: each frame on its own
        out = torch.stack([_naive_attention(block.attns[0], h[f]) for f in range(Tl)])
        ref[b] = ref[b] + m[2][b][:, None] * out
        h = ln(ref[b]) * (1 + m[4][b][:, None]) + m[3][b][:, None]  # time: each position on its own
        out = torch.stack([_naive_attention(block.attns[1], h[:, n]) for n in range(N)], dim=1)
        ref[b] = ref[b] + m[5][b][:, None] * out
        h = ln(ref[b]) * (1 + m[7][b][:, None]) + m[6][b][:, None]
        fc1, fc2 = block.mlp[0], block.mlp[2]
        ref[b] = ref[b] + m[8][b][:, None] * (
            torch.nn.functional.gelu(h @ fc1.weight.T + fc1.bias, approximate="tanh") @ fc2.weight.T
            + fc2.bias
        )
    torch.testing.assert_close(got, ref, rtol=1e-10, atol=1e-10)


def _fresh_context_edm(s=0.5):
    # A fresh model (adaLN-Zero, zero output layer) has F = 0: only the preconditioning acts.
    return ActionDiT(patch_size=4, dim=32, depth=1, heads=2, parametrisation="context_edm", residual_std=s)


def test_context_edm_at_zero_output_is_the_gaussian_posterior_mean():
    # Independent float64 reference: x0 = c + r, r ~ N(0, s^2), x_t = (1 - t) x0 + t eps, so
    # E[x0 | x_t, c] = c + (1 - t) s^2 / ((1 - t)^2 s^2 + t^2) * (x_t - (1 - t) c).
    s = 0.5
    model = _fresh_context_edm(s).eval()
    x, sigma, ctx, actions = _inputs(2, 3, 5, 8, 8)
    sigma[:, 1:] = torch.tensor([0.05, 0.3, 0.7, 1.0])
    with torch.no_grad():
        v = model(x, sigma, ctx, actions).double()
    t = sigma.double()[:, None, :, None, None]
    x64, c64 = x.double(), ctx.double()
    posterior = c64 + (1 - t) * s**2 / ((1 - t) ** 2 * s**2 + t**2) * (x64 - (1 - t) * c64)
    x0_from_v = x64 - t * v  # x0 implied by a velocity at time t
    torch.testing.assert_close(x0_from_v[:, :, 1:], posterior[:, :, 1:], rtol=1e-5, atol=1e-5)
    assert torch.equal(v[:, :, 0], torch.zeros_like(v[:, :, 0]))  # the clean context frame


def test_context_edm_zero_output_ode_samples_context_plus_scaled_noise():
    # Known exact answer: the probability-flow ODE of the Gaussian prior maps eps to c + s * eps.
    from rlwg.diffusion import ode_step

    s = 0.5
    model = _fresh_context_edm(s).eval()
    _, _, ctx, actions = _inputs(1, 3, 5, 8, 8)
    eps = torch.randn(1, 3, 5, 8, 8, dtype=torch.float64)
    x = torch.cat([ctx.double(), eps[:, :, 1:]], dim=2)
    ts = torch.linspace(1.0, 0.0, 2001, dtype=torch.float64)
    with torch.no_grad():
        for k in range(len(ts) - 1):
            sigma = torch.full((1, 5), float(ts[k]))
            sigma[:, 0] = 0
            v = model(x.float(), sigma, ctx, actions).double()
            x = ode_step(v, x, ts[k], ts[k + 1]).x_next
    expected = ctx.double() + s * eps
    torch.testing.assert_close(x[:, :, 1:], expected[:, :, 1:], rtol=0, atol=5e-3)


def test_context_edm_loss_is_unit_weighted_in_the_raw_output():
    # With EDM weighting at sigma_data = s, weight * ||v_hat - v||^2 = ||F - F_target||^2, where the
    # raw-output target is (x0 - x0_skip) / c_out (computed here from its definition in float64).
    from rlwg.training.sft import edm_velocity_weight

    s = 0.4
    model = _randomise(_fresh_context_edm(s))
    x0 = torch.randn(2, 3, 5, 8, 8)
    eps = torch.randn_like(x0)
    t = torch.tensor([0.2, 0.8])
    sigma = t[:, None].repeat(1, 5)
    sigma[:, 0] = 0
    x_t = (1 - sigma[:, None, :, None, None]) * x0 + sigma[:, None, :, None, None] * eps
    _, _, _, actions = _inputs(2, 3, 5, 8, 8)
    with torch.no_grad():
        v_hat = model(x_t, sigma, x0[:, :, :1], actions).double()
        model.parametrisation = "velocity"  # the same network's raw output F
        F_raw = model(x_t, sigma, x0[:, :, :1], actions).double()
    tt = t.double()[:, None, None, None, None]
    c, X0, Xt = x0[:, :, :1].double(), x0.double(), x_t.double()
    denom = (1 - tt) ** 2 * s**2 + tt**2
    skip = c + (1 - tt) * s**2 / denom * (Xt - (1 - tt) * c)
    F_target = (X0 - skip) / (s * tt / denom.sqrt())
    lhs = edm_velocity_weight(t.double(), s)[:, None, None, None, None] * (v_hat - (eps.double() - X0)) ** 2
    rhs = (F_raw - F_target) ** 2
    torch.testing.assert_close(lhs[:, :, 1:], rhs[:, :, 1:], rtol=1e-4, atol=1e-4)


def test_context_edm_round_trips_through_save_pretrained(tmp_path):
    model = _randomise(_fresh_context_edm(0.3))
    save_pretrained(model, tmp_path / "m", dtype=torch.float32)
    loaded = load_pretrained(tmp_path / "m").eval()
    assert loaded.parametrisation == "context_edm" and loaded.residual_std == 0.3
    x, sigma, ctx, actions = _inputs(1, 3, 5, 8, 8)
    with torch.no_grad():
        torch.testing.assert_close(loaded(x, sigma, ctx, actions), model(x, sigma, ctx, actions))
    with pytest.raises(ValueError, match="parametrisation"):
        ActionDiT(parametrisation="x0")


def test_pluecker_rays_hold_every_point_of_the_commanded_ray():
    # Independent of the implementation: a pixel at depth z in camera t lies at X = R_t z K^-1 p + t_t in
    # camera 0 (docs/conventions.md), and every point X of a Pluecker line (d, m) has X x d = m.
    from rlwg.geometry import actions_to_poses, default_intrinsics
    from rlwg.models.action_dit import pluecker_rays

    torch.manual_seed(0)
    B, T, h, w = 2, 13, 8, 12
    actions = torch.randn(B, T - 1, 6, dtype=torch.float64) * 0.4
    rays = pluecker_rays(actions, T, h, w, hfov_deg=70.0).double()  # (B, 6, T, h, w)
    assert rays.shape == (B, 6, T, h, w)
    d, m = rays[:, :3], rays[:, 3:]
    assert torch.allclose(d.norm(dim=1), torch.ones(B, T, h, w, dtype=torch.float64), atol=1e-5)
    assert m[:, :, 0].abs().max() < 1e-6  # the context camera sits at the origin
    R, t = actions_to_poses(actions)  # (B, 12, 3, 3), (B, 12, 3)
    K = default_intrinsics(h, w, 70.0).double()
    for b, frame, i, j in [(0, 1, 0, 0), (1, 5, 7, 11), (0, 12, 3, 6), (1, 9, 4, 2)]:
        z = 0.5 + 3 * torch.rand(1, dtype=torch.float64)
        p = torch.tensor([j, i, 1.0], dtype=torch.float64)
        X = R[b, frame - 1] @ (z * torch.linalg.solve(K, p)) + t[b, frame - 1]
        assert torch.allclose(torch.linalg.cross(X, d[b, :, frame, i, j]), m[b, :, frame, i, j], atol=1e-5)
        direction = (X - t[b, frame - 1]) / (X - t[b, frame - 1]).norm()
        assert torch.allclose(direction, d[b, :, frame, i, j], atol=1e-5)


def test_pluecker_rays_take_the_last_pose_of_each_latent_frame():
    from rlwg.models.action_dit import pluecker_rays

    actions = torch.zeros(1, 12, 6)
    actions[0, 3::4, 0] = torch.tensor([1.0, 2.0, 3.0])  # x of pixel frames 4, 8, 12
    rays = pluecker_rays(actions, 4, 2, 2, hfov_deg=60.0)  # 4 latent frames of 4 pixel frames
    moments = rays[0, 3:, :, 0, 0]  # (3, 4): t x d with t = (x, 0, 0)
    d = rays[0, :3, :, 0, 0]
    for k, x in enumerate([0.0, 1.0, 2.0, 3.0]):
        expected = torch.linalg.cross(torch.tensor([x, 0.0, 0.0]), d[:, k])
        assert torch.allclose(moments[:, k], expected, atol=1e-6)


def test_camera_rays_grow_exported_weights_without_changing_the_function(tmp_path):
    base = _randomise(ActionDiT(patch_size=8, dim=48, depth=2, heads=2))
    save_pretrained(base, tmp_path / "base", dtype=torch.float32)
    grown = load_pretrained(tmp_path / "base", grow={"camera_rays": True})
    assert grown.camera_rays and grown.config["camera_rays"] is True
    x, sigma, ctx, actions = _inputs()
    with torch.no_grad():
        assert torch.equal(grown(x, sigma, ctx, actions), base(x, sigma, ctx, actions))
        grown.ray_embed.weight.normal_(0, 0.05)
        moved = grown(x, sigma, ctx, actions)
        assert (moved - base(x, sigma, ctx, actions)).abs().max() > 1e-3  # the rays now act
        # a dropped action drops its rays: the grown model's unconditional output is the base model's
        keep = torch.tensor([True, False])
        out = grown(x, sigma, ctx, actions, action_mask=keep)
        ref = base(x, sigma, ctx, actions, action_mask=keep)
        assert torch.allclose(out[1], ref[1], atol=1e-6) and not torch.allclose(out[0], ref[0], atol=1e-3)
    save_pretrained(grown, tmp_path / "grown", dtype=torch.float32)  # the grown model round-trips
    again = load_pretrained(tmp_path / "grown")
    with torch.no_grad():
        assert torch.equal(again(x, sigma, ctx, actions), moved)


def test_grow_refuses_options_that_change_the_function(tmp_path):
    save_pretrained(ActionDiT(patch_size=8, dim=48, depth=1, heads=2), tmp_path / "m")
    with pytest.raises(ValueError, match="only adds modules"):
        load_pretrained(tmp_path / "m", grow={"dim": 64})
    with pytest.raises(ValueError, match="only adds modules"):
        load_pretrained(tmp_path / "m", grow={"camera_rays": False})
    with pytest.raises(ValueError, match="camera_rays must be true or false"):
        ActionDiT(camera_rays="yes")


def test_context_x_predicts_the_clean_residual_and_its_velocity_implies_it():
    # x-prediction: the x0 implied by the velocity (x_t - t v) is c + s F for the raw output F, at every t,
    # computed here in float64 from the same network run with the "velocity" parametrisation (v = F).
    s = 0.4
    model = _randomise(ActionDiT(patch_size=4, dim=32, depth=1, heads=2, parametrisation="context_x",
                                 residual_std=s))  # fmt: skip
    x, sigma, ctx, actions = _inputs(2, 3, 5, 8, 8)
    sigma[:, 1:] = torch.tensor([0.02, 0.3, 0.7, 1.0])
    with torch.no_grad():
        v = model(x, sigma, ctx, actions).double()
        model.parametrisation = "velocity"
        F_raw = model(x, sigma, ctx, actions).double()
    t = sigma.double()[:, None, :, None, None]
    x0_from_v = x.double() - t * v
    expected = ctx.double() + s * F_raw
    torch.testing.assert_close(x0_from_v[:, :, 1:], expected[:, :, 1:], rtol=1e-5, atol=1e-5)
    assert torch.equal(v[:, :, 0], torch.zeros_like(v[:, :, 0]))  # the clean context frame


def test_context_x_at_zero_output_samples_the_context_frame_exactly():
    # Known exact answer: with F = 0 every step's clean estimate is the context, so one Euler step of the
    # ODE from any x_t to t = 0 lands on it, whatever the noise.
    from rlwg.diffusion import ode_step

    model = ActionDiT(patch_size=4, dim=32, depth=1, heads=2, parametrisation="context_x").eval()
    x, _, ctx, actions = _inputs(1, 3, 5, 8, 8)
    sigma = torch.full((1, 5), 0.6)
    sigma[:, 0] = 0
    with torch.no_grad():
        v = model(x, sigma, ctx, actions)
    x_next = ode_step(v.double(), x.double(), 0.6, 0.0).x_next
    torch.testing.assert_close(x_next[:, :, 1:], ctx.double().expand_as(x_next[:, :, 1:]), rtol=0, atol=1e-6)


def test_a_new_parametrisation_keeps_the_trunk_and_restarts_the_output_layer(tmp_path):
    base = _randomise(ActionDiT(patch_size=8, dim=48, depth=2, heads=2, parametrisation="context_edm"))
    save_pretrained(base, tmp_path / "base", dtype=torch.float32)
    x_model = load_pretrained(tmp_path / "base", parametrisation="context_x")
    assert x_model.parametrisation == "context_x" and x_model.config["parametrisation"] == "context_x"
    head = ("final_layer.linear.weight", "final_layer.linear.bias")
    state, saved = x_model.state_dict(), base.state_dict()
    assert all(torch.count_nonzero(state[k]) == 0 for k in head)
    assert all(torch.equal(v, saved[k]) for k, v in state.items() if k not in head)
    # the same parametrisation as saved changes nothing
    same = load_pretrained(tmp_path / "base", parametrisation="context_edm")
    assert all(torch.equal(v, saved[k]) for k, v in same.state_dict().items())
    with pytest.raises(ValueError, match="parametrisation"):
        load_pretrained(tmp_path / "base", parametrisation="x0")
