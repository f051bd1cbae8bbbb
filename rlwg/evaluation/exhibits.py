"""The few sequences kept whole for the figures: videos and trajectories of every method beside the truth.

The tables need only scalars; filmstrips, clips and trajectory plots need the rollouts themselves. For the
first ``num_exhibits`` sequences of each regime the runner saves one small ``.npz`` per method (uint8
videos, evaluated positions) and one for the truth (commanded positions, true render when known), so a
resumed run finds them on disk and the figures are drawn from files alone.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from rlwg.files import atomic_file

TRUTH = "truth"


def to_uint8(video: torch.Tensor) -> np.ndarray:
    """``(..., 3, H, W)`` in [0, 1] -> ``(..., H, W, 3)`` uint8, the layout image writers take."""
    x = video.detach().float().clamp(0, 1).mul(255).round().to(torch.uint8).cpu().numpy()
    return np.moveaxis(x, -3, -1)


def _file(folder: Path, regime: str, index: int, method: str) -> Path:
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in method)
    return folder / f"{regime}_{index:05d}__{safe}.npz"


def save_truth(
    folder: Path,
    regime: str,
    index: int,
    t_cmd: torch.Tensor,
    context: torch.Tensor,
    video: torch.Tensor | None,
) -> None:
    """Commanded ``t_cmd (T, 3)`` (frame 0 included), ``context (3, H, W)``, true ``video (T, 3, H, W)``.

    ``video`` is ``None`` where no true render exists (a real dataset's counterfactual regime).
    """
    folder.mkdir(parents=True, exist_ok=True)
    arrays = {"t_cmd": t_cmd.detach().double().cpu().numpy(), "context": to_uint8(context)}
    if video is not None:
        arrays["video"] = to_uint8(video)
    _save_npz(_file(folder, regime, index, TRUTH), arrays)


def save_rollouts(
    folder: Path, regime: str, index: int, method: str, video: torch.Tensor, t_est: torch.Tensor
) -> None:
    """``video (K, T, 3, H, W)`` rollouts of one method, ``t_est (K, T, 3)`` the evaluator's positions."""
    arrays = {"video": to_uint8(video), "t_est": t_est.detach().double().cpu().numpy()}
    _save_npz(_file(folder, regime, index, method), arrays)


def _save_npz(path: Path, arrays: dict) -> None:
    # whole or absent: a resumed run takes an existing file as done
    with atomic_file(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)


def exists(folder: Path, regime: str, indices: list[int], method: str) -> bool:
    """Whether the truth and ``method``'s rollouts of every exhibit sequence in ``indices`` are saved."""
    return all(_file(folder, regime, i, m).exists() for i in indices for m in (TRUTH, method))


@dataclass
class Exhibit:
    regime: str
    index: int
    t_cmd: np.ndarray  # (T, 3)
    context: np.ndarray  # (H, W, 3) uint8
    truth: np.ndarray | None  # (T, H, W, 3) uint8, None without a true render
    rollouts: dict[str, np.ndarray] = field(default_factory=dict)  # method -> (K, T, H, W, 3) uint8
    t_est: dict[str, np.ndarray] = field(default_factory=dict)  # method -> (K, T, 3)


def load_exhibits(folder: Path, methods: list[str], regimes: list[str]) -> list[Exhibit]:
    """Every saved exhibit of ``regimes``, with the rollouts of those ``methods`` that were saved."""
    out = []
    for regime in regimes:
        for path in sorted(folder.glob(f"{regime}_*__{TRUTH}.npz")):
            index = int(path.name[len(regime) + 1 :].split("__")[0])
            with np.load(path) as z:
                ex = Exhibit(regime, index, z["t_cmd"], z["context"], z["video"] if "video" in z else None)
            for method in methods:
                f = _file(folder, regime, index, method)
                if f.exists():
                    with np.load(f) as z:
                        ex.rollouts[method], ex.t_est[method] = z["video"], z["t_est"]
            out.append(ex)
    return out
