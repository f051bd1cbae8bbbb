"""EvaluatorModule: supervised training of TinyGeometryNet on the synthetic world's exact geometry.

Each step takes a batch of rendered sequences (frames, exact z-depth, poses relative to frame 0),
mirrors half of the clips (horizontal flip with the reflected poses, so the net is not biased to the
training regime's left turns), degrades the frames as generated video is degraded (colour jitter,
blur, JPEG, noise), and regresses log-depth (L1 + gradient matching), each frame's pose relative to
frame 0 and the consecutive relative poses (rotation geodesic, translation L1). A device-side replay
buffer reuses every rendered clip a few times under fresh augmentations, so that the GPU does not
wait for the CPU renderer. Training is time-bounded (``trainer.max_time``); the learning rate
follows a cosine over ``schedule_seconds`` of wall-clock time. At the end of fit the frozen net is
exported with ``rlwg.evaluators.tiny_geometry.save_pretrained``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import lightning as L
import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.data import ConcatDataset, DataLoader

from rlwg.data.synthetic import SyntheticDataModule
from rlwg.evaluators.accuracy import geometry_errors
from rlwg.evaluators.corruptions import colour_jitter, gaussian_blur, gaussian_noise, jpeg
from rlwg.evaluators.tiny_geometry import TinyGeometryConfig, TinyGeometryNet, save_pretrained
from rlwg.geometry import consecutive_relative_poses


@dataclass(frozen=True)
class Augment:
    """Strength ranges of the training corruptions (each drawn uniformly per clip)."""

    p: float = 0.8  # probability that a clip is corrupted at all
    blur_sigma: float = 1.5
    noise_sigma: float = 0.08
    brightness: float = 0.1
    contrast: float = 0.25
    saturation: float = 0.4
    gamma: float = 0.25
    jpeg_p: float = 0.3
    jpeg_quality: tuple[int, int] = (30, 90)


def geodesic_loss(R_pred: Tensor, R_true: Tensor, eps: float = 1e-7) -> Tensor:
    """Rotation angle of ``R_pred R_true^T`` in radians, smoothed at 0 so its gradient stays finite."""
    M = R_pred @ R_true.transpose(-1, -2)  # (..., 3, 3)
    w = torch.stack(
        [M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1
    )
    s = 0.5 * (w.pow(2).sum(-1) + eps).sqrt()  # (...) sin(angle)
    c = 0.5 * (M.diagonal(dim1=-2, dim2=-1).sum(-1) - 1)  # (...) cos(angle)
    return torch.atan2(s, c)


def log_depth_loss(log_pred: Tensor, depth: Tensor) -> Tensor:
    """L1 on log-depth plus L1 on its spatial gradients (sharp, consistent edges) over valid pixels."""
    ok = depth.isfinite() & (depth > 0)  # (B, T, H, W)
    log_true = torch.where(ok, depth.clamp_min(1e-6).log(), torch.zeros_like(depth))  # (B, T, H, W)
    err = torch.where(ok, log_pred - log_true, torch.zeros_like(log_pred))  # (B, T, H, W)
    l1 = err.abs().sum() / ok.sum().clamp_min(1)
    okx, oky = ok[..., 1:] & ok[..., :-1], ok[..., 1:, :] & ok[..., :-1, :]
    gx = (err[..., 1:] - err[..., :-1]).abs() * okx  # (B, T, H, W-1)
    gy = (err[..., 1:, :] - err[..., :-1, :]).abs() * oky  # (B, T, H-1, W)
    grad = (gx.sum() + gy.sum()) / (okx.sum() + oky.sum()).clamp_min(1)
    return l1 + grad


def mirror(frames: Tensor, depth: Tensor, R: Tensor, t: Tensor, flip: Tensor) -> tuple[Tensor, ...]:
    """Horizontally flip the clips where ``flip (B,)``: the reflected world seen along ``R -> S R S``,
    ``t -> S t`` with ``S = diag(-1, 1, 1)`` (CONVENTIONS.md, exact when ``cx = (W - 1) / 2``)."""
    S = torch.tensor([-1.0, 1.0, 1.0], device=R.device, dtype=R.dtype)
    f5, f4 = flip.view(-1, 1, 1, 1, 1), flip.view(-1, 1, 1, 1)
    frames = torch.where(f5, frames.flip(-1), frames)  # (B, T, 3, H, W)
    depth = torch.where(f4, depth.flip(-1), depth)  # (B, T, H, W)
    R = torch.where(f4, S.view(3, 1) * R * S.view(1, 3), R)  # (B, T, 3, 3)
    t = torch.where(flip.view(-1, 1, 1), t * S, t)  # (B, T, 3)
    return frames, depth, R, t


class EvaluatorDataModule(SyntheticDataModule):
    """The synthetic world's ``train`` splits of several ``regimes`` at once (default: seen and unseen
    scene families and motion styles, so the evaluator, like MapAnything, has seen the whole world it
    scores), with one validation loader per regime. Their ``eval`` splits stay untouched for the
    acceptance figures (``python -m rlwg.evaluators.report``).
    """

    def __init__(self, regimes: tuple[str, ...] = ("seen", "unseen"), **kwargs):
        super().__init__(regime=regimes[0], **kwargs)
        self.regimes = tuple(regimes)

    def train_dataloader(self) -> DataLoader:
        data = ConcatDataset([self.dataset(r, "train") for r in self.regimes])
        return self._loader(data, shuffle=True)

    def val_dataloader(self) -> list[DataLoader]:
        return [self._loader(self.dataset(r, "val"), shuffle=False) for r in self.regimes]


class EvaluatorModule(L.LightningModule):
    """Trains :class:`TinyGeometryNet` with exact supervision; see the module docstring."""

    def __init__(
        self,
        net: dict | None = None,
        lr: float = 1e-3,
        weight_decay: float = 0.05,
        warmup_steps: int = 300,
        schedule_seconds: float | None = None,
        w_depth: float = 1.0,
        w_rot: float = 20.0,
        w_trans: float = 2.0,
        w_rel: float = 1.0,
        mirror_p: float = 0.5,
        augment: dict | None = None,
        replay_size: int = 0,
        replay_batch: int = 0,
        export_dir: str | None = None,
        export_name: str = "tiny_geometry",
        print_every: int = 0,
    ):
        super().__init__()
        self.save_hyperparameters()
        self.net = TinyGeometryNet(
            TinyGeometryConfig(**{k: tuple(v) if k == "widths" else v for k, v in (net or {}).items()})
        )
        self.augment = Augment(**(augment or {}))
        self._replay: dict[str, Tensor] | None = None
        self._replay_fill = 0
        self._start: float | None = None
        self._clips_seen = 0

    # ----------------------------------------------------------------- data
    def _remember(self, batch: dict[str, Tensor]) -> None:
        """Write the batch into the device-side ring buffer of ``replay_size`` clips (frames in fp16)."""
        size, B = self.hparams.replay_size, batch["frames"].shape[0]
        if self._replay is None:
            dtypes = {"frames": torch.float16}
            self._replay = {
                k: v.new_empty((size, *v.shape[1:]), dtype=dtypes.get(k, v.dtype)) for k, v in batch.items()
            }
            self._replay_next = 0
        idx = (torch.arange(B, device=self.device) + self._replay_next) % size
        for k, v in batch.items():
            self._replay[k][idx] = v.to(self._replay[k].dtype)
        self._replay_next = (self._replay_next + B) % size
        self._replay_fill = min(self._replay_fill + B, size)

    def _recall(self, B: int) -> dict[str, Tensor]:
        idx = torch.randint(0, self._replay_fill, (B,), device=self.device)
        return {k: v[idx].float() for k, v in self._replay.items()}

    def _jpeg_some(self, frames: Tensor) -> Tensor:
        """JPEG a ``jpeg_p`` fraction of the fresh clips, once, on the CPU (replays reuse the result)."""
        a = self.augment
        pick = (torch.rand(frames.shape[0]) < a.jpeg_p).nonzero().flatten()
        if len(pick) == 0:
            return frames
        q = torch.randint(a.jpeg_quality[0], a.jpeg_quality[1] + 1, (len(pick),))
        pick = pick.to(frames.device)
        return frames.index_copy(0, pick, jpeg(frames[pick], q))

    def corrupt(self, frames: Tensor) -> Tensor:
        """Per-clip random colour jitter, blur and noise (strengths from :class:`Augment`)."""
        a, B, dev = self.augment, frames.shape[0], frames.device
        u = lambda: torch.rand(B, device=dev)
        on = (u() < a.p).float()  # (B,) clips left clean get zero strengths
        frames = colour_jitter(
            frames,
            brightness=on * a.brightness * (2 * u() - 1),
            contrast=1 + on * a.contrast * (2 * u() - 1),
            saturation=1 + on * a.saturation * (2 * u() - 1),
            gamma=1 + on * a.gamma * (2 * u() - 1),
        )
        blur = on * a.blur_sigma * u() * (u() < 0.5)  # (B,) half of the corrupted clips are blurred
        frames = torch.where((blur > 0.05).view(-1, 1, 1, 1, 1), gaussian_blur(frames, blur), frames)
        return gaussian_noise(frames, on * a.noise_sigma * u() * (u() < 0.5))

    # ------------------------------------------------------------- training
    def losses(self, frames: Tensor, depth: Tensor, R: Tensor, t: Tensor) -> dict[str, Tensor]:
        R_hat, t_hat, log_depth, valid_logit = self.net.forward(frames)  # (B,T,3,3), (B,T,3), 2x (B,T,H,W)
        with torch.autocast(frames.device.type, enabled=False):  # pose algebra in fp32, not bf16
            return self._losses(R_hat, t_hat, log_depth, valid_logit, depth, R, t)

    def _losses(self, R_hat, t_hat, log_depth, valid_logit, depth, R, t) -> dict[str, Tensor]:
        Rr_hat, tr_hat = consecutive_relative_poses(R_hat, t_hat)  # (B, T-1, 3, 3), (B, T-1, 3)
        Rr, tr = consecutive_relative_poses(R, t)  # (B, T-1, 3, 3), (B, T-1, 3)
        out = {
            "depth": log_depth_loss(log_depth, depth),
            "sky": F.binary_cross_entropy_with_logits(valid_logit, (depth.isfinite() & (depth > 0)).float()),
            "rot": geodesic_loss(R_hat[:, 1:], R[:, 1:]).mean(),
            "trans": (t_hat[:, 1:] - t[:, 1:]).abs().mean(),
            "rot_rel": geodesic_loss(Rr_hat, Rr).mean(),
            "trans_rel": (tr_hat - tr).abs().mean(),
        }
        h = self.hparams
        out["loss"] = (
            h.w_depth * (out["depth"] + 0.1 * out["sky"])
            + h.w_rot * (out["rot"] + h.w_rel * out["rot_rel"])
            + h.w_trans * (out["trans"] + h.w_rel * out["trans_rel"])
        )
        return out

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        self._schedule()
        fresh = {k: batch[k].float() for k in ("frames", "depth", "R", "t")}
        with torch.no_grad():
            fresh["frames"] = self._jpeg_some(fresh["frames"])
        parts = [fresh]
        if self.hparams.replay_size > 0:
            self._remember(fresh)
            parts.append(self._recall(self.hparams.replay_batch))
        data = {k: torch.cat([p[k] for p in parts]) for k in fresh}
        flip = torch.rand(data["frames"].shape[0], device=self.device) < self.hparams.mirror_p
        frames, depth, R, t = mirror(data["frames"], data["depth"], data["R"], data["t"], flip)
        with torch.no_grad():
            frames = self.corrupt(frames)
        out = self.losses(frames, depth, R, t)
        self.log_dict({f"train/{k}": v.detach() for k, v in out.items()}, prog_bar=True)
        self._clips_seen += frames.shape[0]
        if self.hparams.print_every and self.global_step % self.hparams.print_every == 0:
            elapsed = time.monotonic() - self._start
            parts = " ".join(f"{k}={v.item():.4f}" for k, v in out.items())
            rate = self.global_step / max(elapsed, 1e-6)
            self.print(f"step {self.global_step} {elapsed:.0f}s {rate:.2f} it/s {parts}")
        return out["loss"]

    def validation_step(self, batch: dict[str, Tensor], batch_idx: int, dataloader_idx: int = 0) -> None:
        errors = geometry_errors(self.net(batch["frames"].float()), batch)
        regime = batch["regime"][0] if "regime" in batch else str(dataloader_idx)
        for k, v in errors.items():
            self.log(f"val_{regime}/{k}", v.median() if k.startswith(("rot", "trans")) else v.mean(),
                     add_dataloader_idx=False, batch_size=len(v))  # fmt: skip

    # ------------------------------------------------------- optimisation
    def configure_optimizers(self):
        decay = [p for n, p in self.net.named_parameters() if p.ndim >= 2 and "pos" not in n]
        rest = [p for n, p in self.net.named_parameters() if not (p.ndim >= 2 and "pos" not in n)]
        groups = [
            {"params": decay, "weight_decay": self.hparams.weight_decay},
            {"params": rest, "weight_decay": 0},
        ]
        return torch.optim.AdamW(groups, lr=self.hparams.lr, betas=(0.9, 0.99))

    def _schedule(self) -> None:
        """Linear warm-up, then a cosine to 2% of ``lr`` over wall-clock seconds or over max_steps."""
        h, step = self.hparams, self.global_step
        if self._start is None:
            self._start = time.monotonic()
        if h.schedule_seconds:
            progress = (time.monotonic() - self._start) / h.schedule_seconds
        else:
            progress = step / max(1, self.trainer.estimated_stepping_batches)
        scale = min(1.0, (step + 1) / h.warmup_steps) * (
            0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))
        )
        for group in self.trainer.optimizers[0].param_groups:
            group["lr"] = h.lr * scale
        self.log("train/lr", h.lr * scale)

    def on_fit_start(self) -> None:
        torch.set_float32_matmul_precision("high")  # TF32 for the fp32 parts (pose and depth heads)

    def on_fit_end(self) -> None:
        if self.hparams.export_dir and self.trainer.is_global_zero:
            extra = {
                "train_seconds": time.monotonic() - (self._start or time.monotonic()),
                "clips_seen": self._clips_seen,
                "trained_steps": int(self.global_step),
                "command": "python -m rlwg.fit --config configs/evaluator.yaml",
                "hparams": {k: v for k, v in self.hparams.items() if k != "net"},
            }
            path = save_pretrained(self.net, self.hparams.export_name, Path(self.hparams.export_dir), extra)
            print(f"exported {path} ({path.stat().st_size / 1e6:.2f} MB)")
