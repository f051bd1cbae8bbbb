"""Callbacks of post-training: progress, the collapse guard, the before/after table, the rollout strip.

``IterationProgressBar`` is Lightning's tqdm bar counted in optimizer steps (GRPO iterations) of
``max_steps`` instead of batches of an epoch, with a line per iteration (reward, KL, phase times).

``CollapseGuard`` watches the paper's failure modes (appendix "Failure Modes"): visual noise grows
until the 3D evaluator stops reading the rollouts (``invalid_ratio`` rises), the video reward
drops, or the policy drifts far from the reference (KL). ``BeforeAfterTable`` evaluates the world
model on small held-out ``seen`` and ``counterfactual`` sets at the start and at the end of fit and
prints T, R, V and DTRI side by side, then where the checkpoints and logs went.
"""

from __future__ import annotations

import logging
import math
import os
import re
import sys
import time
import warnings
from collections.abc import Sequence

import torch
from lightning.pytorch import Callback, LightningModule, Trainer
from lightning.pytorch.callbacks import ModelCheckpoint, TQDMProgressBar
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger
from lightning.pytorch.utilities import rank_zero_only, rank_zero_warn

from rlwg.text_tables import render

__all__ = [
    "BeforeAfterTable",
    "CollapseGuard",
    "heldout_batch",
    "heldout_summary",
    "IterationProgressBar",
    "RolloutStrip",
    "describe_outputs",
    "format_table",
    "quiet_lightning",
    "rollout_figure",
]

GRPO_LINE_METRICS = {"reward": "reward/sum/mean", "KL": "kl_ref", "unreadable": "invalid_ratio"}


# Lightning's notices that tell a user of rlwg nothing: advertising, a deprecation inside Lightning itself,
# and the frozen evaluators, reference and EMA copies that are in eval mode on purpose.
LIGHTNING_NOISE_WARNINGS = (r".*isinstance\(treespec, LeafSpec\)", r"Found \d+ module\(s\) in eval mode")
# (the seed is the config's seed_everything; the device lines list hardware rlwg does not use, and
# Lightning warns on its own when a GPU is there and not used)
LIGHTNING_NOISE_LOGS = ("💡 Tip:", "Seed set to", "GPU available:", "TPU available:", "HPU available:")


# Lightning prefixes its rank-zero lines with the rank where a launcher set one (RANK, LOCAL_RANK)
_RANK_PREFIX = re.compile(r"^\[rank: \d+\] ")


class _DropNotices(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not _RANK_PREFIX.sub("", str(record.getMessage())).startswith(LIGHTNING_NOISE_LOGS)


def quiet_lightning() -> None:
    """Filter :data:`LIGHTNING_NOISE_WARNINGS` and :data:`LIGHTNING_NOISE_LOGS` from this process's output."""
    for pattern in LIGHTNING_NOISE_WARNINGS:
        warnings.filterwarnings("ignore", message=pattern)
    for name in (
        "lightning.pytorch.utilities.rank_zero",
        "lightning.fabric.utilities.rank_zero",
        "lightning.fabric.utilities.seed",
    ):
        log = logging.getLogger(name)
        if not any(isinstance(f, _DropNotices) for f in log.filters):
            log.addFilter(_DropNotices())


def describe_outputs(trainer: Trainer) -> list[str]:
    """Where a run writes: the checkpoint folder (its last and best files once written), each log folder."""
    lines = []
    cb = trainer.checkpoint_callback
    if isinstance(cb, ModelCheckpoint):
        lines.append(
            f"checkpoints: {cb.dirpath} "
            f"(last: {cb.last_model_path or '-'}, best: {cb.best_model_path or '-'})"
        )
    for logger in trainer.loggers:
        kind = {CSVLogger: "CSV", TensorBoardLogger: "TensorBoard"}.get(type(logger), type(logger).__name__)
        lines.append(f"{kind} logs: {logger.log_dir}")
    return lines


def _scalar(value) -> float | None:
    value = torch.as_tensor(value)
    return float(value) if value.numel() == 1 else None


class IterationProgressBar(TQDMProgressBar):
    """One tqdm bar over the run's ``max_steps`` optimizer steps (GRPO iterations), not per epoch.

    Lightning's bar restarts every epoch and counts batches, which reads ``Epoch 3/-2`` for a run
    bounded by ``max_steps`` whose epoch is one batch. This bar counts ``trainer.global_step`` against
    ``max_steps`` (no total when only ``max_time`` bounds the run) with the module's progress-bar
    metrics beside it, and every ``every_n`` steps (and at least every ``every_s`` seconds, so slow steps
    still show progress) writes a line with ``line_metrics`` (label -> logged key; default GRPO's reward,
    KL and unreadable share) and the phase times the module logs as ``sec/<phase>``. It prints where
    the run writes at the start and, unless a :class:`BeforeAfterTable` does it, at the end. When stdout
    is not a terminal (a log file, a pipe) the bars are off and only the lines are printed, each on a
    line of its own. An iteration that follows one of more than ``slow_s`` seconds is announced by a line
    when it starts, so a long step is never silent.
    """

    def __init__(
        self,
        every_n: int = 1,
        line_metrics: dict[str, str] | None = None,
        refresh_rate: int = 1,
        leave: bool = True,
        every_s: float | None = 60.0,
        slow_s: float = 10.0,
    ) -> None:
        if every_n < 0:
            raise ValueError(f"every_n must be >= 0 (0: no lines), got {every_n}")
        if every_s is not None and not every_s > 0:
            raise ValueError(f"every_s must be > 0 or None (lines by step count only), got {every_s}")
        super().__init__(refresh_rate=refresh_rate, leave=False)
        self.every_n = every_n
        self.every_s = every_s
        self.line_metrics = dict(GRPO_LINE_METRICS if line_metrics is None else line_metrics)
        self._keep = leave
        self._last_line = time.monotonic()
        self.slow_s = slow_s
        self._step_start: float | None = None
        self._last_step_s = 0.0

    @property
    def is_disabled(self) -> bool:
        """The bars (not the lines) are off where stdout is no terminal: made disabled, they print nothing."""
        return super().is_disabled or not sys.stdout.isatty()

    def print(self, *args, sep: str = " ", **kwargs) -> None:
        """``LightningModule.print`` lands here: above the bar, or a plain line while no bar is shown."""
        self.print_line(sep.join(map(str, args)))

    def _total(self, trainer: Trainer) -> int | None:
        return trainer.max_steps if trainer.max_steps and trainer.max_steps > 0 else None

    def on_train_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        bound = f"for {trainer.max_steps} iterations" if self._total(trainer) else "until max_time"
        self.print_line(
            f"[rlwg] training {type(pl_module).__name__} {bound}, from iteration {trainer.global_step} "
            "(the first waits for the data loader's first batch)"
        )
        self._last_line = time.monotonic()
        for line in describe_outputs(trainer):
            self.print_line(f"[rlwg] {line}")
        self.train_progress_bar = self.init_train_tqdm()
        self.train_progress_bar.leave = self._keep
        self.train_progress_bar.reset(total=self._total(trainer))
        self.train_progress_bar.n = trainer.global_step
        self.train_progress_bar.set_description("iteration")
        self.train_progress_bar.refresh()

    def on_train_epoch_start(self, trainer: Trainer, *_) -> None:
        pass  # one bar for the whole run

    def on_train_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        pass

    def on_train_batch_start(self, trainer: Trainer, pl_module: LightningModule, batch, batch_idx) -> None:
        if self._last_step_s > self.slow_s:
            total = self._total(trainer)
            self.print_line(
                f"[rlwg] iteration {trainer.global_step + 1}"
                + (f"/{total}" if total else "")
                + f" started (the last took {self._last_step_s:.0f} s)"
            )
        self._step_start = time.monotonic()

    def on_train_batch_end(
        self, trainer: Trainer, pl_module: LightningModule, outputs, batch, batch_idx
    ) -> None:
        if self._step_start is not None:
            self._last_step_s = time.monotonic() - self._step_start
        step = trainer.global_step
        bar = self.train_progress_bar
        if bar is not None and not bar.disable:
            bar.n = step
            bar.set_postfix(self.get_metrics(trainer, pl_module), refresh=True)
        due = self.every_s is not None and time.monotonic() - self._last_line >= self.every_s
        if (self.every_n and step % self.every_n == 0) or due:
            self.print_line(self.iteration_line(trainer))
            self._last_line = time.monotonic()

    def iteration_line(self, trainer: Trainer) -> str:
        """``iteration k/N: reward ..., KL ... | sample 1.2 s, evaluate ...`` from the logged metrics."""
        metrics = trainer.callback_metrics
        total = self._total(trainer)
        parts = []
        for label, key in self.line_metrics.items():
            value = _scalar(metrics[key]) if key in metrics else None
            if value is not None:
                parts.append(f"{label} {value:.4g}")
        phases = [
            f"{key[4:]} {_scalar(v):.1f} s"
            for key, v in metrics.items()
            if key.startswith("sec/") and _scalar(v) is not None
        ]
        head = f"iteration {trainer.global_step}" + (f"/{total}" if total else "")
        return head + ": " + ", ".join(parts) + (" | " + ", ".join(phases) if phases else "")

    def on_validation_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        super().on_validation_start(trainer, pl_module)
        if not trainer.sanity_checking:
            self.print_line(f"[rlwg] validation at iteration {trainer.global_step}")

    def on_fit_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if not any(isinstance(cb, BeforeAfterTable) for cb in trainer.callbacks):
            for line in describe_outputs(trainer):
                self.print_line(f"[rlwg] {line}")

    @rank_zero_only
    def print_line(self, text: str) -> None:
        """A line above the bar (or a plain print while no bar is shown)."""
        bar = self._train_progress_bar
        if bar is not None and not bar.disable:
            bar.write(text)
        else:
            print(text, flush=True)


class CollapseGuard(Callback):
    """Stop GRPO before it collapses, keeping the last checkpoint saved while every limit held.

    Each limit reads the mean over the last ``window`` iterations (one iteration's batch may be a
    single context, whose rollouts can all be unreadable while the model is fine). Limits (``None``
    disables one): ``max_invalid_ratio`` on the share of rollouts the evaluators could not score;
    ``max_video_drop`` on how far ``reward/video/mean`` may fall below its mean over the first
    ``baseline_iterations`` iterations; ``max_kl`` on the KL to the reference policy. A limit crossed
    for ``patience`` consecutive iterations logs a warning and, with ``stop``, ends fit. While
    healthy, ``last_good.ckpt`` is written every ``save_every_n`` iterations (0: never) next to the
    ModelCheckpoint's files.
    """

    def __init__(
        self,
        max_invalid_ratio: float | None = 0.9,
        max_video_drop: float | None = 0.25,
        max_kl: float | None = None,
        window: int = 5,
        baseline_iterations: int = 5,
        patience: int = 2,
        stop: bool = True,
        save_every_n: int = 0,
    ) -> None:
        if window < 1 or baseline_iterations < 1 or patience < 1 or save_every_n < 0:
            raise ValueError(
                "CollapseGuard needs window, baseline_iterations, patience >= 1 and save_every_n >= 0, "
                f"got {window}, {baseline_iterations}, {patience}, {save_every_n}"
            )
        # the limits (None: off), how they are read over the iterations, and what a crossing does
        self.max_invalid_ratio, self.max_video_drop, self.max_kl = max_invalid_ratio, max_video_drop, max_kl
        self.window, self.baseline_iterations, self.patience = window, baseline_iterations, patience
        self.stop, self.save_every_n = stop, save_every_n
        self._history: dict[str, list[float]] = {"invalid_ratio": [], "kl_ref": [], "reward/video/mean": []}
        self._strikes = 0
        self.tripped: str | None = None
        self.last_good_path: str | None = None

    def _recent(self, key: str) -> float | None:
        values = self._history[key][-self.window :]
        return sum(values) / len(values) if values else None

    def violations(self, metrics: dict[str, float]) -> list[str]:
        """Which limits the recent iterations cross, as readable reasons.

        ``metrics`` is the newest iteration's logged scalars; non-finite values are skipped.
        """
        for key, history in self._history.items():
            value = metrics.get(key)
            if value is not None and math.isfinite(value):
                history.append(value)
        out = []
        invalid, kl, video = (self._recent(k) for k in ("invalid_ratio", "kl_ref", "reward/video/mean"))
        if self.max_invalid_ratio is not None and invalid is not None and invalid > self.max_invalid_ratio:
            out.append(f"invalid_ratio {invalid:.3f} > {self.max_invalid_ratio} (mean of {self.window})")
        if self.max_kl is not None and kl is not None and kl > self.max_kl:
            out.append(f"kl_ref {kl:.4g} > {self.max_kl} (mean of {self.window})")
        videos = self._history["reward/video/mean"]
        if self.max_video_drop is not None and len(videos) > self.baseline_iterations:
            base = sum(videos[: self.baseline_iterations]) / self.baseline_iterations
            if base - video > self.max_video_drop:
                out.append(f"reward/video/mean {video:.3f} fell {base - video:.3f} below {base:.3f}")
        return out

    def on_train_batch_end(
        self, trainer: Trainer, pl_module: LightningModule, outputs, batch, batch_idx
    ) -> None:
        metrics = {
            k: float(v) for k, v in trainer.callback_metrics.items() if torch.as_tensor(v).numel() == 1
        }
        reasons = self.violations(metrics)
        if reasons:
            self._strikes += 1
            rank_zero_warn(f"CollapseGuard at iteration {trainer.global_step}: " + "; ".join(reasons))
            if self._strikes >= self.patience and self.stop:
                self.tripped = "; ".join(reasons)
                kept = f" the last good checkpoint is {self.last_good_path}" if self.last_good_path else ""
                rank_zero_warn(f"CollapseGuard stops training.{kept}")
                trainer.should_stop = True
            return
        self._strikes = 0
        if self.save_every_n and trainer.global_step % self.save_every_n == 0:
            self.last_good_path = os.path.join(_checkpoint_dir(trainer), "last_good.ckpt")
            trainer.save_checkpoint(self.last_good_path)

    def state_dict(self) -> dict:
        return {
            "history": {k: list(v) for k, v in self._history.items()},
            "strikes": self._strikes,
            "last_good_path": self.last_good_path,
        }

    def load_state_dict(self, state_dict: dict) -> None:
        self._history = {k: list(v) for k, v in state_dict["history"].items()}
        self._strikes = int(state_dict["strikes"])
        self.last_good_path = state_dict["last_good_path"]


def _checkpoint_dir(trainer: Trainer) -> str:
    cb = trainer.checkpoint_callback
    if isinstance(cb, ModelCheckpoint) and cb.dirpath:
        return cb.dirpath
    root = trainer.log_dir or trainer.default_root_dir
    return os.path.join(root, "checkpoints")


COLUMNS = (("T", "T (m) lower"), ("R", "R (rad) lower"), ("V", "V higher"), ("DTRI", "DTRI (%) higher"))


def format_table(results: dict[str, dict[str, dict[str, float]]]) -> str:
    """The table as text (``rich``): a row per regime and model (``results[model][regime][metric]``), each
    cell the mean and, where the metrics carry ``<metric>_se``, its standard error over the sequences."""
    rows = []
    regimes = list(next(iter(results.values())))
    for regime in regimes:
        for label, per_regime in results.items():
            m = per_regime.get(regime)
            if m is None:
                continue
            cells = [regime, label]
            for key, _ in COLUMNS:
                scale = 100.0 if key == "DTRI" else 1.0
                se = m.get(f"{key}_se", float("nan"))
                band = f" ± {se * scale:.4f}" if se == se else ""
                cells.append(f"{m[key] * scale:.4f}{band}" if m[key] == m[key] else "–")
            rows.append(cells)
    table = render(["regime", "model", *(label for _, label in COLUMNS)], rows)
    if any("–" in cell for row in rows for cell in row[2:]):
        table += "\n– : no rollout of any sequence was readable by the 3D evaluator, so there is no mean"
    return table


def heldout_batch(trainer: Trainer | None, regime: str, num_sequences: int) -> dict:
    """The first ``num_sequences`` held-out sequences of ``regime`` (its ``"eval"`` split) as one batch, from
    the fit's datamodule (``trainer.datamodule.dataset(regime, split)``, as
    ``rlwg.data.synthetic.SyntheticDataModule`` provides)."""
    from torch.utils.data import default_collate

    datamodule = trainer.datamodule if trainer is not None else None
    if datamodule is None or not hasattr(datamodule, "dataset"):
        raise ValueError(
            "heldout_metrics needs the fit's datamodule to provide dataset(regime, split) "
            "(as rlwg.data.synthetic.SyntheticDataModule does)"
        )
    dataset = datamodule.dataset(regime, "eval")
    return default_collate([dataset[i] for i in range(min(num_sequences, len(dataset)))])


def heldout_summary(scores: dict[str, torch.Tensor], group_size: int) -> dict[str, float]:
    """The held-out table's cells from per-rollout ``scores`` (``"T", "R", "V", "DTRI" -> (B * G,)``,
    ``group_size`` rollouts per sequence, NaN where unreadable): each metric's mean over the sequences of
    their rollouts' means, and its standard error ``"<metric>_se"`` (the std of the per-sequence means over
    ``sqrt(n)``); NaN where no sequence has a readable rollout (the standard error: fewer than two)."""
    result = {}
    for key, _ in COLUMNS:
        value = scores.get(key)
        if value is None:
            result[key], result[f"{key}_se"] = float("nan"), float("nan")
            continue
        per_seq = value.float().view(-1, group_size).nanmean(dim=1)  # (B,) each sequence's mean
        per_seq = per_seq[torch.isfinite(per_seq)]
        result[key] = per_seq.mean().item() if per_seq.numel() else float("nan")
        n = per_seq.numel()
        result[f"{key}_se"] = (per_seq.std(correction=1) / math.sqrt(n)).item() if n > 1 else float("nan")
    return result


class BeforeAfterTable(Callback):
    """Evaluate T, R, V, DTRI on held-out sets before and after fit and print the comparison.

    The module provides ``heldout_metrics(regime, num_sequences, world_model=None) -> {"T", "R", "V",
    "DTRI"}`` (means over the set and their standard errors ``"<metric>_se"``, fixed sampler seed, so every
    row sees the same contexts and noise). The closing table has the model before training (SFT), this
    run's policy, and ``shipped`` (default ``"grpo_default"``, the shipped GPU-trained GRPO policy, when
    the package has it; ``None``: no such row), each with the standard error of its means.
    """

    def __init__(
        self,
        regimes: Sequence[str] = ("seen", "counterfactual"),
        num_sequences: int = 4,
        shipped: str | None = "grpo_default",
    ) -> None:
        if num_sequences < 1:
            raise ValueError(f"num_sequences must be >= 1, got {num_sequences}")
        self.regimes = list(regimes)
        self.num_sequences = num_sequences
        self.shipped = shipped
        self.before: dict[str, dict[str, float]] = {}
        self.after: dict[str, dict[str, float]] = {}
        self.shipped_metrics: dict[str, dict[str, float]] = {}

    def _measure(self, pl_module: LightningModule, world_model=None) -> dict[str, dict[str, float]]:
        """Each regime's metrics, a line printed as each one is done (a regime takes tens of seconds on
        the CPU)."""
        out = {}
        for regime in self.regimes:
            started = time.perf_counter()
            if world_model is None:
                m = pl_module.heldout_metrics(regime, self.num_sequences)
            else:
                m = pl_module.heldout_metrics(regime, self.num_sequences, world_model=world_model)
            out[regime] = m
            _print(
                f"[rlwg]   {regime}: T {m['T']:.4f} m, R {m['R']:.4f} rad, V {m['V']:.4f}, "
                f"DTRI {100 * m['DTRI']:.2f} % ({time.perf_counter() - started:.0f} s)"
            )
        return out

    def _what(self) -> str:
        return f"{self.num_sequences} sequences of {', '.join(self.regimes)}"

    def on_fit_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if not self.before:
            _print(f"[rlwg] held-out T, R, V, DTRI before training ({self._what()}) ...")
            self.before = self._measure(pl_module)

    def _shipped_model(self):
        """The shipped policy, or ``None`` with the reason printed (not shipped in this version)."""
        if self.shipped is None:
            return None
        from rlwg.models import load_pretrained

        try:
            return load_pretrained(self.shipped)
        except FileNotFoundError:
            _print(
                f"[rlwg] no shipped GPU-trained policy {self.shipped!r} in this version of rlwg: the table "
                "has SFT and this run only (a GPU run of the shipped config `grounding` trains one)"
            )
            return None

    def on_fit_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        _print(f"[rlwg] held-out T, R, V, DTRI after training ({self._what()}) ...")
        self.after = self._measure(pl_module)
        results = {"SFT (before)": self.before, "this run": self.after}
        shipped = self._shipped_model()
        if shipped is not None:
            _print(
                f"[rlwg] the shipped GPU-trained policy {self.shipped!r} on the same sequences and noise ..."
            )
            self.shipped_metrics = self._measure(pl_module, world_model=shipped)
            results[f"{self.shipped} (shipped, GPU)"] = self.shipped_metrics
        lines = [
            "",
            f"GRPO held-out table, {self.num_sequences} sequences per regime, the same contexts and rollout "
            "noise in every row; ± is the standard error over the sequences (a difference smaller than "
            "about twice it is noise):",
            format_table(results),
            *describe_outputs(trainer),
        ]
        _print("\n".join(lines))

    def state_dict(self) -> dict:
        return {"before": self.before}

    def load_state_dict(self, state_dict: dict) -> None:
        self.before = state_dict["before"]


@rank_zero_only
def _print(text: str) -> None:
    print(text, flush=True)


class RolloutStrip(Callback):
    """Every ``every_n`` iterations and at the last one, a figure of the first group's rollouts.

    Left: each rollout's frames side by side (one row per rollout, labelled with its rewards, their
    sum R and its advantage A). Right: the commanded camera path and the 3D evaluator's reading of
    each rollout, seen from above (x right, z forward, metres). The caption says how A comes from the
    rewards (eq. 10: each reward z-scored in the group, the weighted sum z-scored again), which is why
    the order of A can differ from the order of R. Logged to TensorBoard when a TensorBoardLogger is
    configured, and written as ``rollouts/iter_<iteration>.png`` under the trainer's log dir.
    """

    def __init__(self, every_n: int = 10, max_frames: int = 7) -> None:
        if every_n < 1 or max_frames < 2:
            raise ValueError(
                f"RolloutStrip needs every_n >= 1 and max_frames >= 2, got {every_n}, {max_frames}"
            )
        self.every_n, self.max_frames = every_n, max_frames

    def on_train_batch_end(
        self, trainer: Trainer, pl_module: LightningModule, outputs, batch, batch_idx
    ) -> None:
        step = trainer.global_step
        last = getattr(pl_module, "last_rollout", None)
        final = trainer.max_steps is not None and step == trainer.max_steps
        if last is None or not (step % self.every_n == 0 or final) or not trainer.is_global_zero:
            return
        figure = rollout_figure(last, self.max_frames)
        for logger in trainer.loggers:
            if isinstance(logger, TensorBoardLogger):
                logger.experiment.add_figure("rollouts", figure, global_step=step, close=False)
        folder = os.path.join(trainer.log_dir or trainer.default_root_dir, "rollouts")
        os.makedirs(folder, exist_ok=True)
        figure.savefig(os.path.join(folder, f"iter_{step:06d}.png"), dpi=80)
        import matplotlib.pyplot as plt

        plt.close(figure)


def rollout_figure(last: dict, max_frames: int = 7):
    """The figure of :class:`RolloutStrip` from a module's ``last_rollout`` record."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rlwg.geometry import actions_to_poses

    video = last["video"]  # (G, T, 3, H, W)
    G, T = video.shape[:2]
    frames = torch.linspace(0, T - 1, min(T, max_frames)).round().long()
    strip = video[:, frames].permute(0, 3, 1, 4, 2)  # (G, H, F, W, 3)
    strip = strip.reshape(G * video.shape[3], len(frames) * video.shape[4], 3).clamp(0, 1).numpy()
    fig, (ax_img, ax_path) = plt.subplots(
        1, 2, figsize=(12, 1.2 * G + 1), gridspec_kw={"width_ratios": [3, 1]}
    )
    ax_img.imshow(strip)
    ax_img.set_xticks(
        [(i + 0.5) * video.shape[4] for i in range(len(frames))], [f"t={int(f)}" for f in frames]
    )
    rewards = last["rewards"]
    summed = sum(rewards.values())  # (G,)
    labels = []
    for g in range(G):
        terms = "  ".join(f"{name} {float(r[g]):.3f}" for name, r in rewards.items())
        labels.append(f"{terms}\nR={float(summed[g]):.3f}  A={float(last['advantages'][g]):+.2f}")
    ax_img.set_yticks([(g + 0.5) * video.shape[3] for g in range(G)], labels, fontsize=7)
    ax_img.set_title(
        "A (eq. 10): each reward z-scored over the group's readable rollouts, the weighted sum of the "
        "z-scores z-scored again;\nR is the plain sum of the rewards, so A ranks by relative standing "
        "in each reward, not by R (NaN: unreadable)",
        fontsize=7,
    )
    _, t_cmd = actions_to_poses(last["actions"][0])  # (T-1, 3)
    ax_path.plot([0, *t_cmd[:, 0].tolist()], [0, *t_cmd[:, 2].tolist()], "k-", lw=2, label="commanded")
    if last.get("evaluated_t") is not None:
        for g, t_est in enumerate(last["evaluated_t"]):  # (T, 3)
            ax_path.plot(t_est[:, 0].tolist(), t_est[:, 2].tolist(), "-", lw=1, label=f"rollout {g}")
    ax_path.set_xlabel("x (m)")
    ax_path.set_ylabel("z (m)")
    ax_path.set_aspect("equal", adjustable="datalim")
    ax_path.legend(fontsize=6)
    fig.tight_layout()
    return fig
