"""``python -m rlwg.<program> ARGS`` as a user types it, without paying the interpreter's start each time.

A server process imports torch, Lightning and the programs once, runs no tensor operation, and forks a
child per command. The child takes the command's working directory, environment and ``sys.argv``, points
file descriptors 1 and 2 at files (so every writer is captured: print, logging handlers, warnings, C
code) and runs the program's module as ``__main__``, exactly as ``python -m`` does; its exit status is the
command's. What a command sees differs from a fresh interpreter only in modules being imported already.

Run as a script, this file is the server: one JSON request per line on stdin
(``{"program", "args", "cwd", "env"}``), one JSON answer per line on stdout (``{"returncode", "stdout",
"stderr"}``).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

PROGRAMS = ("fit", "evaluate", "convert")


def _serve() -> None:
    import importlib

    import lightning  # noqa: F401  (the imports a command would pay for, once)
    import torch  # noqa: F401

    for program in PROGRAMS:
        importlib.import_module(f"rlwg.{program}")
    answers = sys.stdout
    for line in sys.stdin:
        request = json.loads(line)
        with tempfile.TemporaryDirectory() as tmp:
            out, err = Path(tmp) / "stdout", Path(tmp) / "stderr"
            pid = os.fork()
            if pid == 0:
                _child(request, out, err)
            _, status = os.waitpid(pid, 0)
            code = os.waitstatus_to_exitcode(status)
            answer = {"returncode": code, "stdout": out.read_text(), "stderr": err.read_text()}
        answers.write(json.dumps(answer) + "\n")
        answers.flush()


def _child(request: dict, out: Path, err: Path) -> None:
    import runpy

    code = 0
    try:
        os.chdir(request["cwd"])
        os.environ.clear()
        os.environ.update(request["env"])
        for fd, path in ((1, out), (2, err)):
            handle = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
            os.dup2(handle, fd)
            os.close(handle)
        module = f"rlwg.{request['program']}"
        sys.argv = [module, *request["args"]]
        sys.modules.pop(module, None)  # python -m runs the module before any import of it, as __main__
        runpy.run_module(module, run_name="__main__", alter_sys=True)
    except SystemExit as exit_:
        if exit_.code is None:
            code = 0
        elif isinstance(exit_.code, int):
            code = exit_.code
        else:
            print(exit_.code, file=sys.stderr)
            code = 1
    except BaseException:
        import traceback

        traceback.print_exc()
        code = 1
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


class ForkedPrograms:
    """The client: ``run(program, args, cwd, env)`` -> ``subprocess.CompletedProcess``."""

    def __init__(self, root: Path):
        env = {**os.environ, "PYTHONPATH": str(root), "OMP_NUM_THREADS": "1"}
        self.process = subprocess.Popen(
            [sys.executable, __file__], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env
        )

    def run(self, program: str, args: list[str], cwd: Path, env: dict) -> subprocess.CompletedProcess:
        if program not in PROGRAMS:
            raise ValueError(f"the fork server preloads {PROGRAMS}, not {program!r}")
        request = {"program": program, "args": list(args), "cwd": str(cwd), "env": env}
        self.process.stdin.write(json.dumps(request) + "\n")
        self.process.stdin.flush()
        line = self.process.stdout.readline()
        if not line:
            raise RuntimeError(f"the fork server stopped (exit status {self.process.poll()})")
        answer = json.loads(line)
        return subprocess.CompletedProcess(
            [sys.executable, "-m", f"rlwg.{program}", *args],
            answer["returncode"],
            answer["stdout"],
            answer["stderr"],
        )

    def close(self) -> None:
        self.process.stdin.close()
        self.process.wait(timeout=30)
        self.process.stdout.close()


if __name__ == "__main__":
    _serve()
