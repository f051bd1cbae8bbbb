"""The sources of the paper's three evaluation regimes (section 4.3) for ``python -m rlwg.evaluate``.

- ``seen``: scenes and motion of the SFT distribution.
- ``counterfactual``: the seen sequences under transformed actions (``mirror`` by default; any name of
  ``rlwg.data.counterfactual.COUNTERFACTUALS``). The world model keeps the same context frame ``x_0``.
- ``unseen``: scene families and trajectories held out of SFT.

Each source is an ``rlwg.data.regime_source.RegimeSource`` of evaluation sequences (``has_truth`` says
whether the frames are the true render of the command: always in the synthetic world, where a
counterfactual sequence is re-rendered along its poses; never for the counterfactual sequences of a
real dataset).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from rlwg.data.counterfactual import COUNTERFACTUALS, counterfactual_transform
from rlwg.data.regime_source import RegimeSource

COUNTERFACTUAL_NAMES = tuple(COUNTERFACTUALS)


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
