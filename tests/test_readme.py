"""The README's Python examples run as written and print what they say they print."""

import re
from pathlib import Path

import pytest
import torch

README = Path(__file__).resolve().parents[1] / "README.md"


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(encoding="utf-8"), re.S)


def run_block(marker: str) -> dict:
    """Execute the one README block containing ``marker`` and return its namespace."""
    blocks = [b for b in python_blocks() if marker in b]
    assert len(blocks) == 1, f"README.md has {len(blocks)} Python blocks containing {marker!r}"
    namespace: dict = {"__name__": "readme_example"}
    exec(compile(blocks[0], f"README.md ({marker})", "exec"), namespace)
    return namespace


def test_every_python_block_is_tested():
    assert len(python_blocks()) == 2, "a new README example needs its test here"


@pytest.mark.slow
def test_one_rollout_scored_as_grpo_scores_it(capsys):
    ns = run_block("group_advantages(")
    scores, advantages = ns["scores"], ns["advantages"]
    assert sorted(scores) == ["dtri", "rot", "trans", "video"]
    assert all(v.shape == (4,) and torch.isfinite(v).all() for v in scores.values())
    # translation and rotation rewards are negated errors; DTRI and the video score are fractions
    assert (scores["trans"] <= 0).all() and (scores["rot"] <= 0).all()
    assert ((scores["dtri"] >= 0) & (scores["dtri"] <= 1)).all()
    # the group advantage is standardised: zero mean, unit population std over the group of 4
    a = advantages.double()
    assert abs(a.mean().item()) < 1e-6 and abs(a.std(correction=0).item() - 1) < 1e-5
    assert ns["traj"].log_probs.shape == (10, 4)  # one log-prob per SDE step and rollout
    assert "[" in capsys.readouterr().out


def test_metrics_of_the_true_geometry(capsys):
    run_block("DTRI(gamma=0.03")
    out = capsys.readouterr().out
    dtri = float(re.search(r"DTRI of the true geometry: ([0-9.]+)", out).group(1))
    rot = float(re.search(r"R of the true rotations: ([0-9.e+-]+) rad", out).group(1))
    # exact depth and poses: almost every valid pixel is an inlier (the misses are bilinear sampling
    # across depth edges), and a rotation compared with itself has no error
    assert dtri > 0.85
    assert rot < 1e-6
