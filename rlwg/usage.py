"""How the programs (``python -m rlwg.<program>``) answer a mistake: one line, exit status 2, no traceback.

A :class:`UsageError` carries that line: it names the option, argument or file, what is wrong with it
and what to do. :func:`run_program` is each program's ``__main__``: it prints the line as
``rlwg.<program>: <line>`` and exits with status 2 (``RLWG_TRACEBACK=1`` shows the traceback instead).
:class:`ArgumentParser` is argparse's parser whose errors are such lines (argparse prints its whole usage
block first), and :func:`count` / :func:`positive` are argument types that name the bound they check.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from typing import Any, NoReturn

USAGE_EXIT = 2  # argparse's status for a command-line mistake


class UsageError(SystemExit):
    """A mistake in what the user gave a program; ``str(err)`` is the one line that says so.

    ``printed``: the line is on stderr already (a command-line parse error, printed where it is found as
    argparse does), and the exit status is 2 wherever the error ends the process.
    """

    def __init__(self, message: str, *, printed: bool = False) -> None:
        super().__init__(message)
        self.message, self.printed = message, printed
        if printed:
            self.code = USAGE_EXIT


def program_name(prog: str) -> str:
    """``"python -m rlwg.convert video"`` -> ``"rlwg.convert"``, the name an answer starts with."""
    return prog.removeprefix("python -m ").split()[0]


def parse_error(prog: str, message: str) -> NoReturn:
    """A command-line mistake: its line on stderr now, then a printed :class:`UsageError`."""
    print(f"{program_name(prog)}: {message}", file=sys.stderr, flush=True)
    raise UsageError(message, printed=True)


def run_program(main: Callable[[], Any], prog: str) -> None:
    """Run ``main()``; a :class:`UsageError` becomes ``prog: message`` on stderr and exit status 2."""
    try:
        main()
    except UsageError as err:
        if os.environ.get("RLWG_TRACEBACK") == "1":
            raise
        if not err.printed:
            print(f"{prog}: {err.message}", file=sys.stderr, flush=True)
        raise SystemExit(USAGE_EXIT) from None


class ArgumentParser(argparse.ArgumentParser):
    """argparse's parser, its errors one line naming the argument (without the usage block)."""

    def error(self, message: str) -> NoReturn:
        parse_error(self.prog, f"{message} (`{self.prog} --help` lists the arguments)")


def count(minimum: int = 1) -> Callable[[str], int]:
    """An argparse type: an integer ``>= minimum``; its error names the bound (``an integer >= 1``)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {value}")
        return value

    parse.__name__ = f"integer >= {minimum}"
    return parse


def positive(text: str) -> float:
    """An argparse type: a finite number ``> 0``."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number > 0, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {value}")
    return value
