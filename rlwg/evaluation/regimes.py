"""The three evaluation regimes of the paper (section 4.3) as indexable sources of evaluation sequences.

- ``seen``: scenes and motion of the SFT distribution.
- ``counterfactual``: the seen sequences under transformed actions (``mirror`` by default; any name of
  ``rlwg.data.counterfactual.COUNTERFACTUALS``). The world model keeps the same context frame ``x_0``.
- ``unseen``: scene families and trajectories held out of SFT.

An *evaluation sequence* is the sequence dict of ``docs/ARCHITECTURE.md`` whose ``actions`` are the
command the world model gets, ``R``/``t`` the poses of that command (frame 0 = identity), plus
``has_truth``: whether ``frames``/``depth`` are the true render of exactly that command. In the synthetic
world they always are: a counterfactual sequence is re-rendered from the same scene along the
counterfactual poses, which is what the camera would really have seen after ``x_0``. For a real
dataset only the recorded command has a true video; its counterfactual sequences keep the recorded
frames (frame 0 is still the context) with ``has_truth = False``, and get no PSNR, SSIM or oracle row.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch

from rlwg.data.counterfactual import COUNTERFACTUALS
from rlwg.geometry import actions_to_poses

REGIMES = ("seen", "counterfactual", "unseen")
COUNTERFACTUAL_NAMES = tuple(COUNTERFACTUALS)

# (sequence, R (T, 3, 3), t (T, 3)) -> (rgb (T, 3, H, W), depth (T, H, W)): the true render of new poses
Renderer = Callable[[dict[str, Any], torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]


def command_poses(actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Poses of every frame of ``actions (T-1, 6)``, frame 0 the identity: ``R (T, 3, 3)``, ``t (T, 3)``."""
    R, t = actions_to_poses(actions)  # (T-1, 3, 3), (T-1, 3)
    eye = torch.eye(3, dtype=R.dtype, device=R.device)[None]  # (1, 3, 3)
    zero = torch.zeros(1, 3, dtype=t.dtype, device=t.device)  # (1, 3)
    return torch.cat([eye, R]), torch.cat([zero, t])  # (T, 3, 3), (T, 3)


def counterfactual_transform(name: str) -> Callable[[torch.Tensor], torch.Tensor]:
    if name not in COUNTERFACTUALS:
        raise ValueError(f"unknown counterfactual {name!r}; choose one of {sorted(COUNTERFACTUALS)}")
    return COUNTERFACTUALS[name]


class RegimeSource:
    """``base[i]`` sequences of one regime, optionally under a counterfactual transform of the actions.

    ``renderer`` gives the true render of the transformed poses (synthetic world); without one the
    transformed sequences carry ``has_truth = False``.
    """

    def __init__(
        self,
        regime: str,
        base: Sequence[dict[str, Any]],
        *,
        transform: Callable[[torch.Tensor], torch.Tensor] | None = None,
        renderer: Renderer | None = None,
    ) -> None:
        if regime not in REGIMES:
            raise ValueError(f"unknown regime {regime!r}; choose from {REGIMES}")
        self.regime, self.base, self.transform, self.renderer = regime, base, transform, renderer

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, index: int) -> dict[str, Any]:
        seq = dict(self.base[index])
        missing = [k for k in ("frames", "actions", "K") if k not in seq]
        if missing:
            raise KeyError(
                f"{self.regime} sequence {index} lacks {missing}; see the sequence dict of ARCHITECTURE.md"
            )
        seq["index"] = index
        seq.setdefault("has_truth", True)
        if self.transform is None:
            if "R" not in seq or "t" not in seq:
                seq["R"], seq["t"] = command_poses(seq["actions"])
            return seq
        actions = self.transform(seq["actions"])  # (T-1, 6)
        R, t = command_poses(actions)  # (T, 3, 3), (T, 3)
        seq.update(actions=actions, R=R, t=t, regime=self.regime)
        if self.renderer is None:
            seq["has_truth"] = False
            return seq
        frames, depth = self.renderer(seq, R, t)  # (T, 3, H, W), (T, H, W)
        if frames.shape != seq["frames"].shape:
            raise ValueError(
                f"the renderer returned frames {tuple(frames.shape)}, "
                f"the sequence has {tuple(seq['frames'].shape)}"
            )
        # the counterfactual keeps the context: the re-render's frame 0 is the original x_0
        frames = torch.cat([seq["frames"][:1], frames[1:].to(seq["frames"])])
        seq.update(frames=frames, depth=depth.to(seq["frames"].dtype), has_truth=True)
        return seq


def synthetic_sources(
    regimes: Sequence[str], counterfactual: str, num_sequences: int, *, split: str = "eval", **options: Any
) -> list[RegimeSource]:
    """The synthetic world's regimes; the counterfactual one is rendered along the transformed command.

    ``split="eval"`` (the data module's test sets) holds scenes no SFT run trained on, of the training
    families; ``split="train"`` evaluates on the very start frames SFT saw, as the paper's seen regime.
    ``options`` go to ``SyntheticSequenceDataset`` (resolution, frames, ``cache_dir``, ...).
    """
    from rlwg.data.synthetic import SyntheticSequenceDataset

    counterfactual_transform(counterfactual)  # a clear error for a bad name before any rendering
    sources = []
    for regime in regimes:
        cf = counterfactual if regime == "counterfactual" else None
        dataset = SyntheticSequenceDataset(regime, split, num_sequences, counterfactual=cf, **options)
        sources.append(RegimeSource(regime, dataset))
    return sources


def build_sources(
    data: str,
    regimes: Sequence[str],
    counterfactual: str = "mirror",
    *,
    num_sequences: int = 200,
    split: str = "eval",
    unseen_data: str | None = None,
    options: dict[str, Any] | None = None,
) -> list[RegimeSource]:
    """The sources of ``regimes`` for the synthetic world (``data="synthetic"``) or a sequence folder.

    A folder is read by ``rlwg.data.sequences.SequenceFolderDataset`` (a sequence folder or a folder of
    them, cut into windows of ``num_frames``), keeping the folders of ``split`` where their meta.json
    names one (``rlwg.data.convert`` writes ``train`` / ``eval``); ``options`` go to the dataset of
    either kind.
    """
    if data == "synthetic":
        return synthetic_sources(regimes, counterfactual, num_sequences, split=split, **(options or {}))
    from rlwg.data.sequences import SequenceFolderDataset

    transform = counterfactual_transform(counterfactual)
    seen = SequenceFolderDataset(data, regime="seen", split=split, **(options or {}))
    sources = []
    for regime in regimes:
        if regime == "seen":
            sources.append(RegimeSource("seen", seen))
        elif regime == "counterfactual":
            sources.append(RegimeSource("counterfactual", seen, transform=transform))
        else:
            if unseen_data is None:
                raise ValueError("the unseen regime of a real dataset needs --unseen-data FOLDER")
            sources.append(
                RegimeSource(
                    "unseen",
                    SequenceFolderDataset(unseen_data, regime="unseen", split=split, **(options or {})),
                )
            )
    return sources
