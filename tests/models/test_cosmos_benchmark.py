"""``benchmarks/grpo_step.py``: its FLOP accounting, its mixed-precision optimizer, its budget guard, and
the ``--tiny`` run end to end on the CPU."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

pytest.importorskip("diffusers")

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("grpo_step_bench", ROOT / "benchmarks" / "grpo_step.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop(spec.name, None)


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
