"""benchmarks/grpo_reward_trend.py: the windows of a GRPO CSV log, against means written out by hand."""

from __future__ import annotations

import math

import pytest


def test_windows_match_hand_means(tmp_path, load_benchmark):
    # 10 iterations logged out of order, a validation row without rewards, and one unreadable iteration (nan)
    lines = ["epoch,step,reward/sum/mean,reward/trans/mean,invalid_ratio,kl_ref,val/reward"]
    sums = [-10, -8, -6, -4, float("nan"), -2, -1, 0, 1, 3]
    for step in [3, 0, 1, 2, 4, 5, 6, 7, 8, 9]:
        lines.append(f"0,{step},{sums[step]},{sums[step] / 2},0.25,1e-4,")
    lines.append("0,9,,,,,-5.0")
    (tmp_path / "metrics.csv").write_text("\n".join(lines) + "\n")
    t = load_benchmark("grpo_reward_trend").trend(str(tmp_path / "metrics.csv"))
    assert t["first"]["reward/sum/mean"] == -10 and t["last"]["reward/sum/mean"] == 3  # 10 % of 10 = 1
    assert t["first"]["iterations"] == 1 and t["second_half"]["iterations"] == 5
    assert t["first_half"]["reward/sum/mean"] == pytest.approx((-10 - 8 - 6 - 4) / 4)  # nan skipped
    assert t["first_half"]["unreadable_iterations"] == 1
    assert t["second_half"]["reward/trans/mean"] == pytest.approx((-2 - 1 + 0 + 1 + 3) / 5 / 2)
    assert t["last"]["invalid_ratio"] == 0.25 and math.isclose(t["last"]["kl_ref"], 1e-4)


def test_log_without_training_rows_is_refused(tmp_path, load_benchmark):
    (tmp_path / "metrics.csv").write_text("epoch,step,val/reward\n0,0,-1.0\n")
    with pytest.raises(ValueError, match="no logged training iterations"):
        load_benchmark("grpo_reward_trend").trend(str(tmp_path / "metrics.csv"))
