"""Everything after the loop: tables, figures and one ``report.md`` that links them, from the store alone."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from rlwg.evaluation import figures
from rlwg.evaluation.exhibits import load_exhibits
from rlwg.evaluation.methods import ORACLE
from rlwg.evaluation.tables import summarize, write_tables


def select(
    records: Sequence[dict[str, Any]], methods: Sequence[str], regimes: Sequence[str], num_sequences: int
) -> list[dict[str, Any]]:
    """The records of this run's methods, regimes and first ``num_sequences`` sequences.

    A store may hold more: a resumed run can have added checkpoints, regimes or sequences.
    """
    m, g = set(methods), set(regimes)
    return [r for r in records if r["checkpoint"] in m and r["regime"] in g and r["index"] < num_sequences]


def write_outputs(
    records: Sequence[dict[str, Any]],
    out_dir: Path,
    methods: Sequence[str],
    regimes: Sequence[str],
    *,
    train_logs: Mapping[str, str | Path] | None = None,
    exhibits_dir: Path | None = None,
    header: Mapping[str, Any] | None = None,
    draw_figures: bool = True,
    data: str = "synthetic",
) -> Path:
    """Write the tables, the figures under ``out_dir/figures`` and ``out_dir/report.md``; return its path.

    ``data`` is what the records were scored on (``"synthetic"`` or a sequence folder): the report
    says what the truth and the oracle row are for it.
    """
    out_dir = Path(out_dir)
    fig_dir = out_dir / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    tables = write_tables(records, out_dir, methods=methods, regimes=regimes)
    summary = summarize(records)
    present = [g for g in regimes if any(k[1] == g for k in summary)]

    made: list[tuple[str, Path]] = []
    clips: list[tuple[str, Path]] = []
    if draw_figures and summary:
        made.append(
            (
                "Table 1 metrics per regime",
                figures.bar_charts(summary, fig_dir / "bars.png", methods, present),
            )
        )
        made.append(
            (
                "T and R distributions",
                figures.distributions(records, fig_dir / "distributions.png", methods, present),
            )
        )
    if draw_figures and train_logs:
        curves = figures.reward_curves(train_logs, fig_dir / "reward_curves.png")
        if curves is not None:
            made.append(("Reward curves of the training runs", curves))
    shown = [m for m in methods if m != ORACLE]  # the oracle row is the truth row already
    if draw_figures and exhibits_dir is not None and exhibits_dir.is_dir():
        for regime in present:
            exs = load_exhibits(exhibits_dir, list(methods), [regime])
            if not exs:
                continue
            # the evaluator's reading of the true render (oracle) shows its own error beside the rollouts
            path = figures.trajectory_plot(exs, fig_dir / f"trajectories_{regime}.png", list(methods))
            made.append((f"Trajectories, {regime} (top-down; commanded vs evaluated)", path))
            for ex in exs:
                stem = f"{regime}_{ex.index:05d}"
                made.append(
                    (
                        f"Filmstrip {regime} #{ex.index}",
                        figures.filmstrip(ex, fig_dir / f"film_{stem}.png", shown),
                    )
                )
                clips.append(
                    (f"{regime} #{ex.index}", figures.gif_clip(ex, fig_dir / f"clip_{stem}.gif", shown))
                )

    lines = ["# rlwg evaluation report", ""]
    for key, value in (header or {}).items():
        lines.append(f"- **{key}**: {value}")
    if data == "synthetic":
        truth = "the true render of the commanded trajectory"
        truth_title = "Ground truth of the synthetic world: PSNR and SSIM against the true render"
    else:
        truth = (
            f"the recorded frames of {data} (where the command is the recorded one; counterfactual "
            "commands have no true video, so no oracle row, PSNR or SSIM)"
        )
        truth_title = f"Ground truth of {data}: PSNR and SSIM against the recorded frames"
    lines += [
        "",
        "T = -r_trans (m), R = -r_rot (rad), V = r_v, DTRI = r_dtr in %, computed with the training's "
        f"reward code and frozen evaluators. The `oracle` row scores {truth}: its T and R are the 3D "
        "evaluator's own error, the floor under every other row. `copy-x0` repeats the context frame.",
        "",
    ]
    sections = (
        ("table1", "Table 1: mean over sequences and rollouts"),
        ("table2", "Table 2: mean ± std of T and R over the stochastic rollouts"),
        (
            "table_median",
            "Medians of T and R over sequences and rollouts (robust to the few far-off readings)",
        ),
        ("table_gt", truth_title),
    )
    for name, title in sections:
        if f"{name}.md" in tables:
            text = tables[f"{name}.md"].read_text(encoding="utf-8")
            lines += [f"## {title}", "", text, f"([csv]({name}.csv), [json]({name}.json))", ""]
    if made:
        lines += ["## Figures", ""]
        for title, path in made:
            lines += [f"### {title}", "", f"![{title}]({path.relative_to(out_dir).as_posix()})", ""]
    if clips:
        lines += ["## Clips (truth first, then each model's ODE rollout and first SDE rollout)", ""]
        lines += [f"- [{title}]({path.relative_to(out_dir).as_posix()})" for title, path in clips]
        lines.append("")
    report = out_dir / "report.md"
    report.write_text("\n".join(lines), encoding="utf-8")
    return report
