"""benchmarks/gpu/prerender.py: renderers sharing a cache claim each index once and fill one contiguous
prefix; a deadline stops them whatever their start."""

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "gpu" / "prerender.py"


def _module():
    spec = importlib.util.spec_from_file_location("benchmarks_gpu_prerender", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_claims_are_disjoint_and_contiguous(tmp_path):
    claimed = _module().claimed
    a, b = claimed(tmp_path / "claims", 10), claimed(tmp_path / "claims", 10)
    got_a = [next(a), next(a)]
    got_b = [next(b), next(b), next(b)]
    got_a.append(next(a))
    assert got_a == [0, 1, 5] and got_b == [2, 3, 4]
    assert sorted(got_a + got_b) == list(range(6))
    assert list(b) == [6, 7, 8, 9] and list(a) == []  # nothing is claimed twice, up to the limit


def _run(*args):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    out = subprocess.run(
        [sys.executable, str(SCRIPT), *args], capture_output=True, text=True, env=env, timeout=300, check=True
    )
    return out.stdout


def test_a_past_deadline_renders_nothing_and_the_count_is_the_prefix(tmp_path):
    common = ["--cache-dir", str(tmp_path), "--device", "cpu", "--max-clips", "4"]
    assert "0 clips" in _run(*common, "--until", "0")
    assert _run(*common, "--count").strip() == "0"
    done = _run(*common, "--budget-s", "0.01")  # the first clip starts before the budget is spent
    n = int(done.split(": ")[1].split(" clips")[0])
    assert n >= 1 and _run(*common, "--count").strip() == str(n)
