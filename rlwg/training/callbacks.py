"""Callbacks of GRPO post-training: the collapse guard and the before/after table.

``CollapseGuard`` watches the paper's failure modes (appendix "Failure Modes"): visual noise grows
until the 3D evaluator stops reading the rollouts (``invalid_ratio`` rises), the video reward
drops, or the policy drifts far from the reference (KL). ``BeforeAfterTable`` evaluates the world
model on small held-out ``seen`` and ``counterfactual`` sets at the start and at the end of fit and
prints T, R, V and DTRI side by side, then where the checkpoints and logs went.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

import torch
from lightning.pytorch import Callback, LightningModule, Trainer
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger
from lightning.pytorch.utilities import rank_zero_only, rank_zero_warn

__all__ = ["BeforeAfterTable", "CollapseGuard", "RolloutStrip", "format_table", "rollout_figure"]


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
        self.max_invalid_ratio = max_invalid_ratio
        self.max_video_drop = max_video_drop
        self.max_kl = max_kl
        self.window = window
        self.baseline_iterations = baseline_iterations
        self.patience = patience
        self.stop = stop
        self.save_every_n = save_every_n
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


def format_table(before: dict[str, dict[str, float]], after: dict[str, dict[str, float]]) -> str:
    """A plain-text table: one row per regime, ``before -> after`` for T, R, V and DTRI."""
    columns = [("T", "T (m) lower"), ("R", "R (rad) lower"), ("V", "V higher"), ("DTRI", "DTRI (%) higher")]
    head = f"{'regime':<16}" + "".join(f"{label:>26}" for _, label in columns)
    lines = [head, "-" * len(head)]
    for regime in before:
        cells = []
        for key, _ in columns:
            scale = 100.0 if key == "DTRI" else 1.0
            b, a = before[regime][key] * scale, after[regime][key] * scale
            cells.append(f"{b:>11.4f} -> {a:<11.4f}")
        lines.append(f"{regime:<16}" + "".join(f"{c:>26}" for c in cells))
    return "\n".join(lines)


class BeforeAfterTable(Callback):
    """Evaluate T, R, V, DTRI on held-out sets before and after fit and print the comparison.

    The module provides ``heldout_metrics(regime, num_sequences) -> {"T", "R", "V", "DTRI"}`` (means
    over the set, fixed sampler seed, so "before" and "after" see the same contexts and noise).
    """

    def __init__(self, regimes: Sequence[str] = ("seen", "counterfactual"), num_sequences: int = 4) -> None:
        if num_sequences < 1:
            raise ValueError(f"num_sequences must be >= 1, got {num_sequences}")
        self.regimes = list(regimes)
        self.num_sequences = num_sequences
        self.before: dict[str, dict[str, float]] = {}
        self.after: dict[str, dict[str, float]] = {}

    def _measure(self, pl_module: LightningModule) -> dict[str, dict[str, float]]:
        return {r: pl_module.heldout_metrics(r, self.num_sequences) for r in self.regimes}

    def on_fit_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if not self.before:
            self.before = self._measure(pl_module)

    def on_fit_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self.after = self._measure(pl_module)
        lines = [
            "",
            f"GRPO before -> after, {self.num_sequences} held-out sequences per regime:",
            format_table(self.before, self.after),
        ]
        cb = trainer.checkpoint_callback
        if isinstance(cb, ModelCheckpoint):
            lines.append(
                f"checkpoints: {cb.dirpath} "
                f"(last: {cb.last_model_path or '-'}, best: {cb.best_model_path or '-'})"
            )
        for logger in trainer.loggers:
            kind = {CSVLogger: "CSV", TensorBoardLogger: "TensorBoard"}.get(
                type(logger), type(logger).__name__
            )
            lines.append(f"{kind} logs: {logger.log_dir}")
        _print("\n".join(lines))

    def state_dict(self) -> dict:
        return {"before": self.before}

    def load_state_dict(self, state_dict: dict) -> None:
        self.before = state_dict["before"]


@rank_zero_only
def _print(text: str) -> None:
    print(text, flush=True)


class RolloutStrip(Callback):
    """Every ``every_n`` iterations, a figure of the first group's rollouts and their evaluated path.

    Left: each rollout's frames side by side (one row per rollout, its summed reward and advantage
    in the label). Right: the commanded camera path and the 3D evaluator's reading of each rollout,
    seen from above (x right, z forward, metres). Logged to TensorBoard when a TensorBoardLogger
    is configured, and written as ``rollouts/iter_<iteration>.png`` under the trainer's log dir.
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
        if last is None or step % self.every_n != 0 or not trainer.is_global_zero:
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
    summed = sum(last["rewards"].values())  # (G,)
    ax_img.set_yticks(
        [(g + 0.5) * video.shape[3] for g in range(G)],
        [f"R={float(summed[g]):.3f}  A={float(last['advantages'][g]):+.2f}" for g in range(G)],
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
