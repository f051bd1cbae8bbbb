"""Tables as text: ``rich`` tables for the terminal, one Markdown writer for files.

Every table the package shows (the evaluation's Tables 1-2, GRPO's before/after table, the SFT regime
table, the 3D evaluator's report) is a header and rows of already formatted cells; :func:`render` and
:func:`print_table` draw them with ``rich`` (column alignment, a title), :func:`markdown_table` writes
the same cells as a GitHub Markdown table.
"""

from __future__ import annotations

import io
import sys
from collections.abc import Sequence
from typing import TextIO

from rich import box
from rich.console import Console
from rich.table import Table

# wide enough that no cell of our tables wraps; rich then draws each at its natural width
RENDER_WIDTH = 240


def _align(header: Sequence[str], align: Sequence[str] | None) -> list[str]:
    align = list(align) if align is not None else ["left"] + ["right"] * (len(header) - 1)
    if len(align) != len(header):
        raise ValueError(f"got {len(align)} alignments for {len(header)} columns")
    bad = [a for a in align if a not in ("left", "right", "center")]
    if bad:
        raise ValueError(f"alignments must be 'left', 'right' or 'center', got {bad}")
    return align


def _check_rows(header: Sequence[str], rows: Sequence[Sequence[str]]) -> None:
    for i, row in enumerate(rows):
        if len(row) != len(header):
            raise ValueError(f"row {i} has {len(row)} cells for {len(header)} columns: {list(row)}")


def markdown_table(
    header: Sequence[str], rows: Sequence[Sequence[str]], align: Sequence[str] | None = None
) -> str:
    """A GitHub Markdown table (first column left-aligned, the rest right-aligned by default)."""
    _check_rows(header, rows)
    marks = {"left": "---", "right": "---:", "center": ":---:"}
    rule = "|" + "|".join(marks[a] for a in _align(header, align)) + "|"
    lines = ["| " + " | ".join(map(str, header)) + " |", rule]
    lines += ["| " + " | ".join(str(c).replace("|", "\\|") for c in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def render(
    header: Sequence[str],
    rows: Sequence[Sequence[str]],
    *,
    title: str | None = None,
    align: Sequence[str] | None = None,
) -> str:
    """The ``rich`` table as plain text (no colour codes), the same in a terminal and in a log file."""
    _check_rows(header, rows)
    table = Table(title=title, box=box.SIMPLE_HEAD, title_justify="left", pad_edge=False)
    for name, a in zip(header, _align(header, align)):
        table.add_column(str(name), justify=a, no_wrap=True)
    for row in rows:
        table.add_row(*map(str, row))
    buf = io.StringIO()
    Console(file=buf, width=RENDER_WIDTH, color_system=None, legacy_windows=False).print(table)
    return "\n".join(line.rstrip() for line in buf.getvalue().splitlines()).strip("\n") + "\n"


def print_table(
    header: Sequence[str],
    rows: Sequence[Sequence[str]],
    *,
    title: str | None = None,
    align: Sequence[str] | None = None,
    file: TextIO | None = None,
) -> None:
    """Print :func:`render`'s table to ``file`` (default stdout)."""
    print(render(header, rows, title=title, align=align), file=file or sys.stdout, flush=True)


__all__ = ["markdown_table", "print_table", "render"]
