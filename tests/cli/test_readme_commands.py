"""Every command and snippet of README.md, run in the order it is written, from an empty folder.

The README is read when the test runs, so it cannot drift from what passes: each fenced ``bash`` block is
split into its commands (continuation lines joined, comments dropped) and each ``python`` block is run as
a script. Commands that install or build (``make``, ``pip``, ``pytest``) are left to the suite's own tests
(``tests/cli/test_wheel_install.py`` builds and installs the wheel). Long runs get the short settings in
:data:`SHORT`, appended after the README's own arguments (a later flag wins); a GPU config on a machine
without a GPU must answer in one line that it needs one. The downloads of "Your own data" are the small
CODa, SCAND and video fixtures of ``tests/data/convert_fixtures.py``, written under the names the README
uses.

Every step must exit 0 without a traceback and without Lightning's notices (``💡 Tip``, the ``_pytree``
deprecation, modules in eval mode) or an ``Epoch N/-2`` bar, and none may leave ``config.yaml`` or
``lightning_logs/`` in the working folder. Each step's wall time and its longest silence (no byte on stdout
or stderr) are printed. Slow (tens of minutes on 2 cores): ``RLWG_SLOW=1``, or as a script,
``python tests/cli/test_readme_commands.py [WORKDIR]``.
"""

from __future__ import annotations

import os
import re
import select
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"

SKIP = {
    "make": "builds a venv, then runs the suite or the demo (whose command the README gives below)",
    "pip": "installs into the environment (tests/cli/test_wheel_install.py builds and installs the wheel)",
    "pytest": "the suite itself",
}
GPU_ONLY = ("grpo_paper", "grounding")
GRPO_SHORT = ["--trainer.max_steps", "1", "--model.init_args.sampler.num_steps", "2"]
SHORT = {
    "fit:grpo": GRPO_SHORT,
    "fit:grpo_sequences": GRPO_SHORT,
    "fit:sft": ["--trainer.max_steps", "2"],
    "fit:sft_sequences": ["--trainer.max_steps", "2"],
    "fit:evaluator": ["--trainer.max_time", "00:00:00:30"],
    "evaluate": ["--num-sequences", "1", "--rollouts", "1", "--steps", "2", "--num-exhibits", "1"],
    "sft_psnr": ["--num", "1", "--num-steps", "2"],
}
NOISE = ("💡 Tip", "LeafSpec", "module(s) in eval mode", "Traceback (most recent call last)")
EPOCH_BAR = re.compile(r"Epoch \d+/-\d")


@dataclass
class Step:
    kind: str  # "bash" or "python"
    line: int  # where it starts in README.md
    text: str  # the command or the snippet as written
    argv: list[str] = field(default_factory=list)


def readme_steps(text: str) -> list[Step]:
    """The commands of the ``bash`` blocks and the ``python`` blocks, in the order written."""
    steps, lines, i = [], text.splitlines(), 0
    while i < len(lines):
        fence = re.match(r"^```(\w+)\s*$", lines[i])
        if fence:
            end = next(j for j in range(i + 1, len(lines)) if lines[j].startswith("```"))
            body = lines[i + 1 : end]
            if fence[1] == "python":
                steps.append(Step("python", i + 2, "\n".join(body)))
            elif fence[1] == "bash":
                steps += _bash_commands(body, i + 2)
            i = end
        i += 1
    return steps


def _bash_commands(body: list[str], first: int) -> list[Step]:
    steps, buffer, start = [], "", None
    for n, line in enumerate(body, first):
        start = n if start is None else start
        if line.rstrip().endswith("\\"):
            buffer += line.rstrip()[:-1] + " "
            continue
        words = shlex.split(buffer + line, comments=True)
        if words:
            steps.append(Step("bash", start, shlex.join(words), words))
        buffer, start = "", None
    return steps


def plan(step: Step, has_gpu: bool) -> tuple[list[str] | None, str]:
    """``(argv to run, what is expected)``; argv ``None`` with the reason when the step is not run."""
    if step.kind == "python":
        return [sys.executable, "-c", step.text], "exit 0"
    argv = step.argv
    if argv[0] in SKIP:
        return None, SKIP[argv[0]]
    if argv[:2] != ["python", "-m"] or not argv[2].startswith("rlwg."):
        return None, f"not a command of rlwg ({argv[0]})"
    program = argv[2].removeprefix("rlwg.")
    key = program
    if program == "fit":
        config = Path(argv[argv.index("--config") + 1]).stem
        if config in GPU_ONLY:
            if has_gpu:
                return None, f"{config} is a GPU run of many minutes"
            return [sys.executable, *argv[1:]], "gpu refusal"
        key = f"fit:{config}"
    return [sys.executable, *argv[1:], *SHORT.get(key, [])], "exit 0"


def write_downloads(folder: Path) -> None:
    """The README's downloads, as the converters' test fixtures, long enough for train and eval windows."""
    sys.path.insert(0, str(ROOT / "tests" / "data"))
    from convert_fixtures import write_coda, write_scand_bag, write_video

    write_coda(folder / "ROOT", seq="3", n=300)
    write_scand_bag(
        folder / "A_Spot_Library_Fountain_Tue_Nov_9_35.bag", "spot", camera_info=False, n_images=300
    )
    write_video(folder, n=300)  # walk.mp4, walk_tum.txt


def run_step(argv: list[str], cwd: Path, timeout: float = 1200) -> dict:
    """Run ``argv`` in ``cwd``; its exit status, output, wall seconds and longest silence."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("RLWG_TRACEBACK", None)
    started = last = time.monotonic()
    gap, chunks = 0.0, []
    proc = subprocess.Popen(argv, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    while True:
        ready, _, _ = select.select([proc.stdout], [], [], 5.0)
        now = time.monotonic()
        if ready:
            data = os.read(proc.stdout.fileno(), 65536)
            if not data:
                break
            chunks.append(data)
            gap, last = max(gap, now - last), now
        if now - started > timeout:
            proc.kill()
            chunks.append(b"\n[killed: timeout]")
            break
    rc = proc.wait()
    gap = max(gap, time.monotonic() - last)
    output = b"".join(chunks).decode(errors="replace")
    return {"rc": rc, "output": output, "seconds": time.monotonic() - started, "silence": gap}


def problems(result: dict, expect: str, cwd: Path) -> list[str]:
    out, found = result["output"], []
    if expect == "gpu refusal":
        lines = [line for line in out.splitlines() if line.strip()]
        if result["rc"] != 2 or len(lines) != 1 or "runs on a GPU" not in lines[-1]:
            found.append(
                f"expected one line saying the config needs a GPU, got rc {result['rc']}: {out[-500:]}"
            )
    elif result["rc"] != 0:
        found.append(f"exit status {result['rc']}: {out[-2000:]}")
    found += [f"prints {noise!r}" for noise in NOISE if noise in out]
    if EPOCH_BAR.search(out):
        found.append("shows Lightning's epoch bar")
    found += [
        f"left {name} in the working folder"
        for name in ("config.yaml", "lightning_logs")
        if (cwd / name).exists()
    ]
    return found


def run_readme(cwd: Path, log=print) -> list[dict]:
    """Run every step of README.md in ``cwd``; a record per step (``problems`` empty when it passed)."""
    import torch

    cwd.mkdir(parents=True, exist_ok=True)
    write_downloads(cwd)
    has_gpu = torch.cuda.is_available()
    records = []
    for step in readme_steps(README.read_text(encoding="utf-8")):
        argv, expect = plan(step, has_gpu)
        what = step.text if step.kind == "bash" else f"python snippet ({len(step.text.splitlines())} lines)"
        if argv is None:
            log(f"README:{step.line}: skipped, {expect}: {what}")
            records.append({"line": step.line, "step": what, "skipped": expect, "problems": []})
            continue
        result = run_step(argv, cwd)
        found = problems(result, expect, cwd)
        log(
            f"README:{step.line}: {'ok' if not found else 'FAILED'} in {result['seconds']:.0f} s "
            f"(longest silence {result['silence']:.0f} s): {what}" + "".join(f"\n    {p}" for p in found)
        )
        records.append({"line": step.line, "step": what, **result, "problems": found})
    return records


def test_readme_steps_are_read_from_the_readme():
    """The parser itself (fast): the README's commands, continuation lines joined, comments dropped."""
    steps = readme_steps(
        "text\n```bash\npython -m rlwg.fit --config configs/grpo.yaml \\\n  --trainer.max_steps 4   # four\n"
        "# a comment\nmake demo\n```\n```python\nprint(1)\n```\n"
    )
    assert [(s.kind, s.line, s.argv) for s in steps] == [
        (
            "bash",
            3,
            ["python", "-m", "rlwg.fit", "--config", "configs/grpo.yaml", "--trainer.max_steps", "4"],
        ),
        ("bash", 6, ["make", "demo"]),
        ("python", 9, []),
    ]
    real = readme_steps(README.read_text(encoding="utf-8"))
    programs = {s.argv[2] for s in real if s.kind == "bash" and s.argv[:2] == ["python", "-m"]}
    assert {"rlwg.fit", "rlwg.evaluate", "rlwg.convert"} <= programs
    assert any(s.kind == "python" for s in real)
    assert plan(
        Step("bash", 1, "", ["python", "-m", "rlwg.fit", "--config", "configs/grpo_paper.yaml"]), False
    )[1] == ("gpu refusal")


@pytest.mark.slow
def test_every_readme_command_passes_in_the_order_written(tmp_path):
    records = run_readme(tmp_path / "fresh")
    failed = [f"README:{r['line']}: {r['step']}: {r['problems']}" for r in records if r["problems"]]
    assert not failed, "\n".join(failed)


if __name__ == "__main__":
    import json

    workdir = Path(sys.argv[1]) if len(sys.argv) > 1 else Path("readme_run")
    results = run_readme(workdir, log=lambda line: print(line, flush=True))
    (workdir / "readme_run.json").write_text(json.dumps(results, indent=1) + "\n")  # each step's output
    sys.exit(1 if any(r["problems"] for r in results) else 0)
