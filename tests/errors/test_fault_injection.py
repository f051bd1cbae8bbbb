"""kill -9 in the middle of a checkpoint write and of an export, then resume: the outcome equals the
uninterrupted run's and nothing is left behind (no temp file, no truncated file)."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from _fault_child import export, fit

from rlwg.files import TEMP_TAG

CHILD = Path(__file__).with_name("_fault_child.py")
REPO = Path(__file__).resolve().parents[2]


def _env(tmpdir: Path) -> dict:
    """The child's environment: this checkout first on the path, and a $TMPDIR of its own to inspect."""
    tmpdir.mkdir(exist_ok=True)
    return {
        **os.environ,
        "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
        "TMPDIR": str(tmpdir),
        "TORCHINDUCTOR_CACHE_DIR": str(tmpdir.parent / "inductor"),  # else torch puts its cache in $TMPDIR
    }


def _kill_when(marker: Path, *args, tmpdir: Path) -> None:
    """Start the child, SIGKILL it once it has written half of the stalled file."""
    env = _env(tmpdir)
    child = subprocess.Popen([sys.executable, str(CHILD), *map(str, args)], env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)  # fmt: skip
    deadline = time.monotonic() + 120
    while not marker.exists():
        if child.poll() is not None:
            raise AssertionError(f"the child ended before stalling: {child.stderr.read()[-3000:]}")
        assert time.monotonic() < deadline, "the child never reached the stalled write"
        time.sleep(0.05)
    os.kill(child.pid, signal.SIGKILL)
    child.wait(30)
    child.stderr.close()
    assert child.returncode == -signal.SIGKILL


def _temps(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if TEMP_TAG in p.name]


def test_kill_during_a_checkpoint_write_then_resume_equals_the_uninterrupted_run(tmp_path):
    full, killed, tmpdir = tmp_path / "full", tmp_path / "killed", tmp_path / "tmpdir"
    fit(full, 6, kill_at=None, ckpt=None, lr=0.05)  # the uninterrupted run, in this process
    _kill_when(killed / "stalled", "fit", killed, 6, "--kill-at", 5, tmpdir=tmpdir)
    ckpts = killed / "checkpoints"
    assert _temps(ckpts), "the kill should have hit the write of step 5's checkpoint"
    last = torch.load(ckpts / "last.ckpt", weights_only=False)  # whole: the previous step's
    assert last["global_step"] == 4
    fit(killed, 6, kill_at=None, ckpt=ckpts / "last.ckpt", lr=0.05)  # the next start: resume here
    a, b = torch.load(full / "final.pt"), torch.load(killed / "final.pt")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert not _temps(ckpts) and not list(tmpdir.iterdir())  # nothing staged in $TMPDIR either
    assert torch.load(ckpts / "last.ckpt", weights_only=False)["global_step"] == 6
    assert sorted(p.name for p in ckpts.iterdir()) == sorted(p.name for p in (full / "checkpoints").iterdir())


def test_kill_during_an_export_then_export_again_equals_the_uninterrupted_export(tmp_path):
    from rlwg.models import load_pretrained

    full, killed, tmpdir = tmp_path / "full" / "policy", tmp_path / "killed" / "policy", tmp_path / "tmpdir"
    export(full, kill=False)  # the uninterrupted export, in this process
    _kill_when(Path(f"{killed}.stalled"), "export", killed, "--kill", tmpdir=tmpdir)
    assert _temps(killed.parent), "the kill should have hit the weights write"
    assert not killed.with_suffix(".safetensors").exists()  # no truncated file under the real name
    with pytest.raises(FileNotFoundError, match="no pretrained world model"):
        load_pretrained(killed)
    export(killed, kill=False)  # the next start: export again, here
    assert not _temps(killed.parent) and not list(tmpdir.iterdir())
    for suffix in (".safetensors", ".json"):
        assert full.with_suffix(suffix).read_bytes() == killed.with_suffix(suffix).read_bytes()
    load_pretrained(killed)
