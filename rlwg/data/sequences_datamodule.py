"""A ``LightningDataModule`` over sequence folders (``rlwg.data.sequences``), for SFT and GRPO on real data.

Its batches are the synthetic data module's: ``frames (B, T, 3, H, W)``, ``actions (B, T-1, 6)``,
``R``, ``t``, ``K``, ``depth`` (NaN: real data has none), ``index``; so ``configs/sft.yaml`` and the
GRPO configs run on it with only ``data:`` changed (``configs/sft_sequences.yaml``,
``configs/grpo_sequences.yaml``).

Splits come from each folder's meta.json ``"split"`` (what ``python -m rlwg.convert`` writes):
``train`` for the train loader, ``eval`` for validation (its first ``num_val`` windows) and the
held-out regimes. The regimes, as the paper defines them on real data:

- ``seen``: evaluation windows of the training recordings (their scenes and motion);
- ``counterfactual``: the same windows under transformed actions (``mirror`` by default). There is
  no video of the transformed command, so these carry ``has_truth = False`` and the evaluation
  tables print no PSNR / SSIM for them;
- ``unseen``: the ``eval`` windows of ``unseen_root`` (another dataset, or a held-out part).
"""

from __future__ import annotations

from pathlib import Path

import lightning as L
from torch.utils.data import DataLoader, Dataset, Subset

from rlwg.data.counterfactual import counterfactual_transform
from rlwg.data.loader import DataModuleLoaders
from rlwg.data.regime_source import REGIMES, RegimeSource
from rlwg.data.sequences import SequenceFolderDataset

_FOLDER_SPLIT = {"train": "train", "val": "eval", "eval": "eval"}


class SequenceDataModule(DataModuleLoaders, L.LightningDataModule):
    """Train / val loaders over ``root``'s sequence folders, ``dataset(regime, split)`` for held-out tables.

    ``height`` / ``width`` resize on load (K follows); ``num_train`` / ``num_eval`` cap the windows
    used (first ones, in folder order; ``None`` = all).
    """

    def __init__(
        self,
        root: str,
        unseen_root: str | None = None,
        num_frames: int = 13,
        height: int | None = None,
        width: int | None = None,
        num_train: int | None = None,
        num_val: int = 16,
        num_eval: int | None = 200,
        counterfactual: str = "mirror",
        batch_size: int = 8,
        num_workers: int = 0,
        shuffle_seed: int = 0,
        eval_regimes: tuple[str, ...] = REGIMES,
    ):
        super().__init__()
        counterfactual_transform(counterfactual)  # a clear error for a bad name before any loading
        bad = [r for r in eval_regimes if r not in REGIMES]
        if bad:
            raise ValueError(f"unknown regimes {bad}; choose from {REGIMES}")
        if "unseen" in eval_regimes and unseen_root is None:
            eval_regimes = tuple(r for r in eval_regimes if r != "unseen")
        for name, path in (("root", root), ("unseen_root", unseen_root)):
            if path is not None and not Path(path).is_dir():
                raise ValueError(f"{name}={path!r} is not a folder (run python -m rlwg.convert first)")
        self.save_hyperparameters()
        self.root, self.unseen_root = root, unseen_root
        self.counterfactual = counterfactual
        self.eval_regimes = tuple(eval_regimes)
        self.batch_size, self.num_workers, self.shuffle_seed = batch_size, num_workers, shuffle_seed
        self.num = {"train": num_train, "val": num_val, "eval": num_eval}
        self.options = dict(num_frames=num_frames, height=height, width=width)

    def _folders(self, root: str, split: str, regime: str) -> Dataset:
        if split not in _FOLDER_SPLIT:
            raise ValueError(f"unknown split {split!r}; choose one of {tuple(_FOLDER_SPLIT)}")
        ds = SequenceFolderDataset(root, split=_FOLDER_SPLIT[split], regime=regime, **self.options)
        n = self.num[split]
        return ds if n is None or n >= len(ds) else Subset(ds, range(n))

    def dataset(self, regime: str, split: str) -> Dataset:
        """The windows of ``regime`` in ``split`` as evaluation sequences (``has_truth`` included)."""
        if regime == "seen":
            return RegimeSource("seen", self._folders(self.root, split, "seen"))
        if regime == "counterfactual":
            base = self._folders(self.root, split, "counterfactual")
            return RegimeSource(
                "counterfactual", base, transform=counterfactual_transform(self.counterfactual)
            )
        if regime == "unseen":
            if self.unseen_root is None:
                raise ValueError("the unseen regime of real data needs unseen_root (a converted folder)")
            return RegimeSource("unseen", self._folders(self.unseen_root, split, "unseen"))
        raise ValueError(f"unknown regime {regime!r}; choose from {REGIMES}")

    def train_dataloader(self) -> DataLoader:
        return self.resumable_train_loader(self._folders(self.root, "train", "seen"))

    def val_dataloader(self) -> DataLoader:
        return self.loader(self.dataset("seen", "val"))

    def test_dataloader(self) -> list[DataLoader]:
        return [self.loader(self.dataset(name, "eval")) for name in self.eval_regimes]
