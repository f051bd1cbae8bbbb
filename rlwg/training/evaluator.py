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
augmentations (``clips``: :class:`ClipSupplyOptions`). The learning rate warms up, then follows a cosine
over ``schedule.seconds`` of wall clock or over the trainer's steps (``rlwg.training.common.LRSchedule``,
SFT's schedule). At the end of fit the net is exported to ``export_path`` with
``rlwg.evaluators.tiny_geometry.save_pretrained``.

``init_weights`` continues from an earlier export (``rlwg.evaluators.tiny_geometry.load_init_weights``;
fp16 in the file, fp32 in training; the optimizer state and the schedule start afresh). The export's
json then records the weights it started from (``init_weights``) and the totals over the whole chain of
runs (``cumulative``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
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
from rlwg.options import Options, check_choice, check_number, raise_bad_options
from rlwg.training.common import GroupedOptions, LRSchedule, save_hparams
from rlwg.training.options import AdamWOptions, LRScheduleOptions
from rlwg.training.replay import ClipReplay

DEPTH_FORMS = ("l1", "split")


@dataclass(frozen=True)
class GeometryLossOptions(Options):
    """The weights of the evaluator's loss terms (:meth:`EvaluatorModule.losses`).

    ``loss = w_depth (depth + 0.1 sky) + w_rot (rot + w_rel rot_rel) + w_trans (trans + w_rel trans_rel)
    + w_temporal temporal``. ``depth_form``: ``"l1"`` (:func:`log_depth_loss`) or ``"split"``
    (:func:`depth_loss_terms`: ``shape + grad + w_clip_scale clip_scale + w_frame_scale frame_scale``);
    ``w_temporal`` weighs :func:`temporal_depth_loss` (0: not computed).
    """

    w_depth: float = 1.0
    w_rot: float = 20.0
    w_trans: float = 2.0
    w_rel: float = 1.0
    depth_form: str = "l1"
    w_clip_scale: float = 1.0
    w_frame_scale: float = 1.0
    w_temporal: float = 0.0

    def problems(self) -> dict[str, str | None]:
        weights = ("w_depth", "w_rot", "w_trans", "w_rel", "w_clip_scale", "w_frame_scale", "w_temporal")
        return {
            **super().problems(),
            **{name: check_number(getattr(self, name), low=0) for name in weights},
            "depth_form": check_choice(self.depth_form, DEPTH_FORMS),
        }


@dataclass(frozen=True)
class Augment(Options):
    """The training augmentations: the mirror (``mirror_p`` of the clips flipped with their poses) and
    the strength ranges of the corruptions (each drawn uniformly per clip)."""

    mirror_p: float = 0.5
    p: float = 0.8  # probability that a clip is corrupted at all
    blur_sigma: float = 1.5
    noise_sigma: float = 0.08
    brightness: float = 0.1
    contrast: float = 0.25
    saturation: float = 0.4
    gamma: float = 0.25
    jpeg_p: float = 0.3
    jpeg_quality: tuple[int, int] = (30, 90)

    def __post_init__(self) -> None:
        if isinstance(self.jpeg_quality, list):  # a YAML file's or a checkpoint's list
            object.__setattr__(self, "jpeg_quality", tuple(self.jpeg_quality))
        super().__post_init__()

    def problems(self) -> dict[str, str | None]:
        n = check_number
        q = self.jpeg_quality
        q_ok = (
            isinstance(q, tuple)
            and len(q) == 2
            and all(n(v, low=1, high=100, integer=True) is None for v in q)
        )
        return {
            **super().problems(),
            **{k: n(getattr(self, k), low=0, high=1) for k in ("mirror_p", "p", "jpeg_p")},
            **{k: n(getattr(self, k), low=0) for k in ("blur_sigma", "noise_sigma")},
            **{
                k: n(getattr(self, k), low=0, high=1)
                for k in ("brightness", "contrast", "saturation", "gamma")
            },
            "jpeg_quality": None
            if q_ok and q[0] <= q[1]
            else f"must be two integers 1 <= low <= high <= 100, got {q!r}",
        }


@dataclass(frozen=True)
class ClipSupplyOptions(Options):
    """Where each step's clips come from, beside the data loader's fresh ones.

    Args:
        replay_size: clips the device-side replay buffer holds (0: no replay).
        replay_batch: replayed clips added to each step (with ``batch_total`` 0).
        batch_total: ``> 0``: every step trains on exactly that many clips, the fresh ones topped up from
            the replay buffer.
        render_threads: ``> 0``: that many :class:`DeviceClipSource` threads render clips on the training
            device (0 on the CPU, where the loader's workers render on the same cores).
        render_builders: forked processes that build the threads' scenes (0: in the threads).
        render_per_step: at most that many device-rendered clips join each step's fresh clips.
        render_queue: rendered clips waiting at most.
    """

    replay_size: int = 0
    replay_batch: int = 0
    batch_total: int = 0
    render_threads: int = 0
    render_builders: int = 0
    render_per_step: int = 16
    render_queue: int = 256

    def problems(self) -> dict[str, str | None]:
        count = lambda name, low=0: check_number(getattr(self, name), low=low, integer=True)  # noqa: E731
        problems = {
            **super().problems(),
            **{k: count(k) for k in ("replay_size", "replay_batch", "batch_total")},
            **{k: count(k) for k in ("render_threads", "render_builders")},
            "render_per_step": count("render_per_step", 1),
            "render_queue": count("render_queue", 1),
        }
        if not any(problems.values()) and (self.replay_batch or self.batch_total) and not self.replay_size:
            problems["replay_size"] = "must be > 0 when replay_batch or batch_total asks for replayed clips"
        return problems


# the evaluator's own AdamW and schedule: a higher lr, less decay, a cosine after a warm-up
ADAMW = AdamWOptions(lr=1e-3, weight_decay=0.05)
SCHEDULE = LRScheduleOptions(kind="cosine", warmup_steps=300)


@dataclass(frozen=True)
class EvaluatorOptions:
    """The option groups of ``EvaluatorModule``, as ``EvaluatorModule.options`` holds them."""

    optimizer: AdamWOptions
    schedule: LRScheduleOptions
    loss: GeometryLossOptions
    augment: Augment
    clips: ClipSupplyOptions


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


# Clips per step on the CPU: a 64 x 64 clip of 13 frames costs about 1.5 s of one core forward and
# backward, so a GPU batch of 112 would make one step take minutes and max_time could not stop the run.
CPU_BATCH_TOTAL = 8


class EvaluatorModule(GroupedOptions, L.LightningModule):
    """Trains :class:`TinyGeometryNet` with exact supervision; see the module docstring.

    Args:
        net: ``TinyGeometryConfig`` fields of a fresh net (``None``: the defaults, or with ``init_weights``
            the export's architecture).
        optimizer: AdamW (``AdamWOptions``; decay on matrices other than positional embeddings).
        schedule: the learning rate: a linear warm-up, then a cosine to ``min_lr_ratio * lr`` over
            ``seconds`` of wall clock from the first step, else over the trainer's steps
            (``LRScheduleOptions``).
        loss: the loss terms' weights (:class:`GeometryLossOptions`).
        augment: the mirror and the corruptions (:class:`Augment`).
        clips: the replay buffer and the device renderers (:class:`ClipSupplyOptions`).
        export_path: at the end of fit, write the net as ``PATH.safetensors`` + ``PATH.json``
            (``rlwg.evaluators.tiny_geometry.save_pretrained``; ``None``: no export).
        print_every: a line of the losses every that many steps, kept in the export's ``history``
            (0: none).
        init_weights: start from exported weights instead of a fresh net, either a shipped name
            (``"tiny_geometry"``: ``rlwg/weights/tiny_geometry.safetensors``) or a path to an exported
            ``.safetensors`` (:func:`load_init_weights`; with ``net`` left at ``None`` the architecture is
            the export's, else it must match it). The export then records ``init_weights`` (source, path,
            sha256, the totals it started from) and ``cumulative`` (``trained_steps``, ``train_seconds``,
            ``clips_seen``, ``runs``: the previous totals plus this run's).

    Each group is its dataclass or a dict of its fields (``--model.init_args.loss.w_rot 10``).
    """

    # the flat names of the options before they were grouped (a checkpoint's hparams, an old command line)
    RENAMED_OPTIONS = {
        "lr": "optimizer.lr",
        "weight_decay": "optimizer.weight_decay",
        "warmup_steps": "schedule.warmup_steps",
        "schedule_seconds": "schedule.seconds",
        **{k: f"loss.{k}" for k in ("w_depth", "w_rot", "w_trans", "w_rel", "w_clip_scale", "w_frame_scale")},
        "w_temporal": "loss.w_temporal",
        "depth_loss": "loss.depth_form",
        "mirror_p": "augment.mirror_p",
        **{k: f"clips.{k}" for k in ("replay_size", "replay_batch", "batch_total", "render_threads")},
        **{k: f"clips.{k}" for k in ("render_builders", "render_per_step", "render_queue")},
        "export_dir": "export_path (DIR/NAME, without the suffix)",
        "export_name": "export_path (DIR/NAME, without the suffix)",
    }

    def __init__(
        self,
        net: dict | None = None,
        optimizer: AdamWOptions = ADAMW,
        schedule: LRScheduleOptions = SCHEDULE,
        loss: GeometryLossOptions = GeometryLossOptions(),
        augment: Augment = Augment(),
        clips: ClipSupplyOptions = ClipSupplyOptions(),
        export_path: str | None = None,
        print_every: int = 0,
        init_weights: str | None = None,
    ):
        super().__init__()
        owner = type(self).__name__
        self.options = EvaluatorOptions(
            optimizer=AdamWOptions.coerce(optimizer, owner, "optimizer", ADAMW),
            schedule=LRScheduleOptions.coerce(schedule, owner, "schedule", SCHEDULE),
            loss=GeometryLossOptions.coerce(loss, owner, "loss"),
            augment=Augment.coerce(augment, owner, "augment"),
            clips=ClipSupplyOptions.coerce(clips, owner, "clips"),
        )
        raise_bad_options(owner, {"print_every": check_number(print_every, low=0, integer=True)})
        save_hparams(self, [], self.options)
        self._init_info: dict | None = None
        if init_weights:
            self.net, self._init_info = load_init_weights(init_weights, net)
        else:
            self.net = TinyGeometryNet(
                TinyGeometryConfig(**{k: tuple(v) if k == "widths" else v for k, v in (net or {}).items()})
            )
        self.augment = self.options.augment
        clips = self.options.clips
        self.replay = ClipReplay(clips.replay_size) if clips.replay_size > 0 else None
        self.schedule = LRSchedule(self.options.schedule)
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
        h = self.options.loss
        log_depth = log_depth.float()
        if h.depth_form == "split":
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
        clips = self.options.clips
        return DeviceClipSource(
            regimes,
            self.device,
            threads=clips.render_threads,
            builders=clips.render_builders,
            queue_size=clips.render_queue,
            index_range=(lo, SEED_BLOCK),
            options=getattr(dm, "render_options", None),
            seed=int(torch.initial_seed()) % (1 << 30),
        )

    def _fresh_clips(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """The loader's clips plus whatever the device renderers have ready (never waits for them)."""
        fresh = {k: batch[k].to(self.device).float() for k in CLIP_KEYS}
        self._fresh["loader"] += fresh["frames"].shape[0]
        clips = self.options.clips
        if clips.render_threads > 0:
            if self._source is None:
                self._source = self._source_for()
            if self._source.error is not None and not getattr(self, "_warned", False):
                self._warned = True
                self.print(
                    f"device clip renderer failed, going on with the loader's clips: {self._source.error!r}"
                )
            extra = self._source.take(clips.render_per_step)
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
            n_fresh, c = fresh["frames"].shape[0], self.options.clips
            n_replay = max(0, c.batch_total - n_fresh) if c.batch_total > 0 else c.replay_batch
            if n_replay > 0:
                parts.append(self.replay.sample(n_replay))
        data = {k: torch.cat([p[k] for p in parts]) for k in fresh}
        flip = torch.rand(data["frames"].shape[0], device=self.device) < self.augment.mirror_p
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
        o = self.options.optimizer
        groups = [{"params": decay, "weight_decay": o.weight_decay}, {"params": rest, "weight_decay": 0}]
        optimizer = torch.optim.AdamW(groups, lr=o.lr, betas=o.betas, eps=o.eps)
        return self.schedule.configure(optimizer, self)

    def setup(self, stage: str) -> None:
        if stage == "fit" and self.trainer.strategy.root_device.type == "cpu":
            self._fit_to_cpu()

    def _fit_to_cpu(self) -> None:
        """On the CPU: no device render threads (the loader's workers render on the same cores) and at
        most :data:`CPU_BATCH_TOTAL` clips a step; the options are changed where they are recorded, so
        the export's ``hparams`` say what ran, and a line says so."""
        c, fit, changes = self.options.clips, {}, []
        if c.render_threads > 0:
            changes.append(
                f"clips.render_threads {c.render_threads} -> 0 (the loader's workers render on these cores)"
            )
            fit["render_threads"] = 0
        if c.batch_total > CPU_BATCH_TOTAL:
            changes.append(
                f"clips.batch_total {c.batch_total} -> {CPU_BATCH_TOTAL} (about 1.5 s a clip on one core)"
            )
            fit["batch_total"] = CPU_BATCH_TOTAL
        if fit:
            self.options = replace(self.options, clips=replace(c, **fit))
            self.hparams["clips"] = self.options.clips.as_dict()
        if changes:
            self.print("[rlwg] EvaluatorModule on the CPU: " + "; ".join(changes))

    def on_fit_start(self) -> None:
        # TF32 for the fp32 parts (pose head, pose algebra), except while clips are rendered on this
        # device: the switch is process-wide, and the renderer's ray algebra must stay exact fp32
        torch.set_float32_matmul_precision("highest" if self.options.clips.render_threads > 0 else "high")

    def _close_source(self) -> None:
        if self._source is not None:
            self._source.close()

    def on_train_end(self) -> None:
        self._close_source()

    def teardown(self, stage: str) -> None:
        self._close_source()

    def on_fit_end(self) -> None:
        self._close_source()
        if self.hparams.export_path and self.trainer.is_global_zero:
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
            export = Path(self.hparams.export_path)
            path = save_pretrained(self.net, export.name, export.parent, extra)
            print(f"exported {path} ({path.stat().st_size / 1e6:.2f} MB)")
