"""The evaluation loop: every method, every regime, N sequences x K rollouts, into the results store.

Work is done in chunks of ``batch_size`` consecutive sequences; a chunk of one method is skipped when the
store already holds all its records, so an interrupted run resumes where it stopped. Each sequence draws
its rollout noise from ``sequence_seed(seed, regime, index)``, shared by all methods (common random
numbers: two checkpoints are compared on the same noise) and independent of the chunking.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from rlwg.data.regime_source import RegimeSource
from rlwg.evaluation import exhibits
from rlwg.evaluation.methods import Method, ModelMethod
from rlwg.evaluation.scoring import score_rollouts
from rlwg.evaluation.store import ResultStore
from rlwg.evaluators.protocols import GeometryEvaluator, VideoEvaluator
from rlwg.rewards.registry import RewardSet
from rlwg.seeds import sequence_seed


@dataclass(frozen=True)
class RunSettings:
    num_sequences: int = 200
    rollouts: int = 4
    batch_size: int = 4
    seed: int = 0
    num_exhibits: int = 4  # sequences per regime kept whole for filmstrips, clips and trajectory plots

    def __post_init__(self) -> None:
        for name in ("num_sequences", "rollouts", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.num_exhibits < 0:
            raise ValueError(f"num_exhibits must be >= 0, got {self.num_exhibits}")


def collate(samples: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Stack tensors along a new leading B; other values become lists."""
    out: dict[str, Any] = {}
    for key in samples[0]:
        values = [s[key] for s in samples]
        out[key] = torch.stack(values) if isinstance(values[0], torch.Tensor) else values
    out["has_truth"] = torch.tensor([bool(s["has_truth"]) for s in samples])
    return out


def _records(method: str, regime: str, indices: Sequence[int], rollouts: int, scores: dict) -> list[dict]:
    records = []
    for b, index in enumerate(indices):
        for k in range(rollouts):
            n = b * rollouts + k
            rec = {"checkpoint": method, "regime": regime, "index": int(index), "rollout": k}
            rec.update({m: float(scores[m][n]) for m in ("T", "R", "V", "DTRI", "psnr", "ssim")})
            rec["valid"] = bool(scores["valid"][n])
            records.append(rec)
    return records


def _save_ode(
    method, batch, indices, keep, seeds, regime, folder, geometry_evaluator, video_evaluator, rewards
):
    """One deterministic (eta 0) rollout of each kept sequence, saved as the exhibit ``ode_name(method)``."""
    rows = [b for b, i in enumerate(indices) if i in keep]
    sub = collate_rows(batch, rows)
    video = method(sub, 1, [seeds[b] for b in rows], eta=0.0)  # (n, T, 3, H, W)
    t_est = score_rollouts(video, sub, 1, geometry_evaluator, video_evaluator, rewards)["t_est"]  # (n, T, 3)
    for n, b in enumerate(rows):
        exhibits.save_rollouts(folder, regime, indices[b], exhibits.ode_name(method.name), video[n : n + 1],
                               t_est[n : n + 1])  # fmt: skip


def collate_rows(batch: Mapping[str, Any], rows: Sequence[int]) -> dict[str, Any]:
    """The sequences ``rows`` of a collated batch, collated the same way."""
    index = torch.tensor(list(rows), dtype=torch.long)
    return {k: v[index] if isinstance(v, torch.Tensor) else [v[r] for r in rows] for k, v in batch.items()}


def run_evaluation(
    methods: Sequence[Method],
    sources: Sequence[RegimeSource],
    store: ResultStore,
    settings: RunSettings,
    geometry_evaluator: GeometryEvaluator,
    video_evaluator: VideoEvaluator,
    rewards: RewardSet,
    *,
    exhibits_dir: Path | None = None,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> int:
    """Fill ``store`` with every missing record; returns the number of rollouts generated."""
    K, generated = settings.rollouts, 0
    total = sum(min(settings.num_sequences, len(s)) for s in sources) * len(methods)
    bar = tqdm(total=total, desc="evaluate", unit="seq", disable=not progress)
    for source in sources:
        n = min(settings.num_sequences, len(source))
        if n < settings.num_sequences:
            log(
                f"[rlwg.evaluate] regime {source.regime!r} has only {n} sequences "
                f"(asked {settings.num_sequences})"
            )
        for start in range(0, n, settings.batch_size):
            indices = list(range(start, min(start + settings.batch_size, n)))
            keep = [i for i in indices if i < settings.num_exhibits] if exhibits_dir is not None else []
            todo = [
                m
                for m in methods
                if any((m.name, source.regime, i, k) not in store for i in indices for k in range(K))
                or (keep and not exhibits.exists(exhibits_dir, source.regime, keep, m.name))
            ]
            if not todo:
                bar.update(len(indices) * len(methods))
                continue
            batch = collate([source[i] for i in indices])
            for b, i in enumerate(keep):
                exhibits.save_truth(
                    exhibits_dir,
                    source.regime,
                    i,
                    batch["t"][b],
                    batch["frames"][b, 0],
                    batch["frames"][b] if batch["has_truth"][b] else None,
                )
            seeds = [sequence_seed(settings.seed, source.regime, i) for i in indices]
            for method in todo:
                bar.set_postfix_str(f"{source.regime} / {method.name}")
                if method.needs_truth and not bool(batch["has_truth"].all()):
                    bar.update(len(indices))
                    continue
                video = method(batch, K, seeds)  # (B*K, T, 3, H, W)
                generated += video.shape[0]
                scores = score_rollouts(video, batch, K, geometry_evaluator, video_evaluator, rewards)
                for b, i in enumerate(indices):
                    if i in keep:
                        rows = slice(b * K, (b + 1) * K)
                        exhibits.save_rollouts(
                            exhibits_dir, source.regime, i, method.name, video[rows], scores["t_est"][rows]
                        )
                if keep and isinstance(method, ModelMethod) and method.eta > 0:
                    # the SDE's rollouts at eta 1 can look like noise: the figures show the ODE's beside them
                    evaluators = (geometry_evaluator, video_evaluator, rewards)
                    _save_ode(method, batch, indices, keep, seeds, source.regime, exhibits_dir, *evaluators)
                store.add(_records(method.name, source.regime, indices, K, scores))
                bar.update(len(indices))
    bar.close()
    return generated
