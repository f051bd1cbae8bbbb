"""The synthetic world as a ``Dataset`` and a ``LightningDataModule``."""

import hashlib
import json
from dataclasses import asdict
from pathlib import Path

import lightning as L
import torch
from torch.utils.data import ConcatDataset, DataLoader, Dataset

from rlwg.data.loader import DataModuleLoaders
from rlwg.data.regime_source import REGIMES as EVAL_REGIMES  # the evaluation regimes, one tuple
from rlwg.data.synthetic.options import RenderOptions
from rlwg.data.synthetic.regimes import REGIMES, SEED_BLOCK, SPLITS, get_regime, sample_sequence
from rlwg.files import atomic_file, atomic_write_text, load_torch, remove_stale_temps


class SyntheticSequenceDataset(Dataset):
    """``num_sequences`` sequences of ``regime`` / ``split``, rendered on the fly (deterministic per index)
    as ``options`` says (``overrides``: fields of it to replace, e.g. ``height=32``).

    With ``cache_dir``, each rendered sample is stored as a ``.pt`` file under a folder named by a hash
    of every argument that changes the pixels, and read back on later requests.
    """

    def __init__(
        self,
        regime: str = "seen",
        split: str = "train",
        num_sequences: int = 1000,
        options: RenderOptions | None = None,
        *,
        counterfactual: str | None = None,
        cache_dir: str | Path | None = None,
        device: str = "cpu",
        context_only: bool = False,
        **overrides,
    ):
        get_regime(regime)
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; choose one of {SPLITS}")
        if not 0 < num_sequences <= SEED_BLOCK:
            raise ValueError(f"num_sequences must be in (0, {SEED_BLOCK}], got {num_sequences}")
        self.regime, self.split, self.num_sequences = regime, split, num_sequences
        self.options = RenderOptions.of(options, **overrides)
        self.counterfactual, self.context_only, self.device = counterfactual, context_only, device
        self.cache = None
        if cache_dir is not None:
            pixels = {**asdict(self.options), "counterfactual": counterfactual}
            if not self.options.scales_speed:  # in the key only when set, so existing caches keep their names
                del pixels["speed_scale"]
            if context_only:  # part of the cache key only when set, so existing caches keep their names
                pixels["context_only"] = True
            key = json.dumps({"regime": regime, "split": split, **pixels}, sort_keys=True)
            self.cache = Path(cache_dir) / f"{regime}_{split}_{hashlib.sha1(key.encode()).hexdigest()[:12]}"
            self.cache.mkdir(parents=True, exist_ok=True)
            remove_stale_temps(self.cache)
            atomic_write_text(self.cache / "options.json", key)

    def __len__(self) -> int:
        return self.num_sequences

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < self.num_sequences:
            raise IndexError(f"index {index} out of range for {self.num_sequences} sequences")
        path = self.cache / f"{index:07d}.pt" if self.cache is not None else None
        if path is not None and path.exists():
            return load_torch(
                path, remedy=f"delete it to render it again (or the cache {self.cache})", weights_only=True
            )
        sample = sample_sequence(
            self.regime,
            self.split,
            index,
            self.options,
            counterfactual=self.counterfactual,
            device=self.device,
            context_only=self.context_only,
        )
        if path is not None:
            # a temp of its own per writer (several processes may render the same index at once), renamed
            # into place, so parallel workers never read a half-written file
            with atomic_file(path, clean=False, sync=False) as tmp:
                torch.save(sample, tmp)
        return sample


class PreloadedSequences(Dataset):
    """Every item of ``dataset`` held in memory, frames as 8-bit video (what a camera gives).

    Loads (renders or reads from the cache) each item once, with ``threads`` threads, and keeps only
    ``keys``. ``frames`` are stored as ``uint8`` (``round(255 x)``, so a quarter of the float32 memory;
    values come back within ``1 / 510`` of the originals) and returned as float32 in [0, 1]; the other
    keys are kept as they are. It removes file reads from training: a 10 000-clip 64 x 64 set is
    1.6 GB of frames.
    """

    def __init__(self, dataset: Dataset, keys: tuple[str, ...] = ("frames", "actions"), threads: int = 8):
        from concurrent.futures import ThreadPoolExecutor

        if "frames" not in keys:
            raise ValueError(f"keys must include 'frames', got {keys}")
        n = len(dataset)
        with ThreadPoolExecutor(max(1, threads)) as pool:
            items = list(pool.map(dataset.__getitem__, range(n)))
        missing = [k for k in keys if k not in items[0]]
        if missing:
            raise KeyError(f"the dataset's items have no {missing}; they have {sorted(items[0])}")
        self.keys = tuple(keys)
        self.data = {k: torch.stack([item[k] for item in items]) for k in keys if k != "frames"}
        frames = torch.stack([item["frames"] for item in items])  # (N, T, 3, H, W) float
        self.data["frames"] = frames.clamp(0, 1).mul(255).round().to(torch.uint8)

    def __len__(self) -> int:
        return self.data["frames"].shape[0]

    def __getitem__(self, index: int) -> dict:
        out = {k: v[index] for k, v in self.data.items()}
        out["frames"] = out["frames"].float() / 255.0  # (T, 3, H, W)
        return out


class SyntheticDataModule(DataModuleLoaders, L.LightningDataModule):
    """Train / val loaders of ``regime`` and test loaders of every evaluation regime.

    ``height``, ``width``, ``num_frames``, ``fps``, ``hfov_deg``, ``ssaa``, ``speed_scale``: the fields of
    the :class:`RenderOptions` (``render_options``) every sequence is filmed with (``speed_scale`` applies to
    every split: a training augmentation belongs on the module that trains, the evaluation builds its own).

    ``train`` and ``val`` draw from disjoint scene seeds of ``regime``; the test loaders (``eval`` split,
    ``num_eval`` each, in the order of ``eval_regimes``) are disjoint from both. ``render_device="cuda"``
    renders on the GPU (then keep ``num_workers=0``: CUDA does not survive forked workers).
    ``preload=True`` holds the train split in memory (``PreloadedSequences``: frames as 8-bit video,
    only ``frames`` and ``actions``), for fast GPU training from a pre-rendered ``cache_dir``.
    ``context_only=True`` renders only frame 0 of every sequence (``frames (1, 3, H, W)``): what GRPO
    reads of a context (the rewards compare with the commanded actions), at a 13th of the rendering.
    """

    def __init__(
        self,
        regime: str = "seen",
        num_train: int = 2000,
        num_val: int = 64,
        num_eval: int = 200,
        height: int = RenderOptions.height,
        width: int = RenderOptions.width,
        num_frames: int = RenderOptions.num_frames,
        fps: float = RenderOptions.fps,
        hfov_deg: float = RenderOptions.hfov_deg,
        ssaa: int = RenderOptions.ssaa,
        speed_scale: tuple[float, float] = RenderOptions.speed_scale,
        batch_size: int = 8,
        num_workers: int = 0,
        cache_dir: str | None = None,
        eval_regimes: tuple[str, ...] = EVAL_REGIMES,
        render_device: str = "cpu",
        shuffle_seed: int = 0,
        preload: bool = False,
        context_only: bool = False,
    ):
        super().__init__()
        for name in (regime, *eval_regimes):
            if name not in REGIMES:
                raise ValueError(f"unknown regime {name!r}; choose one of {tuple(REGIMES)}")
        if render_device.startswith("cuda") and num_workers > 0:
            raise ValueError(
                "render_device='cuda' needs num_workers=0 (CUDA cannot be used in forked workers)"
            )
        self.render_options = RenderOptions(height, width, num_frames, fps, hfov_deg, ssaa, speed_scale)
        self.save_hyperparameters()
        self.regime, self.eval_regimes = regime, tuple(eval_regimes)
        self.batch_size, self.num_workers, self.shuffle_seed = batch_size, num_workers, shuffle_seed
        self.preload = preload
        self.num = {"train": num_train, "val": num_val, "eval": num_eval}
        # the keyword arguments of every SyntheticSequenceDataset this module builds
        self.options = dict(
            options=self.render_options, cache_dir=cache_dir, device=render_device, context_only=context_only
        )

    def dataset(self, regime: str, split: str) -> SyntheticSequenceDataset:
        return SyntheticSequenceDataset(regime, split, self.num[split], **self.options)

    def train_dataloader(self) -> DataLoader:
        dataset = self.dataset(self.regime, "train")
        return self.resumable_train_loader(PreloadedSequences(dataset) if self.preload else dataset)

    def val_dataloader(self) -> DataLoader:
        return self.loader(self.dataset(self.regime, "val"), shuffle=False)

    def test_dataloader(self) -> list[DataLoader]:
        return [self.loader(self.dataset(name, "eval"), shuffle=False) for name in self.eval_regimes]


class EvaluatorDataModule(SyntheticDataModule):
    """The ``train`` splits of several ``regimes`` at once (default: seen and unseen scene families and
    motion styles, so that the evaluator trained on it, like MapAnything, has seen the whole world it
    scores), with one validation loader per regime. Their ``eval`` splits stay untouched for the
    acceptance figures (``python -m rlwg.evaluator_report``). ``kwargs``: :class:`SyntheticDataModule`'s.
    """

    def __init__(self, regimes: tuple[str, ...] = ("seen", "unseen"), **kwargs):
        super().__init__(regime=regimes[0], **kwargs)
        self.regimes = tuple(regimes)

    def train_dataloader(self) -> DataLoader:
        data = ConcatDataset([self.dataset(r, "train") for r in self.regimes])
        return self.loader(data, shuffle=True)

    def val_dataloader(self) -> list[DataLoader]:
        return [self.loader(self.dataset(r, "val"), shuffle=False) for r in self.regimes]
