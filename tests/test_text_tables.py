"""The one table writer: Markdown for files, rich text for the terminal, and the tables built on them."""

import pytest

from rlwg.text_tables import markdown_table, render


def test_markdown_table_known_answer():
    md = markdown_table(["Method", "T ↓", "note"], [["sft", "0.123", "a|b"]], ["left", "right", "center"])
    assert md == "| Method | T ↓ | note |\n|---|---:|:---:|\n| sft | 0.123 | a\\|b |\n"
    assert markdown_table(["a", "b"], []).splitlines()[1] == "|---|---:|"
    with pytest.raises(ValueError, match="row 0 has 1 cells for 2 columns"):
        markdown_table(["a", "b"], [["x"]])
    with pytest.raises(ValueError, match="alignments"):
        markdown_table(["a"], [["x"]], ["middle"])


def test_render_keeps_every_cell_on_one_line_in_its_column():
    cells = [["counterfactual", "12.3456 -> 11.2345", "0.1000 -> 0.0900"], ["seen", "1.0 -> 2.0", "3 -> 4"]]
    text = render(["regime", "T (m) lower", "R (rad) lower"], cells, title="GRPO")
    lines = text.splitlines()
    assert lines[0].strip() == "GRPO" and "\x1b" not in text
    header = next(ln for ln in lines if "regime" in ln)
    rows = [ln for ln in lines if ln.lstrip().startswith(("counterfactual", "seen"))]
    assert len(rows) == 2
    # right-aligned value columns: every row's cell ends where its header ends; the first column is left
    for name, values in (("T (m) lower", ("11.2345", "2.0")), ("R (rad) lower", ("0.0900", "4"))):
        end = header.index(name) + len(name)
        assert [row.index(v) + len(v) for row, v in zip(rows, values)] == [end, end]
    assert rows[0].index("counterfactual") == rows[1].index("seen") == header.index("regime")


def test_evaluator_report_tables_share_the_writer():
    from rlwg.evaluator_report import COLUMNS, markdown, table_rows

    row = dict.fromkeys(COLUMNS, 0.5)
    result = {
        "weights": "w", "device": "cpu", "num_clips": 2, "pure_noise_valid_fraction": 0.0,
        "regimes": {"seen": {"clean": row}}, "network_only": {"seen": {"clean": row}},
    }  # fmt: skip
    header, rows = table_rows(result)
    assert header[:4] == ["evaluator", "regime", "condition", "clips"] and len(rows) == 2
    assert rows[1][:4] == ["network only", "seen", "clean", "2"] and rows[1][4] == "0.5000"
    assert markdown(result).endswith(markdown_table(header, rows, ["left"] * 4 + ["right"] * len(COLUMNS)))
