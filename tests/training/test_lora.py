"""LoRA through peft for GRPO (``rlwg.training.lora``, ``GRPOModule(lora=...)``) on tiny models, CPU.

The references are independent of the code under test: a deep copy of the network taken before the
adapters were injected (what "adapters off" must reproduce bit for bit), a hand-written float64 merge
``W + (alpha / r) B A`` (what the export must equal), and parameter counts worked out from the
architecture by hand (the memory claim).
"""

import copy
import re
from pathlib import Path

import pytest
import torch
import yaml
from torch.utils.data import DataLoader

from rlwg.diffusion import recompute_transition

pytest.importorskip("peft")

from grpo_testing import Brightness as BrightnessBase
from grpo_testing import RandomContexts, assert_fsdp2_matches_single_device, cpu_trainer, grpo_module  # noqa: E402

from rlwg.diffusion import transition_log_prob  # noqa: E402
from rlwg.models import ActionDiT, PixelAutoencoder, load_pretrained  # noqa: E402
from rlwg.rewards.registry import register_reward  # noqa: E402
from rlwg.training.common import build_adamw  # noqa: E402
from rlwg.training.grpo import GRPOModule  # noqa: E402
from rlwg.training.lora import (  # noqa: E402
    LoRAConfig,
    adapters_disabled,
    add_lora,
    as_lora_config,
    export_merged,
    has_lora,
    merged_copy,
)
from rlwg.training.options import AdamWOptions  # noqa: E402

T, H, W = 3, 8, 8  # frames (context + 2), pixels
D, DEPTH, RANK, ALPHA = 32, 2, 4, 8.0


def _tiny_dit(seed: int = 0) -> ActionDiT:
    """A 2-block ActionDiT whose zero-initialised branches are perturbed, so every block does something."""
    torch.manual_seed(seed)
    model = ActionDiT(dim=D, depth=DEPTH, heads=2, patch_size=4, adaln_rank=8)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return model.eval()


def _inputs(B: int = 2, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    x_t = torch.randn(B, 3, T, H, W, generator=g)  # (B, C, T', h, w)
    sigma = torch.rand(B, T, generator=g)  # (B, T')
    context = torch.randn(B, 3, 1, H, W, generator=g)  # (B, C, 1, h, w)
    actions = torch.randn(B, T - 1, 6, generator=g)  # (B, T-1, 6)
    return x_t, sigma, context, actions


def _train_a_few_steps(model, steps: int = 3, lr: float = 1e-2) -> None:
    opt = build_adamw([model], AdamWOptions(lr=lr, weight_decay=0.1))
    x_t, sigma, context, actions = _inputs(seed=5)
    for _ in range(steps):
        loss = (model(x_t, sigma, context, actions) - 0.3).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()


def _lora(**kw) -> LoRAConfig:
    return LoRAConfig(rank=RANK, alpha=ALPHA, **kw)


# ---------------------------------------------------------------------------------------------- the layer


def test_at_init_the_adapted_model_equals_the_base_model_exactly():
    base = _tiny_dit()
    model = add_lora(copy.deepcopy(base), _lora())
    assert has_lora(model) and not has_lora(base)
    for name, p in model.named_parameters():
        if "lora_B" in name:
            assert torch.count_nonzero(p) == 0, name
    with torch.no_grad():
        assert torch.equal(model(*_inputs()), base(*_inputs()))


def test_default_targets_are_the_block_attention_and_mlp_linears():
    model = add_lora(_tiny_dit(), _lora())
    trained = {n for n, p in model.named_parameters() if p.requires_grad}
    layer = re.compile(r"blocks\.\d\.(attns\.[01]\.(qkv|proj)|mlp\.[02])\.lora_[AB]\.default\.weight")
    assert trained and all(layer.fullmatch(n) for n in trained), sorted(trained)
    # 2 attentions (space, time) x (qkv, proj) + 2 MLP linears, each with A and B, per block
    assert len(trained) == DEPTH * (2 * 2 + 2) * 2


def test_adapters_off_is_the_original_network_after_training():
    base = _tiny_dit()
    model = add_lora(copy.deepcopy(base), _lora(modules_to_save=["action_embedder"]))
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    _train_a_few_steps(model)
    inputs = _inputs()
    with torch.no_grad():
        adapted = model(*inputs)
        assert not torch.allclose(adapted, base(*inputs), atol=1e-3), "training must move the policy"
        flags = {n: p.requires_grad for n, p in model.named_parameters()}
        with adapters_disabled(model):
            assert torch.equal(model(*inputs), base(*inputs))
        assert {n: p.requires_grad for n, p in model.named_parameters()} == flags
        assert torch.equal(model(*inputs), adapted), "leaving the block switches the adapters back on"
    for name, p in model.named_parameters():
        changed = not torch.equal(p, before[name])
        trainable = "lora_" in name or "modules_to_save" in name
        # the null-action embedding is read only under classifier-free dropout, so it gets no gradient here
        assert changed == (trainable and not name.endswith(".null")), (name, changed)


def test_merge_matches_a_hand_written_float64_merge_and_the_adapted_model():
    base = _tiny_dit()
    model = add_lora(copy.deepcopy(base), _lora())
    _train_a_few_steps(model)
    state = model.state_dict()
    by_hand = {}
    for key in base.state_dict():
        stem, _, kind = key.rpartition(".")
        if f"{stem}.base_layer.{kind}" not in state:
            by_hand[key] = state[key]
            continue
        w = state[f"{stem}.base_layer.{kind}"].double()
        if kind == "weight":
            A = state[f"{stem}.lora_A.default.weight"].double()  # (r, in)
            B = state[f"{stem}.lora_B.default.weight"].double()  # (out, r)
            w = w + (ALPHA / RANK) * B @ A  # (out, in)
        by_hand[key] = w.float()
    reference = copy.deepcopy(base)
    reference.load_state_dict(by_hand)
    merged = merged_copy(model)
    assert not has_lora(merged) and has_lora(model)
    assert sorted(merged.state_dict()) == sorted(base.state_dict())
    inputs = _inputs()
    with torch.no_grad():
        adapted = model(*inputs)
        torch.testing.assert_close(merged(*inputs), reference(*inputs), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(merged(*inputs), adapted, rtol=1e-5, atol=1e-5)


def test_bad_input_raises_clear_errors(monkeypatch):
    with pytest.raises(ValueError, match="rank"):
        LoRAConfig(rank=0)
    with pytest.raises(ValueError, match="alpha"):
        LoRAConfig(alpha=0.0)
    with pytest.raises(ValueError, match="dropout"):
        LoRAConfig(dropout=1.0)
    with pytest.raises(ValueError, match=r"unknown lora key\(s\) \['r'\]"):
        as_lora_config({"r": 4})
    model = add_lora(_tiny_dit(), _lora())
    with pytest.raises(ValueError, match="already holds LoRA"):
        add_lora(model, _lora())
    with pytest.raises(ValueError, match="no LoRA adapters"):
        with adapters_disabled(_tiny_dit()):
            pass
    with pytest.raises(ValueError, match="no default LoRA target modules for Sequential"):
        add_lora(torch.nn.Sequential(torch.nn.Linear(2, 2)), _lora())
    with pytest.raises(ValueError, match=r"modules_to_save \['no_such_module'\] matched no module"):
        add_lora(_tiny_dit(), _lora(modules_to_save=["no_such_module"]))
    with pytest.raises(ValueError, match="reference_device"):
        _grpo(_tiny_dit(), reference_device="cpu")
    monkeypatch.setitem(__import__("sys").modules, "peft", None)
    with pytest.raises(ImportError, match=r"pip install 'rlwg\[lora\]'"):
        add_lora(_tiny_dit(), _lora())


# ---------------------------------------------------------------------------------------------- GRPO


@register_reward("lora_test_brightness", overwrite=True)
class Brightness(BrightnessBase):
    name = "lora_test_brightness"


def _grpo(world_model, **overrides) -> GRPOModule:
    kwargs = dict(
        world_model=world_model,
        autoencoder=PixelAutoencoder(),
        geometry_evaluator=None,
        rewards=["lora_test_brightness"],
        group_size=4,
        lora=_lora(),
        sampler={"num_steps": 3, "shift": 1.0},
        update={"kl_beta": 0.5, "lr": 0.001},
    )
    return grpo_module(kwargs, **overrides)


def test_first_update_has_ratio_one_and_zero_kl_then_only_the_policy_moves():
    module = _grpo(_tiny_dit())
    assert module.reference is None
    batch = next(iter(DataLoader(RandomContexts(T, H, W), batch_size=1)))
    traj = module.sample(batch, 4, module.context_seeds(batch, 0, 0))
    rows = torch.arange(4)
    module.world_model.eval()
    refs = []
    for k in range(3):
        ks = torch.full((4,), k)
        mean, std = recompute_transition(module.world_model, traj, ks, rows)
        ref_mean = module.reference_mean(traj, ks, rows)
        log_prob = transition_log_prob(traj.states[k + 1, rows], mean, std)
        assert torch.equal(torch.exp(log_prob - traj.log_probs[k, rows]), torch.ones(4))
        assert torch.equal(mean, ref_mean)
        refs.append((mean, ref_mean))
    advantages = torch.tensor([1.0, -1.0, 0.5, -0.5])
    steps = torch.arange(2).expand(4, 2)
    opt = module.configure_optimizers()
    opt.zero_grad()
    diag = module.update_policy(
        traj, advantages, torch.ones(4, dtype=torch.bool), steps, backward=torch.Tensor.backward
    )
    assert diag["kl_ref"] == 0.0 and diag["ratio_mean"] == 1.0
    opt.step()
    for k, (mean_before, ref_before) in enumerate(refs):
        ks = torch.full((4,), k)
        mean, _ = recompute_transition(module.world_model, traj, ks, rows)
        ref_mean = module.reference_mean(traj, ks, rows)
        assert torch.equal(ref_mean, ref_before), "the reference must not move"
        assert not torch.equal(mean, mean_before), "the policy must move"


def test_two_grpo_iterations_train_only_the_adapters():
    base = _tiny_dit()
    module = _grpo(copy.deepcopy(base))
    cpu_trainer(2).fit(module, DataLoader(RandomContexts(T, H, W), batch_size=1))
    assert module.global_step == 2
    assert module.trainer.callback_metrics["kl_ref"] > 0, "iteration 2 sees the policy moved by step 1"
    opt = module.trainer.optimizers[0]
    in_opt = {id(p) for group in opt.param_groups for p in group["params"]}
    names = {n for n, p in module.world_model.named_parameters() if id(p) in in_opt}
    assert names and all(".lora_" in n for n in names)
    state = module.world_model.state_dict()
    for key, value in base.state_dict().items():
        stem, _, kind = key.rpartition(".")
        stored = state.get(key, state.get(f"{stem}.base_layer.{kind}"))
        assert torch.equal(stored, value), f"base weight {key} changed"
    assert any(torch.count_nonzero(v) for k, v in state.items() if "lora_B" in k)


def test_fsdp2_one_process_matches_single_device_with_lora(monkeypatch):
    def fit(strategy):
        module = _grpo(_tiny_dit(), activation_checkpointing=True)
        cpu_trainer(2, strategy=strategy).fit(module, DataLoader(RandomContexts(T, H, W), batch_size=1))
        return module

    assert_fsdp2_matches_single_device(fit, monkeypatch)


def _storage_numel(module: GRPOModule) -> int:
    """Elements held by the distinct parameter storages of the module."""
    seen, total = set(), 0
    for p in module.parameters():
        ptr = p.untyped_storage().data_ptr()
        if ptr not in seen:
            seen.add(ptr)
            total += p.numel()
    return total


def test_no_second_copy_of_the_weights_is_held():
    base_numel = sum(p.numel() for p in _tiny_dit().parameters())
    # per block: 2 attentions x (qkv D -> 3D, proj D -> D) and the MLP (D -> 4D, 4D -> D); r (in + out) each
    adapter_numel = DEPTH * RANK * (2 * ((D + 3 * D) + (D + D)) + (D + 4 * D) + (4 * D + D))
    full = _grpo(_tiny_dit(), lora=None)
    assert _storage_numel(full) == 2 * base_numel  # policy + frozen reference copy
    lora = _grpo(_tiny_dit())
    assert lora.reference is None
    assert _storage_numel(lora) == base_numel + adapter_numel
    assert sum(p.numel() for p in lora.policy_parameters()) == adapter_numel
    # modules trained in full hold a second copy of those modules only
    kept = _grpo(_tiny_dit(), lora=_lora(modules_to_save=["action_embedder"]))
    embedder_numel = sum(p.numel() for p in _tiny_dit().action_embedder.parameters())
    assert _storage_numel(kept) == base_numel + adapter_numel + embedder_numel


def test_resume_repeats_the_uninterrupted_lora_run(tmp_path):
    from lightning.pytorch.callbacks import ModelCheckpoint

    from rlwg.data.loader import ResumableDataLoader

    def run(max_steps, ckpt_path=None, save=False):
        module = _grpo(_tiny_dit())
        callbacks = [ModelCheckpoint(dirpath=tmp_path, every_n_train_steps=1, save_top_k=-1)] if save else []
        loader = ResumableDataLoader(RandomContexts(T, H, W), batch_size=1, shuffle=True, seed=3)
        trainer = cpu_trainer(
            max_steps, callbacks=callbacks, enable_checkpointing=save, default_root_dir=tmp_path
        )
        trainer.fit(module, loader, ckpt_path=ckpt_path)
        return module

    full = run(3, save=True)
    resumed = run(3, ckpt_path=str(tmp_path / "epoch=0-step=1.ckpt"))
    for (name, a), b in zip(full.world_model.state_dict().items(), resumed.world_model.state_dict().values()):
        assert torch.equal(a, b), name


def test_merged_export_loads_as_a_plain_model_and_matches(tmp_path):
    from rlwg.models import load_world_model

    module = _grpo(_tiny_dit(), export_path=str(tmp_path / "grpo_lora"))
    cpu_trainer(2).fit(module, DataLoader(RandomContexts(T, H, W), batch_size=1))
    weights = tmp_path / "grpo_lora.safetensors"
    assert weights.is_file() and has_lora(module.world_model)
    loaded = load_pretrained(weights)
    assert type(loaded) is ActionDiT and not has_lora(loaded)
    inputs = _inputs()
    with torch.no_grad():
        adapted = module.world_model.eval()(*inputs)
        torch.testing.assert_close(loaded(*inputs), adapted, rtol=1e-5, atol=1e-5)
        # the evaluation CLI's loader reads the same file
        torch.testing.assert_close(load_world_model(str(weights))(*inputs), adapted, rtol=1e-5, atol=1e-5)


def test_lora_option_parses_from_the_cli_config(capsys):
    from rlwg.fit import main

    config = str(Path(__file__).resolve().parents[2] / "configs" / "grpo.yaml")
    lora = ["--model.init_args.lora.rank=4", "--model.init_args.lora.alpha=8"]
    with pytest.raises(SystemExit) as done:
        main(["--config", config, *lora, "--print_config"])
    assert done.value.code in (0, None)
    printed = yaml.safe_load(capsys.readouterr().out)["model"]["init_args"]["lora"]
    assert printed["rank"] == 4 and printed["alpha"] == 8.0 and printed["modules_to_save"] is None
    with pytest.raises(SystemExit) as done:
        main(["--config", config, "--model.init_args.lora.r=4"])
    assert done.value.code not in (0, None)
    assert "lora.r" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------- Cosmos


def test_cosmos_defaults_keep_the_action_mlps_in_full_and_export_merged(tmp_path):
    pytest.importorskip("diffusers")
    from rlwg.models.cosmos import CosmosActionWorldModel

    torch.manual_seed(0)
    base = CosmosActionWorldModel("cosmos_tiny").eval()
    model = add_lora(copy.deepcopy(base), LoRAConfig(rank=2, alpha=4.0))
    trained = sorted(n for n, p in model.named_parameters() if p.requires_grad)
    assert all(
        re.fullmatch(
            r"transformer\.transformer_blocks\.\d\.(attn1\.to_(q|k|v|out\.0)|ff\.net\.(0\.proj|2))"
            r"\.lora_[AB]\.default\.weight",
            n,
        )
        or n.startswith("action_embedder.modules_to_save.default.")
        for n in trained
    ), trained
    assert any(n.startswith("action_embedder.") for n in trained)
    assert not any("attn2" in n for n in trained)
    g = torch.Generator().manual_seed(0)
    inputs = (
        torch.randn(1, 16, 4, 8, 8, generator=g),
        torch.rand(1, 4, generator=g),
        torch.randn(1, 16, 1, 8, 8, generator=g),
        torch.randn(1, 12, 6, generator=g),
    )
    with torch.no_grad():
        assert torch.equal(model(*inputs), base(*inputs))
    opt = build_adamw(model.trainable_modules(), AdamWOptions(lr=1e-2))
    for _ in range(2):
        loss = (model(*inputs)[:, :, 1:] - 0.5).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        adapted = model(*inputs)
        assert not torch.allclose(adapted, base(*inputs), atol=1e-4)
        with adapters_disabled(model):
            assert torch.equal(model(*inputs), base(*inputs))
        export_merged(model, tmp_path / "cosmos_lora")
        loaded = CosmosActionWorldModel.from_pretrained(tmp_path / "cosmos_lora").eval()
        torch.testing.assert_close(loaded(*inputs), adapted, rtol=1e-4, atol=1e-5)
