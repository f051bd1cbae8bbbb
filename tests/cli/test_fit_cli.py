import subprocess
import sys

import pytest


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "rlwg.fit", *args], capture_output=True, text=True, timeout=180
    )


def test_help_prints_lightning_cli_help():
    res = _run("--help")
    assert res.returncode == 0, res.stderr
    assert "usage: python -m rlwg.fit" in res.stdout
    for key in ("--config", "--trainer.max_steps", "--model", "--data", "--ckpt_path"):
        assert key in res.stdout


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--trainer.max_stepz", "3"], "max_stepz"),
        (["--trainer.max_steps", "three"], "max_steps"),
    ],
)
def test_unknown_or_ill_typed_keys_are_rejected_by_name(extra, needle):
    res = _run(*extra)
    assert res.returncode != 0
    assert needle in res.stderr


def test_grpo_help_names_rlwg_models_not_every_torch_module_and_describes_the_sampler():
    res = _run("--config", "grpo", "--model.help", "rlwg.training.grpo.GRPOModule")
    assert res.returncode == 0, res.stderr
    text = " ".join(res.stdout.split())  # the help wraps lines
    world_model = text.rsplit("--model.world_model WORLD_MODEL", 1)[1].split("--model.", 1)[0]
    assert "rlwg.models.ActionDiT" in world_model and "more; any class path works" in world_model
    assert "torch.nn.Linear" not in text
    for option, words in (
        ("sampler.num_steps", "steps of the SDE sampler"),
        ("sampler.eta", "stochasticity"),
        ("sampler.shift", "shift"),
        ("update.lr", "learning rate"),
        ("update.kl_form", "exact KL"),
        ("advantage.source", "null control"),
    ):
        flag = f"--model.{option} {option.rsplit('.', 1)[1].upper()}"
        described = text.rsplit(flag, 1)[1].split("(type:", 1)[0]
        assert words in described, (option, described)


def test_missing_omegaconf_says_what_to_install(monkeypatch):
    import importlib.util

    import rlwg.fit as fit

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "omegaconf" else real(name, *a)
    )
    with pytest.raises(SystemExit, match=r"needs omegaconf: pip install 'omegaconf>=2.3'"):
        fit.build_cli(["--config", "configs/grpo.yaml"])
