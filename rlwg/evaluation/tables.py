"""Tables 1 and 2 of the paper (and the synthetic world's ground-truth table) from the stored records.

``summarize`` turns per-rollout records into one :class:`Stat` per (method, regime, metric); the writers
lay those out as Markdown, CSV and JSON. Table 1: rows = methods, columns = regime x {T, R, V, DTRI (%)},
means over every sequence and rollout. Table 2: mean +- std of T and R over the stochastic rollouts
(the std pooled over sequences and rollouts, the paper's reliability statistic) with, beside it, the
within-sequence std (the std over the K rollouts of one context, averaged over contexts), which isolates
the sampler's noise from the spread between sequences. Standard deviations are population ones. The median
table: the medians of T and R over the same values, which a few rollouts read far off (T is heavy-tailed:
single rollouts above 100 m beside a median near 10) cannot move.
"""

from __future__ import annotations

import csv
import json
import math
import statistics
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from rlwg.data.regime_source import REGIMES
from rlwg.metrics import METRICS
from rlwg.text_tables import markdown_table


@dataclass(frozen=True)
class MetricSpec:
    name: str
    label: str
    higher_is_better: bool
    scale: float  # stored value -> displayed value (DTRI is stored as a fraction, shown in %)
    digits: int


TABLE1_METRICS = tuple(
    MetricSpec(name, label, METRICS[name].higher_is_better, scale, digits)
    for name, label, scale, digits in (("T", "T", 1.0, 3), ("R", "R", 1.0, 3), ("V", "V", 1.0, 3),
                                       ("DTRI", "DTRI (%)", 100.0, 1))
)  # fmt: skip
TABLE2_METRICS = TABLE1_METRICS[:2]
GT_METRICS = (
    MetricSpec("psnr", "PSNR (dB)", True, 1.0, 2),
    MetricSpec("ssim", "SSIM", True, 1.0, 4),
)


@dataclass(frozen=True)
class Stat:
    """Statistics of one metric of one method in one regime (in stored units)."""

    mean: float
    std: float
    std_within: float | None  # mean over sequences of the std over their rollouts; None with K = 1
    n: int  # valid (sequence, rollout) values
    n_invalid: int  # records whose value is missing (invalid rollout or metric not available)
    median: float = math.nan  # over the same values as the mean


def _pop_std(values: Sequence[float]) -> float:
    m = math.fsum(values) / len(values)
    return math.sqrt(math.fsum((v - m) ** 2 for v in values) / len(values))


def summarize(records: Iterable[dict[str, Any]]) -> dict[tuple[str, str, str], Stat]:
    """``{(method, regime, metric): Stat}`` over every metric field present in the records."""
    values: dict[tuple[str, str, str], dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
    invalid: dict[tuple[str, str, str], int] = defaultdict(int)
    metric_names = {m.name for m in TABLE1_METRICS + GT_METRICS}
    for r in records:
        for name in metric_names & r.keys():
            key = (r["checkpoint"], r["regime"], name)
            v = r[name]
            if v is None or not math.isfinite(v):
                invalid[key] += 1
            else:
                values[key][int(r["index"])].append(float(v))
    out = {}
    for key in sorted(set(values) | set(invalid)):
        groups = values.get(key, {})
        flat = [v for idx in sorted(groups) for v in groups[idx]]
        if not flat:
            out[key] = Stat(math.nan, math.nan, None, 0, invalid[key])
            continue
        within = [_pop_std(g) for g in groups.values() if len(g) >= 2]
        out[key] = Stat(
            mean=math.fsum(flat) / len(flat),
            std=_pop_std(flat),
            std_within=math.fsum(within) / len(within) if within else None,
            n=len(flat),
            n_invalid=invalid[key],
            median=statistics.median(flat),
        )
    return out


def _order(summary: dict, methods: Sequence[str] | None, regimes: Sequence[str] | None):
    present_methods = {k[0] for k in summary}
    present_regimes = {k[1] for k in summary}
    methods = [m for m in (methods or sorted(present_methods)) if m in present_methods]
    if regimes is None:
        regimes = [g for g in REGIMES if g in present_regimes] + sorted(present_regimes - set(REGIMES))
    return methods, [g for g in regimes if g in present_regimes]


def _fmt(x: float | None, digits: int) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def _arrow(spec: MetricSpec) -> str:
    return "↑" if spec.higher_is_better else "↓"


def _cell(stat: Stat | None, spec: MetricSpec, with_std: bool, value: str = "mean") -> str:
    if stat is None:
        return "–"
    shown = _fmt(getattr(stat, value) * spec.scale, spec.digits)
    if not with_std:
        return shown
    return f"{shown} ± {_fmt(stat.std * spec.scale, spec.digits)}"


def _json_cell(stat: Stat | None, spec: MetricSpec) -> dict[str, Any] | None:
    if stat is None:
        return None
    d = asdict(stat)
    for f in ("mean", "std", "std_within", "median"):
        if d[f] is not None:
            d[f] = d[f] * spec.scale if math.isfinite(d[f]) else None
    return d


def metric_table(
    summary: dict[tuple[str, str, str], Stat],
    metrics: Sequence[MetricSpec],
    *,
    methods: Sequence[str] | None = None,
    regimes: Sequence[str] | None = None,
    with_std: bool = False,
    within: bool = False,
    value: str = "mean",
) -> tuple[str, list[list[str]], dict[str, Any]]:
    """One table: Markdown text, CSV rows (header first) and a JSON-ready dict, in displayed units.

    ``value``: the statistic shown, ``"mean"`` or ``"median"`` (a CSV column ``regime/metric_median``).
    """
    if value not in ("mean", "median"):
        raise ValueError(f"value must be 'mean' or 'median', got {value!r}")
    suffix = "" if value == "mean" else f"_{value}"
    methods, regimes = _order(summary, methods, regimes)
    header = ["Method"] + [f"{g.capitalize()} {m.label} {_arrow(m)}" for g in regimes for m in metrics]
    csv_rows: list[list[str]] = [["method"]]
    for g in regimes:
        for m in metrics:
            csv_rows[0] += [f"{g}/{m.name}{suffix}"] + ([f"{g}/{m.name}_std"] if with_std else [])
            csv_rows[0] += [f"{g}/{m.name}_std_within"] if within else []
    md_rows, js = [], {}
    for method in methods:
        md_row, csv_row, js[method] = [method], [method], {}
        for g in regimes:
            js[method][g] = {}
            for m in metrics:
                stat = summary.get((method, g, m.name))
                md_row.append(_cell(stat, m, with_std, value))
                shown = None if stat is None else getattr(stat, value) * m.scale
                csv_row.append(_fmt(shown, 8))
                if with_std:
                    csv_row.append(_fmt(None if stat is None else stat.std * m.scale, 8))
                if within:
                    sw = None if stat is None or stat.std_within is None else stat.std_within * m.scale
                    csv_row.append(_fmt(sw, 8))
                js[method][g][m.name] = _json_cell(stat, m)
        md_rows.append(md_row)
        csv_rows.append(csv_row)
    md = markdown_table(header, md_rows)
    if within:
        w_header = ["Method"] + [f"{g.capitalize()} σ_rollouts({m.label})" for g in regimes for m in metrics]
        w_rows = []
        for method in methods:
            row = [method]
            for g in regimes:
                for m in metrics:
                    stat = summary.get((method, g, m.name))
                    row.append(
                        _fmt(
                            None if stat is None or stat.std_within is None else stat.std_within * m.scale,
                            m.digits,
                        )
                    )
            w_rows.append(row)
        md += "\nWithin-sequence std (over the rollouts of one context, averaged over contexts):\n\n"
        md += markdown_table(w_header, w_rows)
    return md, csv_rows, js


def table1_rows(
    summary: dict[tuple[str, str, str], Stat],
    methods: Sequence[str] | None = None,
    regimes: Sequence[str] | None = None,
) -> tuple[list[str], list[list[str]]]:
    """Table 1's header and formatted rows (means), for :mod:`rlwg.text_tables`."""
    methods, regimes = _order(summary, methods, regimes)
    header = ["Method"] + [f"{g.capitalize()} {m.label} {_arrow(m)}" for g in regimes for m in TABLE1_METRICS]
    rows = [
        [method]
        + [_cell(summary.get((method, g, m.name)), m, False) for g in regimes for m in TABLE1_METRICS]
        for method in methods
    ]
    return header, rows


def _unreadable_note(summary: dict, methods: Sequence[str] | None, regimes: Sequence[str] | None) -> str:
    """Rollouts the 3D evaluator could not read get no T/R/DTRI (as in training); say how many."""
    methods, regimes = _order(summary, methods, regimes)
    parts = []
    for method in methods:
        for regime in regimes:
            s = summary.get((method, regime, "T"))
            if s is not None and s.n_invalid:
                parts.append(f"{method} / {regime}: {s.n_invalid} of {s.n + s.n_invalid}")
    if not parts:
        return ""
    return (
        "\nRollouts the 3D evaluator flagged unreadable (left out of T, R, DTRI): " + "; ".join(parts) + ".\n"
    )


def _unavailable_note(summary: dict, methods: Sequence[str] | None, regimes: Sequence[str] | None) -> str:
    """Regimes without a true video of the command (a real dataset's counterfactual) have no PSNR / SSIM."""
    methods, regimes = _order(summary, methods, regimes)
    missing = [
        g
        for g in regimes
        if any((s := summary.get((m, g, "psnr"))) is not None and s.n == 0 and s.n_invalid for m in methods)
    ]
    if not missing:
        return ""
    return (
        f"\nPSNR and SSIM are not available for {', '.join(missing)}: no true video of the commanded "
        "trajectory exists (on real data, counterfactual actions have no recording).\n"
    )


def dash_notes(
    summary: dict,
    metrics: Sequence[MetricSpec],
    methods: Sequence[str] | None = None,
    regimes: Sequence[str] | None = None,
    *,
    within: bool = False,
) -> str:
    """Why a cell of the table built from ``summary`` shows "–", one sentence per reason ("" when none)."""
    methods, regimes = _order(summary, methods, regimes)
    names = {m.name for m in metrics}
    absent, empty, single = [], [], False
    for method in methods:
        for regime in regimes:
            stats = {m: summary.get((method, regime, m)) for m in names}
            if all(stat is None for stat in stats.values()):
                absent.append(f"{method} / {regime}")
            elif any(stat is not None and stat.n == 0 for stat in stats.values()):
                empty.append(f"{method} / {regime}")
            single |= within and any(
                stat is not None and stat.n and stat.std_within is None for stat in stats.values()
            )
    notes = []
    if absent:
        notes.append(
            f"{', '.join(absent)} has no records: the method needs the true render of the command, which "
            "this regime does not have (real data under counterfactual actions)"
        )
    if empty:
        notes.append(f"{', '.join(empty)} has no readable rollout to compute it from")
    if single:
        notes.append("σ_rollouts needs at least 2 rollouts per sequence (--rollouts 2 or more)")
    return "".join(("\n" if i == 0 else "") + f"– where {note}.\n" for i, note in enumerate(notes))


def write_tables(
    records: Iterable[dict[str, Any]],
    out_dir: str | Path,
    *,
    methods: Sequence[str] | None = None,
    regimes: Sequence[str] | None = None,
) -> dict[str, Path]:
    """Write ``table1``, ``table2``, ``table_median`` and ``table_gt`` as ``.md``, ``.csv`` and ``.json``;
    return the paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = summarize(records)
    specs = {
        "table1": dict(metrics=TABLE1_METRICS),
        "table2": dict(metrics=TABLE2_METRICS, with_std=True, within=True),
        "table_median": dict(metrics=TABLE2_METRICS, value="median"),
        "table_gt": dict(metrics=GT_METRICS),
    }
    paths: dict[str, Path] = {}
    for name, kw in specs.items():
        if not any(k[2] in {m.name for m in kw["metrics"]} for k in summary):
            continue
        md, csv_rows, js = metric_table(summary, methods=methods, regimes=regimes, **kw)
        if name == "table1":
            md += _unreadable_note(summary, methods, regimes)
        if name == "table_gt":
            md += _unavailable_note(summary, methods, regimes)
        if name != "table_gt":  # its own note says which regimes have no ground truth
            md += dash_notes(summary, kw["metrics"], methods, regimes, within=kw.get("within", False))
        (out_dir / f"{name}.md").write_text(md, encoding="utf-8")
        with open(out_dir / f"{name}.csv", "w", newline="", encoding="utf-8") as f:
            csv.writer(f).writerows(csv_rows)
        (out_dir / f"{name}.json").write_text(
            json.dumps(js, indent=2, sort_keys=False) + "\n", encoding="utf-8"
        )
        paths.update({f"{name}.{ext}": out_dir / f"{name}.{ext}" for ext in ("md", "csv", "json")})
    return paths
