"""The user's path from a wheel: no clone, only ``pip install rlwg``.

Builds the wheel from a copy of the source tree (pure Python: ``RLWG_BUILD_EXT=0``; the ops fall back
to the PyTorch reference), installs it into a fresh venv that borrows this interpreter's packages
(torch, lightning, ...) through a ``.pth`` file, and from a folder outside the clone runs the main job's
first iteration by the shipped config's bare name and ``rlwg.evaluate`` on two sequences of a folder.
The build, the install and the configs' resolution run in the normal suite; the runs take minutes on
two shared cores, so they are marked slow (``RLWG_SLOW=1``).
"""

import os
import shutil
import site
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
IGNORE = shutil.ignore_patterns(
    ".git",
    ".venv",
    "build",
    "dist",
    "runs",
    "*.egg-info",
    "__pycache__",
    "*.so",
    ".pytest_cache",
    "benchmarks",
)


def _run(cmd, cwd, env, timeout=600) -> str:
    res = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, (
        f"{cmd[:4]} failed ({res.returncode}):\n{res.stdout[-3000:]}\n{res.stderr[-6000:]}"
    )
    return res.stdout + res.stderr


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """``(python, env)`` of a fresh venv holding only the built wheel of rlwg."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    shutil.copytree(REPO, src, ignore=IGNORE)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(RLWG_BUILD_EXT="0", RLWG_DISABLE_EXT="1", PIP_NO_INDEX="1", PIP_DISABLE_PIP_VERSION_CHECK="1")
    pip = [sys.executable, "-m", "pip"]
    _run(
        [*pip, "wheel", "--no-deps", "--no-build-isolation", "-q", str(src), "-w", str(tmp / "dist")],
        tmp,
        env,
    )
    wheel = next((tmp / "dist").glob("rlwg-*.whl"))
    venv = tmp / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], tmp, env)
    python = venv / "bin" / "python"
    purelib = subprocess.check_output(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"]
    )
    # the dependencies come from this interpreter's site-packages; its .pth files (an editable rlwg) are
    # not processed from a path listed in a .pth, so the only rlwg in the venv is the wheel's
    Path(purelib.decode().strip(), "deps.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    _run([*pip, "--python", str(python), "install", "--no-deps", "-q", str(wheel)], tmp, env)
    return python, env


PROBE = """
import sys
from pathlib import Path
import rlwg
from rlwg.fit import build_cli, shipped_configs
print(rlwg.__file__)
print(shipped_configs())
for name in ("grpo", "configs/sft.yaml", "evaluator"):
    cli = build_cli(["--config", name, "--trainer.accelerator", "cpu"])
    print(name, type(cli.model).__name__, cli.trainer.default_root_dir)
"""


def test_the_wheel_ships_the_configs_and_builds_them_outside_the_clone(installed, tmp_path):
    python, env = installed
    out = _run([str(python), "-c", PROBE], tmp_path, env)
    lines = out.splitlines()
    assert lines[0].startswith(str(python.parents[1])), lines[0]  # the venv's rlwg, not the clone's
    for name in ("grpo", "sft", "evaluator", "grpo_paper", "grounding", "cosmos_tiny"):
        assert f"'{name}'" in lines[1]
    assert "grpo GRPOModule runs/grpo" in out and "configs/sft.yaml SFTModule runs/sft" in out
    assert "evaluator EvaluatorModule runs/evaluator" in out
    assert "usage: python -m rlwg.evaluate" in _run(
        [str(python), "-m", "rlwg.evaluate", "--help"], tmp_path, env
    )


@pytest.mark.slow
def test_the_wheel_runs_grpo_and_evaluate_outside_the_clone(installed, tmp_path):
    python, env = installed
    out = _run([
        str(python), "-m", "rlwg.fit", "--config", "grpo", "--trainer.max_steps", "1",
        "--trainer.limit_val_batches", "0", "--model.init_args.group_size", "2",
        "--model.init_args.sampler.num_steps", "2", "--model.init_args.val_group_size", "1",
        "--model.init_args.sampler.noise_period", "null",
        "--data.init_args.num_train", "1", "--data.init_args.batch_size", "1",
    ], tmp_path, env)  # fmt: skip
    assert "iteration 1/1: reward " in out and "GRPO held-out table" in out
    ckpt = tmp_path / "runs" / "grpo" / "checkpoints" / "last.ckpt"
    assert ckpt.is_file(), out[-3000:]

    # two recorded sequences of another size in a folder of their own
    data = tmp_path / "mydata"
    _run([str(python), "-c", (
        "import sys; from rlwg.data.synthetic import SyntheticSequenceDataset as D; "
        "from rlwg.data.sequences import write_sequence as w\n"
        "for i, s in enumerate(D('unseen', 'eval', 2, height=48, width=56)):\n"
        "    w(sys.argv[1] + f'/seq{i}', s['frames'], s['R'], s['t'], s['K'])"
    ), str(data)], tmp_path, env)  # fmt: skip
    report = tmp_path / "eval" / "report.md"
    out = _run([
        str(python), "-m", "rlwg.evaluate", "--data", str(data), "--regimes", "seen", "counterfactual",
        "--checkpoints", f"grpo={ckpt}", "copy-x0", "--num-sequences", "2", "--rollouts", "1",
        "--steps", "2", "--out", str(tmp_path / "eval"), "--no-progress", "--num-exhibits", "1",
    ], tmp_path, env)  # fmt: skip
    assert "frames of 48 x 56 resized to 64 x 64" in out
    text = report.read_text()
    assert f"Ground truth of {data}" in text and "| grpo |" in text and "synthetic world" not in text
