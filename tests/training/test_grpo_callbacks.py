"""The collapse guard, the before/after table and the rollout strip."""

import copy

import lightning as L
import pytest
import torch
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.loggers import CSVLogger
from test_grpo_module import Contexts, _module
from test_grpo_module import toy_flow as toy_flow  # noqa: F401  (the fitted toy world model fixture)
from torch.utils.data import DataLoader

from rlwg.training.callbacks import (
    BeforeAfterTable,
    CollapseGuard,
    RolloutStrip,
    format_table,
    heldout_summary,
    rollout_figure,
)


def test_guard_limits_on_window_means():
    guard = CollapseGuard(
        max_invalid_ratio=0.5, max_video_drop=0.1, max_kl=0.2, window=2, baseline_iterations=2
    )
    first = guard.violations({"invalid_ratio": 1.0, "kl_ref": 0.0, "reward/video/mean": 0.8})
    assert first == ["invalid_ratio 1.000 > 0.5 (mean of 2)"]
    assert guard.violations({"invalid_ratio": 0.0, "kl_ref": 0.4, "reward/video/mean": 0.6}) == []  # 0.5, 0.2
    assert guard.violations({"invalid_ratio": 0.5, "kl_ref": 0.0, "reward/video/mean": float("nan")}) == []
    # video baseline (0.8 + 0.6) / 2 = 0.7; the window mean of (0.6, 0.5) is 0.55: it fell 0.15
    reasons = guard.violations({"invalid_ratio": 0.75, "kl_ref": 0.45, "reward/video/mean": 0.5})
    assert len(reasons) == 3
    assert "invalid_ratio 0.625" in reasons[0] and "kl_ref 0.225" in reasons[1] and "fell 0.150" in reasons[2]
    off = CollapseGuard(max_invalid_ratio=None, max_video_drop=None, max_kl=None)
    assert off.violations({"invalid_ratio": 1.0, "kl_ref": 1e9, "reward/video/mean": -1.0}) == []
    restored = CollapseGuard(
        max_invalid_ratio=0.5, max_video_drop=0.1, max_kl=0.2, window=2, baseline_iterations=2
    )
    restored.load_state_dict(guard.state_dict())
    assert restored.violations({}) == guard.violations({})


def test_guard_stops_and_keeps_last_good_checkpoint(tmp_path, toy_flow):
    module = _module(copy.deepcopy(toy_flow), update={"kl_beta": 0.1}, sampler={"num_steps": 3})
    # the first update has KL 0 (policy = reference), every later one is positive
    guard = CollapseGuard(
        max_invalid_ratio=None, max_video_drop=None, max_kl=1e-12, patience=2, save_every_n=1
    )
    trainer = L.Trainer(
        accelerator="cpu",
        max_steps=10,
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[ModelCheckpoint(dirpath=tmp_path, save_top_k=0), guard],
    )
    with pytest.warns(UserWarning, match="CollapseGuard"):
        trainer.fit(module, DataLoader(Contexts(16), batch_size=1))
    assert trainer.global_step == 3
    assert guard.tripped and "kl_ref" in guard.tripped
    assert guard.last_good_path == str(tmp_path / "last_good.ckpt")
    assert torch.load(guard.last_good_path, weights_only=False)["global_step"] == 1


def test_format_table_and_before_after_output(capsys):
    before = {"seen": {"T": 0.5, "R": 0.2, "V": 0.7, "DTRI": 0.81, "T_se": 0.05}}
    after = {"seen": {"T": 0.25, "R": 0.1, "V": 0.72, "DTRI": 0.9, "T_se": 0.04}}
    shipped = {"seen": {"T": 0.125, "R": 0.05, "V": 0.71, "DTRI": 0.95}}
    table = format_table({"SFT (before)": before, "this run": after})
    assert "0.5000 ± 0.0500" in table and "81.0000" in table and "0.2500 ± 0.0400" in table

    class Fake:
        calls = []

        def heldout_metrics(self, regime, n, world_model=None):
            Fake.calls.append(world_model)
            if world_model is not None:
                return shipped["seen"]
            return before["seen"] if len(Fake.calls) == 1 else after["seen"]

    class FakeTrainer:
        checkpoint_callback = None
        loggers = []

    cb = BeforeAfterTable(regimes=["seen"], num_sequences=3, shipped=None)
    cb.on_fit_start(FakeTrainer(), Fake())
    cb.on_fit_end(FakeTrainer(), Fake())
    out = capsys.readouterr().out
    assert "3 sequences per regime" in out and "0.5000 ± 0.0500" in out and "0.2500 ± 0.0400" in out
    assert cb.state_dict() == {"before": before}

    # a shipped policy is scored on the same module (same contexts and noise) and gets its own row
    Fake.calls = []
    sentinel = object()
    cb = BeforeAfterTable(regimes=["seen"], num_sequences=3, shipped="grpo_default")
    cb._shipped_model = lambda: sentinel
    cb.on_fit_start(FakeTrainer(), Fake())
    cb.on_fit_end(FakeTrainer(), Fake())
    out = capsys.readouterr().out
    assert Fake.calls == [None, None, sentinel]
    assert "grpo_default (shipped, GPU)" in out and "0.1250" in out

    # not shipped: said plainly, the table has SFT and this run
    cb = BeforeAfterTable(regimes=["seen"], num_sequences=3, shipped="no_such_policy")
    assert cb._shipped_model() is None
    assert "no shipped GPU-trained policy 'no_such_policy'" in capsys.readouterr().out


def test_heldout_standard_error_is_over_sequences():
    """T_se is the std of the per-sequence means over sqrt(n), checked against a hand computation."""
    values = torch.tensor([1.0, 3.0, 2.0, 2.0, 10.0, 12.0])  # 3 sequences x 2 rollouts
    m = heldout_summary({"T": values, "R": values, "DTRI": values, "V": values}, group_size=2)
    per_seq = [2.0, 2.0, 11.0]
    mean = sum(per_seq) / 3
    sd = (sum((x - mean) ** 2 for x in per_seq) / 2) ** 0.5
    assert abs(m["T"] - mean) < 1e-6 and abs(m["T_se"] - sd / 3**0.5) < 1e-6


def test_rollout_strip_writes_figures(tmp_path, toy_flow):
    module = _module(copy.deepcopy(toy_flow), group_size=2, sampler={"num_steps": 2})
    trainer = L.Trainer(
        accelerator="cpu",
        max_steps=2,
        logger=CSVLogger(tmp_path),
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[RolloutStrip(every_n=2)],
    )
    trainer.fit(module, DataLoader(Contexts(4), batch_size=1))
    pngs = sorted(p.name for p in tmp_path.rglob("*.png"))
    assert pngs == ["iter_000002.png"]
    last = dict(module.last_rollout, evaluated_t=torch.zeros(2, 2, 3))
    fig = rollout_figure(last)
    assert len(fig.axes) == 2
    assert "eq. 10" in fig.axes[0].get_title()
    labels = [t.get_text() for t in fig.axes[0].get_yticklabels()]
    assert all(name in labels[0] for name in last["rewards"]) and "A=" in labels[0]


def test_rollout_strip_fires_at_the_last_iteration_of_a_short_run(tmp_path, toy_flow):
    module = _module(copy.deepcopy(toy_flow), group_size=2, sampler={"num_steps": 2})
    trainer = L.Trainer(
        accelerator="cpu",
        max_steps=3,
        logger=CSVLogger(tmp_path),
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[RolloutStrip(every_n=10)],
    )
    trainer.fit(module, DataLoader(Contexts(4), batch_size=1))
    assert sorted(p.name for p in tmp_path.rglob("*.png")) == ["iter_000003.png"]
