"""``benchmarks/grpo_step.py --tiny`` runs end to end on the CPU and reports every measured quantity."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("diffusers")

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_tiny_benchmark_reports_phases(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [
        sys.executable,
        str(ROOT / "benchmarks" / "grpo_step.py"),
        "--tiny",
        "--no-profile",
        "--out",
        str(tmp_path),
    ]
    subprocess.run(cmd, check=True, cwd=ROOT, env=env, capture_output=True, timeout=600)
    result = json.loads((tmp_path / "grpo_step.json").read_text())
    for key in ("rollout_s", "update_s", "iteration_s", "mfu_rollout", "mfu_update", "matmul_tflops"):
        assert result[key] > 0, key
    assert result["trained_steps"] == 4  # round(0.6 * 6)
    assert result["naive_keep_all_graphs"]["steps_done"] == 4
    assert "| one GRPO iteration |" in (tmp_path / "grpo_step.md").read_text()
