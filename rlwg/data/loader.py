"""A DataLoader whose position inside an epoch is part of the checkpoint.

Lightning saves and restores the ``state_dict`` of every train loader that has one. This loader
draws epoch ``e``'s order from ``(seed, e)`` alone and counts the batches it has handed out, so a
run resumed from a mid-epoch checkpoint continues with exactly the batches an uninterrupted run
would have seen next.

Not torchdata's ``StatefulDataLoader``, which restores a position from a saved state: here the order
of every epoch is a function of ``(seed, epoch)`` alone, so a run continued from an exported policy
(``GRPOModule(start_iteration=k)``, no checkpoint) sets the position of the uninterrupted run's
batch ``k`` directly, without rendering the ``k`` batches before it, and no extra dependency is needed.
"""

from __future__ import annotations

from collections.abc import Iterator, Sized

import torch
from torch.utils.data import DataLoader, Dataset, Sampler

__all__ = [
    "DataModuleLoaders",
    "ResumableDataLoader",
    "SeededEpochSampler",
    "advance_fresh_loader",
    "plain_loader",
    "train_loader",
]


class SeededEpochSampler(Sampler[int]):
    """Indices of epoch ``epoch`` (a permutation from ``(seed, epoch)``, or in order), from ``start`` on."""

    def __init__(self, data_source: Sized, *, shuffle: bool = True, seed: int = 0) -> None:
        self.n, self.shuffle, self.seed = len(data_source), shuffle, seed
        self.epoch = 0
        self.start = 0

    def order(self, epoch: int) -> list[int]:
        if not self.shuffle:
            return list(range(self.n))
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
        return torch.randperm(self.n, generator=g).tolist()

    def __iter__(self) -> Iterator[int]:
        return iter(self.order(self.epoch)[self.start :])

    def __len__(self) -> int:
        return self.n - self.start


class ResumableDataLoader(DataLoader):
    """``DataLoader`` with ``state_dict`` / ``load_state_dict``: (epoch, batches handed out this epoch).

    Batches are whole (``drop_last`` is honoured) and the order of epoch ``e`` depends only on
    ``seed`` and ``e``; a new epoch starts at the next ``__iter__`` after the last batch.
    """

    def __init__(
        self,
        dataset: Dataset,
        batch_size: int = 1,
        shuffle: bool = True,
        seed: int = 0,
        num_workers: int = 0,
        drop_last: bool = False,
        collate_fn=None,
        persistent_workers: bool = False,
    ) -> None:
        self._sampler = SeededEpochSampler(dataset, shuffle=shuffle, seed=seed)
        super().__init__(
            dataset,
            batch_size=batch_size,
            sampler=self._sampler,
            num_workers=num_workers,
            drop_last=drop_last,
            collate_fn=collate_fn,
            persistent_workers=persistent_workers,
        )
        self._epoch, self._done = 0, 0

    def __iter__(self):
        if self._done >= self._batches_per_epoch():
            self._epoch, self._done = self._epoch + 1, 0
        self._sampler.epoch = self._epoch
        self._sampler.start = self._done * self.batch_size
        for batch in super().__iter__():
            self._done += 1
            yield batch

    def _batches_per_epoch(self) -> int:
        n, b = self._sampler.n, self.batch_size
        return n // b if self.drop_last else -(-n // b)

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self._epoch, "batches": self._done}

    def load_state_dict(self, state_dict: dict[str, int]) -> None:
        self._epoch, self._done = int(state_dict["epoch"]), int(state_dict["batches"])


def plain_loader(dataset, *, batch_size: int, num_workers: int, shuffle: bool = False) -> DataLoader:
    """A ``DataLoader`` whose workers (if any) live as long as it does: the validation and test loaders of
    the data modules, and the train loader under several processes."""
    return DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=shuffle,
        num_workers=num_workers,
        persistent_workers=num_workers > 0,
    )


def train_loader(dataset, *, batch_size: int, seed: int, num_workers: int, trainer=None) -> DataLoader:
    """The train loader of a datamodule: a ``ResumableDataLoader`` on one process (the epoch order comes
    from ``seed`` alone and the position inside the epoch is saved in the checkpoint, so a resumed run
    sees the batches an uninterrupted run would have seen); under several processes a plain shuffled
    ``DataLoader``, which Lightning shards with its ``DistributedSampler``."""
    if trainer is not None and trainer.world_size > 1:
        return plain_loader(dataset, batch_size=batch_size, num_workers=num_workers, shuffle=True)
    return ResumableDataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=True,
        seed=seed,
        num_workers=num_workers,
        persistent_workers=num_workers > 0,
    )


class DataModuleLoaders:
    """The loaders of a data module with ``batch_size``, ``num_workers`` and ``shuffle_seed`` attributes,
    mixed into a ``LightningDataModule`` (whose ``trainer``, once attached, says how many processes run)."""

    batch_size: int
    num_workers: int
    shuffle_seed: int

    def resumable_train_loader(self, dataset: Dataset) -> DataLoader:
        """:func:`train_loader` with this module's options."""
        return train_loader(
            dataset,
            batch_size=self.batch_size,
            seed=self.shuffle_seed,
            num_workers=self.num_workers,
            trainer=getattr(self, "trainer", None),
        )

    def loader(self, dataset: Dataset, shuffle: bool = False) -> DataLoader:
        """:func:`plain_loader` with this module's options."""
        return plain_loader(
            dataset, batch_size=self.batch_size, num_workers=self.num_workers, shuffle=shuffle
        )


def advance_fresh_loader(loader, batches: int) -> bool:
    """Skip the first ``batches`` batches (over epochs) of a ``ResumableDataLoader`` that has handed out
    none yet, as if they had been drawn; ``False`` (nothing done) for any other loader."""
    if not isinstance(loader, ResumableDataLoader) or loader.state_dict() != {"epoch": 0, "batches": 0}:
        return False
    per_epoch = len(loader)
    loader.load_state_dict({"epoch": batches // per_epoch, "batches": batches % per_epoch})
    return True
