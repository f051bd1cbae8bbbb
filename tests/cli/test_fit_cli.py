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
