"""EvaluatorModule: supervised training of TinyGeometryNet on the synthetic world's exact geometry.

Each step takes a batch of rendered sequences (frames, exact z-depth, poses relative to frame 0),
mirrors half of the clips (horizontal flip with the reflected poses, so the net is not biased to the
training regime's left turns), degrades the frames as generated video is degraded (colour jitter,
blur, JPEG, noise), and regresses log-depth, each frame's pose relative to frame 0 and the
consecutive relative poses (``rlwg.evaluators.losses``: rotation geodesic, translation L1, log-depth
whole or split into clip scale, frame scale and scale-free shape, and the temporal consistency DTRI
measures).

Data: fresh clips from the CPU render workers of the data loader
(``rlwg.data.synthetic.EvaluatorDataModule``), plus (``render_threads > 0``) clips rendered on the
training device by background threads (``rlwg.data.synthetic.DeviceClipSource``), plus a device-side
replay buffer (``rlwg.training.replay.ClipReplay``) that reuses every rendered clip a few times under fresh
augmentations. The learning rate warms up, then follows a cosine over ``schedule_seconds`` of wall
clock or over the trainer's steps (``rlwg.training.common.LRSchedule``, SFT's schedule). At the end of
fit the net is exported with ``rlwg.evaluators.tiny_geometry.save_pretrained``.

``init_weights`` continues from an earlier export (``rlwg.evaluators.tiny_geometry.load_init_weights``;
fp16 in the file, fp32 in training; the optimizer state and the schedule start afresh). The export's
json then records the weights it started from (``init_weights``) and the totals over the whole chain of
runs (``cumulative``).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

import lightning as L
import torch
import torch.nn.functional as F
from torch import Tensor

from rlwg.data.synthetic import DeviceClipSource
from rlwg.data.synthetic.clip_source import CLIP_KEYS
from rlwg.data.synthetic.regimes import SEED_BLOCK
from rlwg.evaluators.corruptions import colour_jitter, gaussian_blur, gaussian_noise, jpeg
from rlwg.evaluators.losses import depth_loss_terms, geodesic_loss, log_depth_loss, temporal_depth_loss
from rlwg.evaluators.tiny_geometry import (
    TOTAL_KEYS,
    TinyGeometryConfig,
    TinyGeometryNet,
    load_init_weights,
    save_pretrained,
)
from rlwg.geometry import consecutive_relative_poses
from rlwg.metrics.functional.geometry_accuracy import geometry_errors
from rlwg.training.common import LRSchedule, check_choice, check_number, raise_bad_options
from rlwg.training.replay import ClipReplay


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


def mirror(frames: Tensor, depth: Tensor, R: Tensor, t: Tensor, flip: Tensor) -> tuple[Tensor, ...]:
    """Horizontally flip the clips where ``flip (B,)``: the reflected world seen along ``R -> S R S``,
    ``t -> S t`` with ``S = diag(-1, 1, 1)`` (docs/conventions.md, exact when ``cx = (W - 1) / 2``)."""
    S = torch.tensor([-1.0, 1.0, 1.0], device=R.device, dtype=R.dtype)
    f5, f4 = flip.view(-1, 1, 1, 1, 1), flip.view(-1, 1, 1, 1)
    frames = torch.where(f5, frames.flip(-1), frames)  # (B, T, 3, H, W)
    depth = torch.where(f4, depth.flip(-1), depth)  # (B, T, H, W)
    R = torch.where(f4, S.view(3, 1) * R * S.view(1, 3), R)  # (B, T, 3, 3)
    t = torch.where(flip.view(-1, 1, 1), t * S, t)  # (B, T, 3)
    return frames, depth, R, t


DEPTH_LOSSES = ("l1", "split")
LR_FLOOR = 0.02  # the cosine ends at this fraction of lr
# Clips per step on the CPU: a 64 x 64 clip of 13 frames costs about 1.5 s of one core forward and
# backward, so a GPU batch of 112 would make one step take minutes and max_time could not stop the run.
CPU_BATCH_TOTAL = 8


def _check_options(args: dict) -> None:
    """Every option of EvaluatorModule checked at construction, one line per bad one."""
    count = lambda name, low=0: check_number(args[name], low=low, integer=True)  # noqa: E731
    weight = lambda name: check_number(args[name], low=0)  # noqa: E731
    problems = {
        "lr": check_number(args["lr"], low=0, low_open=True),
        "weight_decay": weight("weight_decay"),
        "warmup_steps": count("warmup_steps"),
        "schedule_seconds": check_number(args["schedule_seconds"], low=0, low_open=True, allow_none=True),
        **{name: weight(name) for name in ("w_depth", "w_rot", "w_trans", "w_rel")},
        "depth_loss": check_choice(args["depth_loss"], DEPTH_LOSSES),
        **{name: weight(name) for name in ("w_clip_scale", "w_frame_scale", "w_temporal")},
        "mirror_p": check_number(args["mirror_p"], low=0, high=1),
        **{name: count(name) for name in ("replay_size", "replay_batch", "batch_total", "render_threads")},
        "render_builders": count("render_builders"),
        "render_per_step": count("render_per_step", 1),
        "render_queue": count("render_queue", 1),
        "print_every": count("print_every"),
        "export_name": None
        if isinstance(args["export_name"], str) and args["export_name"]
        else (f"must be a non-empty file name, got {args['export_name']!r}"),
    }
    augment = args["augment"] or {}
    unknown = sorted(set(augment) - {f.name for f in fields(Augment)}) if isinstance(augment, dict) else None
    if unknown is None or unknown:
        problems["augment"] = f"takes the keys {[f.name for f in fields(Augment)]}, got {augment!r}"
    if (args["replay_batch"] or args["batch_total"]) and not args["replay_size"]:
        problems["replay_size"] = "must be > 0 when replay_batch or batch_total asks for replayed clips"
    raise_bad_options("EvaluatorModule", problems)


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
        depth_loss: str = "l1",
        w_clip_scale: float = 1.0,
        w_frame_scale: float = 1.0,
        w_temporal: float = 0.0,
        mirror_p: float = 0.5,
        augment: dict | None = None,
        replay_size: int = 0,
        replay_batch: int = 0,
        batch_total: int = 0,
        render_threads: int = 0,
        render_builders: int = 0,
        render_per_step: int = 16,
        render_queue: int = 256,
        export_dir: str | None = None,
        export_name: str = "tiny_geometry",
        print_every: int = 0,
        init_weights: str | None = None,
    ):
        """``lr``, ``warmup_steps``, ``schedule_seconds``: a linear warm-up, then a cosine to
        ``LR_FLOOR * lr`` over ``schedule_seconds`` of wall clock from the first step, else over the
        trainer's steps (:class:`rlwg.training.common.LRSchedule`).

        ``depth_loss``: ``"l1"`` (:func:`log_depth_loss`) or ``"split"`` (:func:`depth_loss_terms`:
        ``shape + grad + w_clip_scale * clip_scale + w_frame_scale * frame_scale``); ``w_temporal``
        weighs :func:`temporal_depth_loss`. ``batch_total > 0``: every step trains on exactly that many
        clips, the fresh ones topped up from the replay buffer (else ``replay_batch`` replays are
        added). ``render_threads > 0``: that many :class:`DeviceClipSource` threads render clips on
        the training device (their scenes built by ``render_builders`` forked processes, 0: in the
        threads), at most ``render_per_step`` of them joining each step's fresh clips.

        ``init_weights``: start from exported weights instead of a fresh net, either a shipped name
        (``"tiny_geometry"``: ``rlwg/weights/tiny_geometry.safetensors``) or a path to an exported
        ``.safetensors`` (:func:`load_init_weights`; with ``net`` left at ``None`` the architecture is
        the export's, else it must match it). The export then records ``init_weights`` (source, path,
        sha256, the totals it started from) and ``cumulative`` (``trained_steps``, ``train_seconds``,
        ``clips_seen``, ``runs``: the previous totals plus this run's).
        """
        super().__init__()
        _check_options(locals())
        self.save_hyperparameters()
        self._init_info: dict | None = None
        if init_weights:
            self.net, self._init_info = load_init_weights(init_weights, net)
        else:
            self.net = TinyGeometryNet(
                TinyGeometryConfig(**{k: tuple(v) if k == "widths" else v for k, v in (net or {}).items()})
            )
        self.augment = Augment(**(augment or {}))
        self.replay = ClipReplay(replay_size) if replay_size > 0 else None
        self.schedule = LRSchedule(
            "cosine", warmup_steps, schedule_seconds=schedule_seconds, min_lr_ratio=LR_FLOOR
        )
        self._clips_seen = 0
        self._fresh = {"loader": 0, "device": 0}
        self._source: DeviceClipSource | None = None
        self._history: list[dict] = []

    # ----------------------------------------------------------------- data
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
        h = self.hparams
        log_depth = log_depth.float()
        if h.depth_loss == "split":
            terms = depth_loss_terms(log_depth, depth)
            depth_term = (
                terms["shape"] + terms["grad"] + h.w_clip_scale * terms["clip_scale"]
                + h.w_frame_scale * terms["frame_scale"]
            )  # fmt: skip
        else:
            terms, depth_term = {}, log_depth_loss(log_depth, depth)
        out = {
            "depth": depth_term,
            **{f"depth_{k}": v for k, v in terms.items()},
            "sky": F.binary_cross_entropy_with_logits(valid_logit, (depth.isfinite() & (depth > 0)).float()),
            "rot": geodesic_loss(R_hat[:, 1:], R[:, 1:]).mean(),
            "trans": (t_hat[:, 1:] - t[:, 1:]).abs().mean(),
            "rot_rel": geodesic_loss(Rr_hat, Rr).mean(),
            "trans_rel": (tr_hat - tr).abs().mean(),
        }
        out["loss"] = (
            h.w_depth * (out["depth"] + 0.1 * out["sky"])
            + h.w_rot * (out["rot"] + h.w_rel * out["rot_rel"])
            + h.w_trans * (out["trans"] + h.w_rel * out["trans_rel"])
        )
        if h.w_temporal > 0:
            out["temporal"] = temporal_depth_loss(log_depth, depth, R, t, self.net.K_net)
            out["loss"] = out["loss"] + h.w_temporal * out["temporal"]
        return out

    def _source_for(self) -> DeviceClipSource:
        """Start the device renderers on the first step, i.e. after the loader's workers were forked
        (forking a process while other threads run is unsafe)."""
        dm = getattr(self._trainer, "datamodule", None) if self._trainer is not None else None
        regimes = tuple(getattr(dm, "regimes", ("seen", "unseen")))
        num_train = getattr(dm, "num", {}).get("train", SEED_BLOCK // 2)
        # the loader's clips are indices [0, num_train) of each regime; the renderers take the rest
        lo = min(num_train, SEED_BLOCK - 1)
        return DeviceClipSource(
            regimes,
            self.device,
            threads=self.hparams.render_threads,
            builders=self.hparams.render_builders,
            queue_size=self.hparams.render_queue,
            index_range=(lo, SEED_BLOCK),
            options=getattr(dm, "render_options", None),
            seed=int(torch.initial_seed()) % (1 << 30),
        )

    def _fresh_clips(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """The loader's clips plus whatever the device renderers have ready (never waits for them)."""
        fresh = {k: batch[k].to(self.device).float() for k in CLIP_KEYS}
        self._fresh["loader"] += fresh["frames"].shape[0]
        if self.hparams.render_threads > 0:
            if self._source is None:
                self._source = self._source_for()
            if self._source.error is not None and not getattr(self, "_warned", False):
                self._warned = True
                self.print(
                    f"device clip renderer failed, going on with the loader's clips: {self._source.error!r}"
                )
            extra = self._source.take(self.hparams.render_per_step)
            if extra is not None:
                if extra["frames"].shape[1:] != fresh["frames"].shape[1:]:
                    raise ValueError(
                        f"rendered clips {tuple(extra['frames'].shape[1:])} differ from the loader's "
                        f"{tuple(fresh['frames'].shape[1:])}: film them with the data module's render_options"
                    )
                fresh = {k: torch.cat([fresh[k], extra[k].float()]) for k in CLIP_KEYS}
                self._fresh["device"] += extra["frames"].shape[0]
        return fresh

    def on_train_batch_start(self, batch, batch_idx) -> None:
        self.schedule.clock.start()

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        if self._trainer is not None and self.trainer.optimizers:
            self.log("train/lr", self.trainer.optimizers[0].param_groups[0]["lr"])
        fresh = self._fresh_clips(batch)
        with torch.no_grad():
            fresh["frames"] = self._jpeg_some(fresh["frames"])
        parts = [fresh]
        if self.replay is not None:
            self.replay.add(fresh)
            n_fresh, h = fresh["frames"].shape[0], self.hparams
            n_replay = max(0, h.batch_total - n_fresh) if h.batch_total > 0 else h.replay_batch
            if n_replay > 0:
                parts.append(self.replay.sample(n_replay))
        data = {k: torch.cat([p[k] for p in parts]) for k in fresh}
        flip = torch.rand(data["frames"].shape[0], device=self.device) < self.hparams.mirror_p
        frames, depth, R, t = mirror(data["frames"], data["depth"], data["R"], data["t"], flip)
        with torch.no_grad():
            frames = self.corrupt(frames)
        out = self.losses(frames, depth, R, t)
        self.log_dict({f"train/{k}": v.detach() for k, v in out.items()}, prog_bar=True)
        self._clips_seen += frames.shape[0]
        if self.hparams.print_every and self.global_step % self.hparams.print_every == 0:
            elapsed = self.schedule.clock.elapsed
            row = {k: round(v.item(), 5) for k, v in out.items()}
            rate = self.global_step / max(elapsed, 1e-6)
            src = self._source
            queued = src.queue.qsize() if src is not None else 0
            self._history.append(
                {"step": int(self.global_step), "seconds": round(elapsed, 1), **row,
                 "fresh_loader": self._fresh["loader"], "fresh_device": self._fresh["device"]}
            )  # fmt: skip
            parts = " ".join(f"{k}={v:.4f}" for k, v in row.items())
            self.print(
                f"step {self.global_step} {elapsed:.0f}s {rate:.2f} it/s fresh "
                f"loader={self._fresh['loader']} device={self._fresh['device']} (queued {queued}) {parts}"
            )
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
        return self.schedule.configure(torch.optim.AdamW(groups, lr=self.hparams.lr, betas=(0.9, 0.99)), self)

    def setup(self, stage: str) -> None:
        if stage == "fit" and self.trainer.strategy.root_device.type == "cpu":
            self._fit_to_cpu()

    def _fit_to_cpu(self) -> None:
        """On the CPU: no device render threads (the loader's workers render on the same cores) and at
        most :data:`CPU_BATCH_TOTAL` clips a step; the options are changed where they are recorded, so
        the export's ``hparams`` say what ran, and a line says so."""
        h, changes = self.hparams, []
        if h.render_threads > 0:
            changes.append(
                f"render_threads {h.render_threads} -> 0 (the loader's workers render on these cores)"
            )
            h.render_threads = 0
        if h.batch_total > CPU_BATCH_TOTAL:
            changes.append(
                f"batch_total {h.batch_total} -> {CPU_BATCH_TOTAL} (about 1.5 s a clip on one core)"
            )
            h.batch_total = CPU_BATCH_TOTAL
        if changes:
            self.print("[rlwg] EvaluatorModule on the CPU: " + "; ".join(changes))

    def on_fit_start(self) -> None:
        # TF32 for the fp32 parts (pose head, pose algebra), except while clips are rendered on this
        # device: the switch is process-wide, and the renderer's ray algebra must stay exact fp32
        torch.set_float32_matmul_precision("highest" if self.hparams.render_threads > 0 else "high")

    def _close_source(self) -> None:
        if self._source is not None:
            self._source.close()

    def on_train_end(self) -> None:
        self._close_source()

    def teardown(self, stage: str) -> None:
        self._close_source()

    def on_fit_end(self) -> None:
        self._close_source()
        if self.hparams.export_dir and self.trainer.is_global_zero:
            src = self._source
            run = {
                "trained_steps": int(self.global_step),
                "train_seconds": self.schedule.clock.elapsed,
                "clips_seen": self._clips_seen,
            }
            info = self._init_info
            prev = info["previous"] if info else {**dict.fromkeys(TOTAL_KEYS, 0), "runs": 0}
            extra = {
                **run,
                "init_weights": info,
                "cumulative": {**{k: prev[k] + run[k] for k in TOTAL_KEYS}, "runs": prev["runs"] + 1},
                "fresh_clips": dict(self._fresh),
                "device_render_error": repr(src.error) if src is not None and src.error else None,
                "command": "python -m rlwg.fit --config configs/evaluator.yaml",
                "hparams": {k: v for k, v in self.hparams.items() if k != "net"},
                "history": self._history,
            }
            path = save_pretrained(self.net, self.hparams.export_name, Path(self.hparams.export_dir), extra)
            print(f"exported {path} ({path.stat().st_size / 1e6:.2f} MB)")
