"""The evaluation's pictures (paper figures 3-6 in spirit), drawn headless from stored results.

Bar charts of Table 1 per regime, distributions of T and R, reward curves from Lightning ``metrics.csv``
training logs, top-down trajectories (commanded versus what the evaluator read from each rollout),
filmstrips of rollouts beside the true render, and GIF clips. Every function writes one file and uses
``matplotlib.figure.Figure`` directly (no pyplot state, no display backend).
"""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import imageio.v3 as iio
import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from rlwg.evaluation.exhibits import Exhibit, ode_name
from rlwg.evaluation.tables import TABLE1_METRICS, Stat

COLORS = ("#4C72B0", "#DD8452", "#55A868", "#C44E52", "#8172B3", "#937860", "#DA8BC3", "#8C8C8C")


def _color(i: int) -> str:
    return COLORS[i % len(COLORS)]


def bar_charts(
    summary: dict[tuple[str, str, str], Stat], path: Path, methods: Sequence[str], regimes: Sequence[str]
) -> Path:
    """One panel per Table 1 metric; bars = methods grouped by regime, whiskers = within-sequence std."""
    fig = Figure(figsize=(4.0 * len(TABLE1_METRICS), 3.4), layout="constrained")
    axes = fig.subplots(1, len(TABLE1_METRICS))
    width = 0.8 / max(len(methods), 1)
    for ax, spec in zip(axes, TABLE1_METRICS):
        for i, method in enumerate(methods):
            means, errs = [], []
            for regime in regimes:
                s = summary.get((method, regime, spec.name))
                means.append(math.nan if s is None else s.mean * spec.scale)
                errs.append(0.0 if s is None or s.std_within is None else s.std_within * spec.scale)
            x = np.arange(len(regimes)) + (i - (len(methods) - 1) / 2) * width
            ax.bar(x, means, width, yerr=errs, capsize=2, color=_color(i), label=method)
        ax.set_xticks(np.arange(len(regimes)), [r.capitalize() for r in regimes])
        ax.set_title(f"{spec.label} {'↑' if spec.higher_is_better else '↓'}")
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.savefig(path, dpi=100)
    return path


def distributions(
    records: Sequence[dict[str, Any]], path: Path, methods: Sequence[str], regimes: Sequence[str]
) -> Path:
    """Box plots of T (top) and R (bottom) per regime over every sequence and rollout of each method."""
    values: dict[tuple[str, str, str], list[float]] = defaultdict(list)
    for r in records:
        for name in ("T", "R"):
            v = r.get(name)
            if v is not None and math.isfinite(v):
                values[(r["checkpoint"], r["regime"], name)].append(v)
    fig = Figure(figsize=(3.6 * len(regimes), 5.6), layout="constrained")
    axes = np.asarray(fig.subplots(2, len(regimes), squeeze=False))
    for col, regime in enumerate(regimes):
        for row, (name, unit) in enumerate((("T", "m"), ("R", "rad"))):
            ax = axes[row, col]
            data = [values.get((m, regime, name), []) for m in methods]
            keep = [i for i, d in enumerate(data) if d]
            if keep:
                box = ax.boxplot([data[i] for i in keep], patch_artist=True, showfliers=True)
                for patch, i in zip(box["boxes"], keep):
                    patch.set_facecolor(_color(i))
                    patch.set_alpha(0.6)
                ax.set_xticks(
                    np.arange(1, len(keep) + 1), [methods[i] for i in keep], rotation=30, fontsize=7
                )
            ax.set_title(f"{regime.capitalize()}: {name} ({unit})", fontsize=9)
            ax.grid(axis="y", alpha=0.3)
    fig.savefig(path, dpi=100)
    return path


def read_metrics_csv(path: str | Path) -> dict[str, list[tuple[float, float]]]:
    """``{column: [(step, value), ...]}`` of a Lightning CSVLogger ``metrics.csv``; blank cells skipped.

    The standard library's ``csv`` rather than pandas: pandas is only the ``datasets`` extra, and the
    curves need no more than one pass over the rows.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"training log {path} not found; pass the metrics.csv a CSVLogger wrote")
    series: dict[str, list[tuple[float, float]]] = defaultdict(list)
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames is None or "step" not in reader.fieldnames:
            raise ValueError(f"{path} has no 'step' column; is it a Lightning CSVLogger metrics.csv?")
        for row in reader:
            if not row.get("step"):
                continue
            step = float(row["step"])
            for key, cell in row.items():
                if key in ("step", "epoch") or cell in (None, ""):
                    continue
                try:
                    series[key].append((step, float(cell)))
                except ValueError:
                    continue
    return dict(series)


# what a GRPO run's reward curves show beside its rewards: the KL to the reference and the unreadable share
CURVE_EXTRAS = ("kl_ref", "invalid_ratio")
_NOT_CURVES = ("sec/", "sec_per_iter", "/std", "/min", "/max", "zero_std")


def curve_columns(columns: Sequence[str], match: str = "reward") -> list[str]:
    """The panels of :func:`reward_curves`: the columns holding ``match`` that are rewards, not timings
    (``sec/rewards``) or spreads (``reward/trans/std``); the summed reward first, then the rest sorted,
    then the KL and the unreadable share when the run logged its rewards and them."""
    picked = sorted(c for c in set(columns) if match in c and not any(x in c for x in _NOT_CURVES))
    picked.sort(key=lambda c: (c != "reward/sum/mean", c.startswith("val/"), c))
    return picked + [c for c in CURVE_EXTRAS if picked and c in columns]


def reward_curves(logs: dict[str, str | Path], path: Path, *, match: str = "reward") -> Path | None:
    """One panel per quantity of :func:`curve_columns` in any run's log; one line per training run."""
    runs = {name: read_metrics_csv(p) for name, p in logs.items()}
    columns = curve_columns([c for series in runs.values() for c in series], match)
    if not columns:
        return None
    ncol = min(3, len(columns))
    nrow = math.ceil(len(columns) / ncol)
    fig = Figure(figsize=(5.0 * ncol, 3.4 * nrow), layout="constrained")
    axes = np.asarray(fig.subplots(nrow, ncol, squeeze=False)).ravel()
    for ax, column in zip(axes, columns):
        for i, (name, series) in enumerate(runs.items()):
            points = sorted(series.get(column, []))
            if points:
                ax.plot(*zip(*points), color=_color(i), label=name, lw=1.2)
        ax.set_title(column, fontsize=10)
        ax.set_xlabel("iteration")
        ax.grid(alpha=0.3)
    for ax in axes[len(columns) :]:
        ax.set_visible(False)
    # every run in the legend, also one that logs none of the first panel's column (T+R has no DTRI)
    handles = [Line2D([], [], color=_color(i), lw=1.2, label=name) for i, name in enumerate(runs)]
    axes[0].legend(handles=handles, fontsize=7)
    fig.savefig(path, dpi=100)
    return path


def trajectory_plot(exhibits: Sequence[Exhibit], path: Path, methods: Sequence[str]) -> Path:
    """Top-down (x right, z forward) paths: commanded (black) and each rollout as read by the evaluator."""
    n = len(exhibits)
    ncol = min(4, n)
    nrow = math.ceil(n / ncol)
    fig = Figure(figsize=(3.2 * ncol, 3.2 * nrow), layout="constrained")
    axes = np.asarray(fig.subplots(nrow, ncol, squeeze=False)).ravel()
    for ax, ex in zip(axes, exhibits):
        ax.plot(ex.t_cmd[:, 0], ex.t_cmd[:, 2], "k--o", ms=2.5, lw=1.5, label="commanded")
        for i, method in enumerate(methods):
            for k, t in enumerate(ex.t_est.get(method, [])):
                ax.plot(
                    t[:, 0], t[:, 2], color=_color(i), lw=0.9, alpha=0.8, label=method if k == 0 else None
                )
        ax.set_title(f"{ex.regime} #{ex.index}", fontsize=9)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("z (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    for ax in axes[n:]:
        ax.set_visible(False)
    axes[0].legend(fontsize=7)
    fig.savefig(path, dpi=100)
    return path


def _rows(ex: Exhibit, methods: Sequence[str], rollouts_per_method: int) -> list[tuple[str, np.ndarray]]:
    """``(label, video)`` rows: the truth, then per method its ODE rollout (when saved) and SDE ones."""
    rows = [("truth", ex.truth)] if ex.truth is not None else []
    for method in methods:
        ode = ex.rollouts.get(ode_name(method), [])
        if len(ode):
            rows.append((f"{method} ODE", ode[0]))
        videos = ex.rollouts.get(method, [])
        # a deterministic method (copy-x0) repeats itself: one row says it all
        if len(videos) and all(np.array_equal(videos[0], v) for v in videos[1:]):
            rows.append((method, videos[0]))
            continue
        sde = " SDE" if len(ode) else ""
        for k, video in enumerate(videos[:rollouts_per_method]):
            rows.append((f"{method}{sde} #{k}", video))
    return rows


def filmstrip(ex: Exhibit, path: Path, methods: Sequence[str], *, rollouts_per_method: int = 2) -> Path:
    """Frames left to right; the true render on top, then per method its ODE rollout (eta 0, when saved:
    what the model predicts without the SDE's noise) and its first SDE rollouts."""
    rows = _rows(ex, methods, rollouts_per_method)
    if not rows:
        raise ValueError(f"exhibit {ex.regime} #{ex.index} holds neither a true render nor rollouts")
    T, H, W = rows[0][1].shape[:3]
    gap = 2
    mosaic = np.full((len(rows) * (H + gap) - gap, T * (W + gap) - gap, 3), 255, np.uint8)
    for r, (_, video) in enumerate(rows):
        for t in range(T):
            mosaic[r * (H + gap) : r * (H + gap) + H, t * (W + gap) : t * (W + gap) + W] = video[t]
    scale = 1.6 / 64
    fig = Figure(figsize=(mosaic.shape[1] * scale + 1.4, mosaic.shape[0] * scale + 0.4), layout="constrained")
    ax = fig.subplots()
    ax.imshow(mosaic, interpolation="nearest")
    ax.set_yticks([r * (H + gap) + H / 2 for r in range(len(rows))], [name for name, _ in rows], fontsize=8)
    ax.set_xticks([t * (W + gap) + W / 2 for t in range(T)], [str(t) for t in range(T)], fontsize=7)
    ax.set_title(f"{ex.regime} #{ex.index} (frame 0 = context)", fontsize=9)
    fig.savefig(path, dpi=100)
    return path


def _label(text: str, width: int, height: int = 14) -> np.ndarray:
    """A white ``(height, width, 3)`` strip with ``text`` in black, shrunk to fit the width."""
    import cv2

    strip = np.full((height, width, 3), 255, np.uint8)
    scale = 0.35
    while scale > 0.2 and cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] > width - 2:
        scale -= 0.025
    cv2.putText(strip, text, (1, height - 4), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return strip


def gif_clip(ex: Exhibit, path: Path, methods: Sequence[str], *, fps: float = 4.0, upscale: int = 2) -> Path:
    """Side-by-side clip (truth first, then each method's ODE and first SDE rollout), nearest-neighbour
    upscaled, each panel labelled above and the frame number in the corner of the first."""
    rows = _rows(ex, methods, 1)
    if not rows:
        raise ValueError(f"exhibit {ex.regime} #{ex.index} holds neither a true render nor rollouts")
    H, W = rows[0][1].shape[1:3]
    gap = np.full((H * upscale + 14, 2, 3), 255, np.uint8)
    labels = [_label(name, W * upscale) for name, _ in rows]
    frames = []
    for t in range(rows[0][1].shape[0]):
        parts = []
        for r, (_, video) in enumerate(rows):
            panel = video[t].repeat(upscale, 0).repeat(upscale, 1)
            title = _label(f"{rows[r][0]}  t={t}", W * upscale) if r == 0 else labels[r]
            parts += [np.concatenate([title, panel], axis=0), gap]
        frames.append(np.concatenate(parts[:-1], axis=1))
    iio.imwrite(path, np.stack(frames), duration=1000.0 / fps, loop=0)
    return path
