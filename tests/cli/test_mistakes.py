"""The mistakes users make, typed as a user types them: each is answered in one line (two where the
machine adds one, e.g. a capped worker count) that names the option or file, says what is wrong and what
to do, with exit status 2, no traceback and nothing left behind.

Every command runs as ``python -m rlwg.<program> ...`` from an empty working directory, so a stray
``lightning_logs/`` or ``config.yaml`` would be seen: the first case of each program in a fresh interpreter,
the others forked from one that imported the programs already (``_forked_programs``: the same command,
its output captured at the file descriptors, without paying the imports again). Each fails at argument
validation, before a model is trained or a rollout drawn.
"""

from __future__ import annotations

import atexit
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from _forked_programs import PROGRAMS, ForkedPrograms

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs"


_SERVER: list[ForkedPrograms] = []
_FRESH: set[str] = set()


def run(cwd: Path, program: str, *args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    """``python -m rlwg.<program> args`` in ``cwd``: a fresh interpreter for a program's first command."""
    env = {k: v for k, v in os.environ.items() if k != "RLWG_TRACEBACK"}
    env.update(PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    if program in _FRESH and program in PROGRAMS:
        if not _SERVER:
            _SERVER.append(ForkedPrograms(ROOT))
            atexit.register(_SERVER[0].close)
        return _SERVER[0].run(program, list(args), cwd, env)
    _FRESH.add(program)
    return subprocess.run(
        [sys.executable, "-m", f"rlwg.{program}", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def assert_answer(res: subprocess.CompletedProcess, program: str, *needles: str) -> str:
    """Exit status 2, no traceback, at most two lines, the last ``rlwg.<program>: ...`` naming ``needles``."""
    output = res.stdout + res.stderr
    lines = [line for line in output.splitlines() if line.strip()]
    assert res.returncode == 2, output[-3000:]
    assert "Traceback" not in output, output[-3000:]
    assert 1 <= len(lines) <= 2, output[-3000:]
    answer = lines[-1]
    assert answer.startswith(f"rlwg.{program}: "), answer
    for needle in needles:
        assert needle in answer, (needle, answer)
    return answer


def assert_nothing_left(cwd: Path, *paths: Path) -> None:
    assert sorted(p.name for p in cwd.iterdir()) == sorted(p.name for p in paths), sorted(cwd.iterdir())


@pytest.fixture
def cwd(tmp_path):
    folder = tmp_path / "work"
    folder.mkdir()
    return folder


def write_windows(folder: Path, split: str, count: int = 1) -> Path:
    """``count`` 13-frame sequence folders of ``split`` (16 x 16 frames of the synthetic world)."""
    from rlwg.data.sequences import write_sequence
    from rlwg.data.synthetic import SyntheticSequenceDataset

    for i, seq in enumerate(SyntheticSequenceDataset("seen", "eval", count, height=16, width=16)):
        write_sequence(
            folder / f"{split}{i}", seq["frames"], seq["R"], seq["t"], seq["K"], meta={"split": split}
        )
    return folder


# ------------------------------------------------------------------------------------------- rlwg.fit


def test_fit_unknown_reward_names_it_and_the_registered_ones(cwd):
    res = run(
        cwd, "fit", "--config", str(CONFIGS / "grpo.yaml"), "--model.init_args.rewards", "[trans, rott]"
    )
    assert_answer(res, "fit", "GRPOModule", "unknown reward 'rott'", "'rot'", "'trans'")
    assert_nothing_left(cwd)


def test_fit_misspelt_key_names_the_flag_and_the_close_option(cwd):
    res = run(cwd, "fit", "--config", "grpo", "--model.init_args.group_sizee", "8")
    assert_answer(res, "fit", "--model.init_args.group_sizee", "did you mean 'group_size'", "--model.help")
    assert_nothing_left(cwd)


def test_fit_bad_sampler_eta_names_the_group_field_and_the_range(cwd):
    res = run(cwd, "fit", "--config", "grpo", "--model.init_args.sampler.eta", "-1")
    assert_answer(res, "fit", "sampler.eta", "(0, 1]", "-1")
    assert_nothing_left(cwd)


def test_fit_old_flat_option_name_says_its_grouped_name(cwd):
    res = run(cwd, "fit", "--config", "evaluator", "--model.init_args.schedule_seconds", "60")
    assert_answer(
        res, "fit", "--model.init_args.schedule_seconds", "it is schedule.seconds now", "--model.help"
    )
    assert_nothing_left(cwd)


@pytest.mark.parametrize(
    ("flag", "value", "needle"),
    [
        (
            "--model.init_args.optimizer.lr",
            "-1",
            "--model.init_args.optimizer.lr must be a finite number >= 0",
        ),
        ("--model.init_args.loss.weighting", "l2", "--model.init_args.loss.weighting must be one of"),
    ],
)
def test_fit_bad_grouped_sft_option_names_its_flag(cwd, flag, value, needle):
    res = run(cwd, "fit", "--config", "sft", "--trainer.accelerator", "cpu", flag, value)
    assert_answer(res, "fit", needle, value)
    assert_nothing_left(cwd)


def test_fit_missing_ckpt_path_says_where_checkpoints_are(cwd):
    res = run(cwd, "fit", "--config", "grpo", "--ckpt_path", "runs/grpo/checkpoints/last.ckpt")
    assert_answer(
        res, "fit", "--ckpt_path runs/grpo/checkpoints/last.ckpt", "no such file", "runs/grpo/checkpoints"
    )
    assert_nothing_left(cwd)


def test_fit_empty_data_folder_leaves_no_logs_behind(cwd):
    (cwd / "empty").mkdir()
    res = run(cwd, "fit", "--config", "configs/sft_sequences.yaml", "--data.init_args.root", "empty")
    assert_answer(res, "fit", "--data.init_args.root empty", "no meta.json")
    assert_nothing_left(cwd, cwd / "empty")  # no runs/, no lightning_logs/


def test_fit_folder_without_eval_windows_names_the_split(cwd):
    write_windows(cwd / "data", "train")
    res = run(cwd, "fit", "--config", "sft_sequences", "--data.init_args.root", "data")
    assert_answer(res, "fit", "--data.init_args.root data", "split 'eval'", "['train']")
    assert_nothing_left(cwd, cwd / "data")


@pytest.mark.skipif(torch.cuda.is_available(), reason="the GPU configs run where a GPU is visible")
@pytest.mark.parametrize("config", ["grpo_paper", "grounding"])
def test_fit_gpu_config_without_a_gpu_says_how_to_run_it_on_the_cpu(cwd, config):
    res = run(cwd, "fit", "--config", f"configs/{config}.yaml")
    answer = assert_answer(res, "fit", f"configs/{config}.yaml runs on a GPU", "--trainer.accelerator cpu")
    if config == "grpo_paper":  # 8 devices through ModelParallelStrategy
        assert "--trainer.devices 1 --trainer.strategy auto" in answer
    else:  # bf16-mixed
        assert "--trainer.precision 32-true" in answer
    assert_nothing_left(cwd)


def test_fit_unknown_config_lists_the_shipped_ones(cwd):
    res = run(cwd, "fit", "--config", "grpoo")
    assert_answer(res, "fit", "--config 'grpoo'", "grpo_paper", "sft")


# -------------------------------------------------------------------------------------- rlwg.evaluate


@pytest.mark.parametrize(
    "flag, value, needle",
    [
        ("--num-sequences", "-3", "must be an integer >= 1, got -3"),
        ("--steps", "x", "must be an integer >= 1, got 'x'"),
        ("--eta", "-1", "must be >= 0"),
    ],
)
def test_evaluate_bad_number_names_the_flag(cwd, flag, value, needle):
    res = run(cwd, "evaluate", flag, value, "--out", "runs/eval")
    assert_answer(res, "evaluate", f"argument {flag}", needle)
    assert_nothing_left(cwd)


def test_evaluate_empty_data_folder(cwd):
    (cwd / "empty").mkdir()
    res = run(cwd, "evaluate", "--data", "empty", "--out", "runs/eval")
    assert_answer(res, "evaluate", "--data", "empty", "no meta.json")
    assert_nothing_left(cwd, cwd / "empty")


def test_evaluate_folder_without_eval_split_names_the_split_and_the_flag(cwd):
    write_windows(cwd / "data", "train")
    res = run(cwd, "evaluate", "--data", "data", "--checkpoints", "copy-x0", "--out", "runs/eval")
    assert_answer(res, "evaluate", "--data", "split 'eval'", "--split")
    assert_nothing_left(cwd, cwd / "data")


def test_evaluate_missing_checkpoint_says_what_a_checkpoint_is(cwd):
    res = run(cwd, "evaluate", "--checkpoints", "grpo=runs/grpo/checkpoints/last.ckpt", "--out", "runs/eval")
    assert_answer(
        res, "evaluate", "--checkpoints grpo=runs/grpo/checkpoints/last.ckpt", "sft_default", ".safetensors"
    )
    assert_nothing_left(cwd)


def test_evaluate_size_the_model_cannot_patch(cwd):
    res = run(cwd, "evaluate", "--checkpoints", "sft_default", "--size", "63", "65", "--out", "runs/eval")
    assert_answer(res, "evaluate", "--size 63 65", "multiples of 8", "--size 64 64")
    assert_nothing_left(cwd)


def _lora_checkpoint(path: Path) -> Path:
    """A checkpoint with the layout of a LoRA GRPO run's: peft's adapter weights under ``world_model.``."""
    pytest.importorskip("peft")
    from rlwg.models import ActionDiT
    from rlwg.training.lora import add_lora

    model = add_lora(ActionDiT(dim=32, depth=1, heads=2, patch_size=8, adaln_rank=4), {"rank": 2, "alpha": 4})
    state = {f"world_model.{k}": v for k, v in model.state_dict().items()}
    torch.save({"state_dict": state, "loops": {}, "hyper_parameters": {"lora": {"rank": 2}}}, path)
    return path


def test_evaluate_lora_checkpoint_says_to_export_it_with_the_command(cwd):
    _lora_checkpoint(cwd / "lora.ckpt")
    res = run(cwd, "evaluate", "--checkpoints", "grpo=lora.ckpt", "--out", "runs/eval")
    export = "GRPOModule.load_from_checkpoint('lora.ckpt').export('lora_merged')"
    assert_answer(res, "evaluate", "grpo=lora.ckpt", "LoRA", export, "grpo=lora_merged.safetensors")
    assert_nothing_left(cwd, cwd / "lora.ckpt")


@pytest.mark.slow
def test_the_export_command_of_the_lora_answer_makes_what_evaluate_reads(cwd):
    """A real LoRA GRPOModule's checkpoint: the command the answer gives exports it, and rlwg.evaluate
    then scores the export."""
    pytest.importorskip("peft")
    import lightning as L

    from rlwg.training.grpo import GRPOModule

    module = GRPOModule(
        world_model="sft_default", rewards=["trans"], group_size=2, lora={"rank": 2, "alpha": 4}
    )
    trainer = L.Trainer(
        accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False
    )
    trainer.strategy.connect(module)
    trainer.save_checkpoint(cwd / "lora.ckpt")
    answer = assert_answer(run(cwd, "evaluate", "--checkpoints", "grpo=lora.ckpt"), "evaluate", "LoRA")
    command = answer.split('python -c "', 1)[1].split('"', 1)[0]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    subprocess.run([sys.executable, "-c", command], cwd=cwd, env=env, check=True, capture_output=True)
    res = run(cwd, "evaluate", "--checkpoints", "grpo=lora_merged.safetensors", "--regimes", "seen",
              "--num-sequences", "1", "--rollouts", "1", "--steps", "1", "--no-figures",
              "--out", "ev")  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    assert (cwd / "ev" / "report.md").is_file()


def test_evaluate_report_states_the_cap_when_the_data_holds_fewer_sequences(cwd):
    write_windows(cwd / "data", "eval")
    res = run(cwd, "evaluate", "--data", "data", "--checkpoints", "copy-x0", "--regimes", "seen",
              "counterfactual", "--rollouts", "1", "--no-figures", "--no-progress",
              "--out", "ev")  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    sampling = next(
        line for line in (cwd / "ev" / "report.md").read_text().splitlines() if "**sampling**" in line
    )
    assert "1 sequences x 1 rollouts" in sampling and "asked 200 per regime" in sampling, sampling
    assert "200 sequences" not in sampling


# --------------------------------------------------------------------------------------- rlwg.convert


def test_convert_size_the_model_cannot_patch_is_refused_before_reading(cwd):
    res = run(cwd, "convert", "video", "walk.mp4", "walk_tum.txt", "--intrinsics", "40", "40", "31.5", "23.5",
              "--out", "data/walk", "--size", "63", "65")  # fmt: skip
    assert_answer(
        res, "convert", "--size", "63 65", "8 x 8 patches", "multiples of 8", "convert video --help"
    )
    assert_nothing_left(cwd)


def test_convert_missing_argument_is_one_line(cwd):
    res = run(cwd, "convert", "video", "walk.mp4", "walk_tum.txt", "--out", "data/walk")
    assert_answer(res, "convert", "--intrinsics")
