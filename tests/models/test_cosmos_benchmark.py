"""``benchmarks/grpo_step.py``: its FLOP accounting, its mixed-precision optimizer, its budget guard, and
the ``--tiny`` run end to end on the CPU."""

from __future__ import annotations

import copy
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

pytest.importorskip("diffusers")

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def bench(load_benchmark):
    return load_benchmark("grpo_step")


def test_flops_match_torch_flop_counter_on_tiny_cpu(bench):
    """The analytic forward count ``F`` and the update's ``fwd + recompute + bwd = 4F`` against torch's
    FLOP counter on a real CPU forward / backward of the tiny model (math SDPA, which it can count)."""
    from torch.nn.attention import SDPBackend, sdpa_kernel
    from torch.utils.flop_counter import FlopCounterMode

    torch.manual_seed(0)
    model = bench.CosmosActionWorldModel("cosmos_tiny", gradient_checkpointing=True)
    B, Tl, h, w = 2, 4, 16, 16
    x, ctx = torch.randn(B, 16, Tl, h, w), torch.randn(B, 16, 1, h, w)
    sigma, actions = torch.rand(B, Tl), torch.randn(B, 12, 6)
    F = B * bench.transformer_flops(bench.COSMOS_PRESETS["cosmos_tiny"], Tl, h, w)
    with sdpa_kernel(SDPBackend.MATH):
        fwd = FlopCounterMode(display=False)
        with fwd, torch.no_grad():
            model(x, sigma, ctx, actions)
        train = FlopCounterMode(display=False)
        with train:
            model(x, sigma, ctx, actions).square().mean().backward()
    # The count leaves out the action MLPs and the per-frame modulation (under 1 % here).
    assert fwd.get_total_flops() == pytest.approx(F, rel=0.02)
    assert train.get_total_flops() == pytest.approx(4 * F, rel=0.05)


def test_master_weights_sum_bf16_gradients_in_fp32_and_step_like_adamw(bench):
    """bf16 parameters: two backward passes add into fp32 sums equal to the float64 gradient (bf16
    tolerance); the step equals float64 AdamW on those sums and is copied back into the parameters."""
    torch.manual_seed(1)
    net = torch.nn.Sequential(torch.nn.Linear(8, 16), torch.nn.Tanh(), torch.nn.Linear(16, 4)).to(
        torch.bfloat16
    )
    ref = torch.nn.Sequential(torch.nn.Linear(8, 16), torch.nn.Tanh(), torch.nn.Linear(16, 4)).double()
    ref.load_state_dict({k: v.double() for k, v in net.state_dict().items()})
    xs = [torch.randn(32, 8) for _ in range(2)]
    hp = dict(lr=1e-2, betas=(0.9, 0.99), weight_decay=0.1)
    opt = bench.MasterWeights(list(net.parameters()), fused=False, **hp)
    for x in xs:
        net(x.to(torch.bfloat16)).float().square().mean().backward()
        assert all(p.grad is None for p in net.parameters())  # freed by the hook
        ref(x.double()).square().mean().backward()
    for got, p in zip(opt.grads(), ref.parameters()):
        assert got.dtype == torch.float32
        assert (got.double() - p.grad).norm() / p.grad.norm() < 3e-2
    expected = [m.detach().double().clone().requires_grad_(True) for m in opt.master]
    for e, g in zip(expected, opt.grads()):
        e.grad = g.double().clone()
    torch.optim.AdamW(expected, **hp).step()
    opt.step()
    for m, e, p in zip(opt.master, expected, net.parameters()):
        torch.testing.assert_close(m.detach().double(), e.detach(), rtol=1e-6, atol=1e-7)
        assert torch.equal(p.detach(), m.detach().to(torch.bfloat16))
    assert all(float(g.abs().max()) == 0.0 for g in opt.grads())


class _PoolAutoencoder:
    """A stand-in VAE for gradient tests (no VAE cost): 8x average pooling, 4x frames, zero decode."""

    def latent_shape(self, T, H, W):
        return (16, (T - 1) // 4 + 1, H // 8, W // 8)

    def encode(self, video):  # (B, 1, 3, H, W) -> (B, 16, 1, h, w)
        x = torch.nn.functional.avg_pool2d(video[:, 0], 8).mean(1, keepdim=True)  # (B, 1, h, w)
        return x.expand(-1, 16, -1, -1).unsqueeze(2).contiguous()

    def decode(self, latent):  # (N, C, T', h, w) -> (N, 13, 3, 8 h, 8 w)
        N, _, _, h, w = latent.shape
        return torch.zeros(N, 13, 3, 8 * h, 8 * w)


def _tiny_update_problem(bench):
    """The tiny model (fp32), a perturbed frozen reference, a 6-step trajectory of 4 rollouts of it."""
    from rlwg.diffusion import rollout

    torch.manual_seed(0)
    policy = bench.CosmosActionWorldModel("cosmos_tiny", gradient_checkpointing=True)
    reference = copy.deepcopy(policy).requires_grad_(False)
    with torch.no_grad():
        for p in reference.parameters():
            p.add_(0.01 * torch.randn_like(p))  # a KL term with a gradient
    g = torch.Generator().manual_seed(0)
    context = torch.rand(1, 3, 64, 64, generator=g)
    actions = (torch.randn(1, 12, 6, generator=g) * 0.1).cumsum(1)
    traj = rollout(policy, _PoolAutoencoder(), context, actions, 4, num_steps=6, eta=1.0, seed=0)
    advantages = torch.tensor([1.0, -0.5, 0.3, -0.8])
    return policy, reference, traj, advantages


def _summed_grads(bench, policy, reference, traj, advantages, s):
    """fp32 gradients of the whole update (all trained steps) under setting ``s``."""
    params = [p for p in policy.parameters() if p.requires_grad]
    for p in params:
        p.grad = None
    bench.configure_blocks(policy, s)
    try:
        bench.update(policy, reference, traj, advantages, s, keep_graph=False, progress=[])
    finally:
        bench.restore_blocks(policy)
    return [torch.zeros_like(p) if p.grad is None else p.grad.clone() for p in params]


def _assert_same_grads(got, expected):
    scale = max(float(e.abs().max()) for e in expected)
    assert scale > 0
    worst = max(float((a - e).abs().max()) for a, e in zip(got, expected))
    assert worst <= 1e-5 * scale, (worst, scale)


def _check_variant_gradients(bench, compile_blocks: bool):
    """A variant's summed gradients against the baseline (micro-batch 4, all blocks checkpointed) and
    against an independent reference: one backward of the summed loss of all steps, no checkpointing."""
    policy, reference, traj, advantages = _tiny_update_problem(bench)
    originals = list(policy.blocks)
    base_setting = bench.TINY  # micro-batch 4 = G, all blocks checkpointed
    assert base_setting.micro_batch == 4 and base_setting.checkpoint_blocks is None
    baseline = _summed_grads(bench, policy, reference, traj, advantages, base_setting)
    variant = dataclasses.replace(
        base_setting, micro_batch=2, checkpoint_blocks=1, compile_blocks=compile_blocks
    )
    got = _summed_grads(bench, policy, reference, traj, advantages, variant)
    assert policy.checkpoint_blocks is None and policy.compile_blocks is False  # restored
    policy.gradient_checkpointing = False
    plain = [p for p in policy.parameters() if p.requires_grad]
    for p in plain:
        p.grad = None
    bench.update(policy, reference, traj, advantages, base_setting, keep_graph=True, progress=[])
    independent = [torch.zeros_like(p) if p.grad is None else p.grad.clone() for p in plain]
    policy.gradient_checkpointing = True
    assert list(policy.blocks) == originals  # the model's own blocks, never replaced
    _assert_same_grads(got, baseline)
    _assert_same_grads(baseline, independent)
    _assert_same_grads(got, independent)


def test_update_variant_gradients_equal_baseline(bench):
    """Micro-batch 2 with 1 of 2 blocks checkpointed sums the same fp32 gradients as the baseline."""
    _check_variant_gradients(bench, compile_blocks=False)


@pytest.mark.slow
def test_compiled_update_variant_gradients_equal_baseline(bench):
    """Same with ``torch.compile``d blocks under checkpointing. Slow: inductor's first CPU compile of the
    block's forward and backward takes ~25 s on this machine; the two blocks share one graph."""
    from torch._dynamo.utils import counters

    torch._dynamo.reset()
    counters.clear()
    _check_variant_gradients(bench, compile_blocks=True)
    assert counters["stats"]["unique_graphs"] == 1  # both blocks (and the recompute) reuse one graph
    assert not counters["graph_break"]


def test_parse_variants(bench):
    got = bench.parse_variants("mb2:ck0, mb8:ck28:compile,compile:mb4,ck14", bench.PAPER)
    assert [name for name, _ in got] == ["mb2:ck0", "mb8:ck28:compile", "compile:mb4", "ck14"]
    fields = [(v.micro_batch, v.checkpoint_blocks, v.compile_blocks) for _, v in got]
    assert fields == [(2, 0, False), (8, 28, True), (4, None, True), (8, 14, False)]
    assert bench.variant_name(got[2][1], 28) == "mb4:ck28:compile"
    for bad in ("mb2:ckx", "mb0", "mb9", "ck29", "mb2:mb4", "mb2,,ck1", "fast"):
        with pytest.raises(ValueError):
            bench.parse_variants(bad, bench.PAPER)
    with pytest.raises(SystemExit):
        bench.main(["--tiny", "--update-variants", "ck3"])  # the tiny model has 2 blocks


def test_tiny_run_reports_update_variants(bench, tmp_path):
    result = bench.main(
        [
            "--tiny",
            "--no-naive",
            "--no-profile",
            "--update-variants",
            "mb2:ck0,mb4:ck1",
            "--variant-steps",
            "2",
        ]
        + ["--out", str(tmp_path)]
    )
    assert result["complete"] is True
    rows = result["update_variants"]["rows"]
    assert [r["variant"] for r in rows] == ["mb4:ck2 (baseline)", "mb2:ck0", "mb4:ck1"]
    for r in rows:
        assert r["status"] == "ok" and len(r["ms_per_step"]) == 2, r
        assert r["projected_update_s"] > r["ms_per_step_median"] / 1e3 * result["trained_steps"]
        assert r["projected_mfu_update"] > 0
    text = (tmp_path / "grpo_step.md").read_text()
    assert "| variant | compile s | ms/step (median) | projected update s |" in text
    assert "| mb2:ck0 |" in text


def test_main_setting_runs_the_rollout_and_update_with_a_variant(bench, tmp_path):
    """``--setting``: the measured rollout and update use the variant, and the blocks come back to it after
    the variants phase (which restores the model's own checkpointing)."""
    argv = ["--tiny", "--no-naive", "--no-profile", "--setting", "mb2:ck1", "--out", str(tmp_path)]
    result = bench.main(argv + ["--update-variants", "mb4:ck0", "--variant-steps", "1"])
    assert result["complete"] is True and result["setting_spec"] == "mb2:ck1"
    assert result["setting"]["micro_batch"] == 2 and result["setting"]["checkpoint_blocks"] == 1
    # hardware FLOPs: forward + backward (3F) + reference (1F) + recompute of 1 of the 2 blocks
    F = result["flops_forward_per_video"] * result["trained_steps"] * 4  # G = 4
    assert result["flops_update_hardware"] == pytest.approx(F * 4.5)
    assert [r["variant"] for r in result["update_variants"]["rows"]] == ["mb2:ck1 (baseline)", "mb4:ck0"]
    assert "main setting: mb2:ck1" in (tmp_path / "grpo_step.md").read_text()
    for bad in ("mb2,mb4", "mb9"):
        with pytest.raises(SystemExit):
            bench.main(["--tiny", "--setting", bad])


def test_setting_blocks_are_restored_after_a_variant(bench):
    """``configure_blocks`` sets the model's own options (no block replaced); ``restore_blocks``: default."""
    from rlwg.models.cosmos import CosmosActionWorldModel

    model = CosmosActionWorldModel("cosmos_tiny", gradient_checkpointing=True)
    originals = list(model.blocks)
    bench.configure_blocks(model, dataclasses.replace(bench.TINY, checkpoint_blocks=1, compile_blocks=True))
    assert list(model.blocks) == originals
    assert (model.gradient_checkpointing, model.checkpoint_blocks, model.compile_blocks) == (True, 1, True)
    bench.restore_blocks(model)
    assert list(model.blocks) == originals
    assert (model.gradient_checkpointing, model.checkpoint_blocks, model.compile_blocks) == (
        True,
        None,
        False,
    )


def test_spent_budget_writes_partial_result(bench, tmp_path):
    result = bench.main(["--tiny", "--budget-s", "0.001", "--out", str(tmp_path)])
    assert result["complete"] is False
    assert "out of budget" in result["stopped"]
    saved = json.loads((tmp_path / "grpo_step.json").read_text())
    assert saved["complete"] is False
    assert "PARTIAL RESULT" in (tmp_path / "grpo_step.md").read_text()


def test_bad_budget_is_rejected(bench):
    with pytest.raises(SystemExit):
        bench.main(["--tiny", "--budget-s", "0"])


@pytest.mark.slow
def test_tiny_benchmark_reports_phases(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "RLWG_DISABLE_EXT": "1"}
    cmd = [sys.executable, str(ROOT / "benchmarks" / "grpo_step.py"), "--tiny", "--out", str(tmp_path)]
    cmd += ["--update-variants", "mb2:ck0,mb2:ck1:compile", "--variant-steps", "2"]
    subprocess.run(cmd, check=True, cwd=ROOT, env=env, capture_output=True, timeout=600)
    result = json.loads((tmp_path / "grpo_step.json").read_text())
    assert result["complete"] is True
    for key in ("rollout_s", "update_s", "iteration_s", "mfu_rollout", "mfu_update", "matmul_tflops"):
        assert result[key] > 0, key
    assert result["trained_steps"] == 4  # round(0.6 * 6)
    assert result["naive_keep_all_graphs"]["steps_done"] == 4
    assert result["profile_trained_step"]["top"], "profile has no rows"
    text = (tmp_path / "grpo_step.md").read_text()
    assert "| one GRPO iteration |" in text and "| kernel | calls | ms | share |" in text
    rows = result["update_variants"]["rows"]
    assert [r["status"] for r in rows] == ["ok"] * 3, rows
    assert "| mb2:ck1:compile |" in text


def test_guarded_records_each_outcome(bench):
    """``guarded``: out of memory and other errors become a status (the run goes on); the budget stops it."""
    budget = bench.Budget(None)
    outcomes = {}
    for name, exc in (
        ("oom", torch.OutOfMemoryError("CUDA out of memory")),
        ("bad", ValueError("bad\nmore")),
    ):
        res = outcomes[name] = {}
        with bench.guarded(res, budget, "a test") as where:
            where["at"] = "timed step 2"
            raise exc
    assert outcomes["oom"]["status"] == "oom at timed step 2"
    assert outcomes["bad"]["status"] == "failed at timed step 2: ValueError: bad"
    res = {}
    with bench.guarded(res, budget, "a test"):
        pass
    assert res["status"] == "ok"
    with pytest.raises(bench.OutOfBudget):
        with bench.guarded(res, budget, "a test"):
            raise bench.OutOfBudget("spent")
    assert res["status"] == "stopped by the budget at warm step"
    spent = bench.Budget(-1.0)  # a library wrapped the timer's exception: still a budget stop
    with pytest.raises(bench.OutOfBudget, match="during a test at warm step"):
        with bench.guarded({}, spent, "a test"):
            raise RuntimeError("wrapped")
