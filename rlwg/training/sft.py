"""Supervised fine-tuning (SFT) of the world model: the baseline GRPO starts from (paper appendix SFT).

The denoising loss lives in the autoencoder's latent space (frozen autoencoder), the context frame
enters by frame replacement and is left out of the loss, and actions are dropped with a configured
probability so that classifier-free guidance works at sampling time. Validation samples a few ODE
rollouts and logs their PSNR against the true frames and against the copy-x_0 baseline (a video
that repeats x_0). ``python -m rlwg.fit --config configs/sft.yaml`` runs it.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, fields

import lightning as L
import torch
from lightning.pytorch.loggers import TensorBoardLogger
from lightning.pytorch.utilities import rank_zero_only, rank_zero_warn
from torch import nn
from torchmetrics.functional.image import peak_signal_noise_ratio

from rlwg.diffusion import CPU_NUM_STEPS, DEFAULT_SHIFT, add_noise, rollout, velocity_target
from rlwg.diffusion.rollout import CONTEXT_T, NUM_CONTEXT_FRAMES
from rlwg.diffusion.schedule import shift_time
from rlwg.models import (
    ACTIONDIT_PRESETS,
    GROWABLE_OPTIONS,
    PixelAutoencoder,
    build_world_model,
    load_pretrained,
    read_pretrained_config,
    save_pretrained,
)
from rlwg.options import Options, check_choice, check_number
from rlwg.training.common import (
    EMA,
    GroupedOptions,
    LRSchedule,
    build_adamw,
    save_hparams,
    world_model_config,
)
from rlwg.training.options import AdamWOptions, LRScheduleOptions

WEIGHTINGS = ("edm", "uniform")
ELAPSED_KEY = "sft_schedule_elapsed_s"  # the wall clock of the lr schedule, in SFT checkpoints


def edm_velocity_weight(t: torch.Tensor, sigma_data: float = 1.0) -> torch.Tensor:
    """EDM's loss weight carried onto the velocity error of rectified flow, ``(B,)``.

    ``x_t / (1 - t) = x_0 + sigma eps`` with ``sigma = t / (1 - t)``, and the denoised estimate
    ``x_0 - t v_hat`` errs by ``t (v - v_hat)``, so EDM's ``lambda(sigma) ||D - x_0||^2`` with
    ``lambda = (sigma^2 + sigma_data^2) / (sigma sigma_data)^2`` equals
    ``(t^2 + sigma_data^2 (1 - t)^2) / sigma_data^2 * ||v_hat - v||^2``.
    """
    return (t**2 + sigma_data**2 * (1 - t) ** 2) / sigma_data**2


@dataclass(frozen=True)
class FlowMatchingLoss(Options):
    """Per-sample rectified-flow velocity MSE over the generated latent frames, ``(B,)``; SFT's ``loss``.

    ``t = sigmoid(P_mean + P_std n)`` is logit-normal, which is EDM's log-normal ``sigma = t / (1 - t)``
    with the same ``P_mean``, ``P_std``. With ``shift`` s != 1 that draw is carried through SD3's timestep
    shift ``t' = s t / (1 + (s - 1) t)`` (``rlwg.diffusion.shift_time``, the sampler's own schedule), so
    the training density puts as much mass at high noise as the sampler puts steps: at s = 3 (the
    sampler's default) 9 % of training samples fall above t = 0.92, where its first two steps decide the
    motion, against 0.7 % at s = 1.

    Args:
        weighting: ``"edm"`` multiplies by ``edm_velocity_weight``, ``"uniform"`` by 1.
        loss_scale: the paper's EDM loss scale (10).
        sigma_data: EDM's data std in the weight.
        p_mean, p_std: the logit-normal's location and scale.
        shift: timestep shift applied to the logit-normal draw (1: none).
        action_dropout: probability that a training sample's actions are dropped (``action_mask``), so
            that classifier-free guidance works at sampling time.
    """

    weighting: str = "edm"
    loss_scale: float = 10.0
    sigma_data: float = 1.0
    p_mean: float = 0.0
    p_std: float = 1.0
    shift: float = 1.0
    action_dropout: float = 0.1

    def problems(self) -> dict[str, str | None]:
        n = check_number
        return {
            **super().problems(),
            "weighting": check_choice(self.weighting, WEIGHTINGS),
            "loss_scale": n(self.loss_scale, low=0, low_open=True),
            "sigma_data": n(self.sigma_data, low=0, low_open=True),
            "p_mean": n(self.p_mean),
            "p_std": n(self.p_std, low=0, low_open=True),
            "shift": n(self.shift, low=0, low_open=True),
            "action_dropout": n(self.action_dropout, low=0, high=1, high_open=True),
        }

    def __call__(self, model, x_0, actions, action_mask=None, generator=None) -> torch.Tensor:
        B, _, Tl = x_0.shape[:3]
        n = torch.randn(B, device=x_0.device, generator=generator)  # (B,)
        t = torch.sigmoid(self.p_mean + self.p_std * n)  # (B,)
        if self.shift != 1.0:
            t = shift_time(t, self.shift)
        eps = torch.randn(x_0.shape, device=x_0.device, generator=generator, dtype=x_0.dtype)
        sigma = t[:, None].repeat(1, Tl)  # (B, T')
        sigma[:, :NUM_CONTEXT_FRAMES] = CONTEXT_T
        x_t = add_noise(x_0, eps, sigma)  # (B, C, T', h, w), the context frame stays clean
        v = model(x_t, sigma, x_0[:, :, :NUM_CONTEXT_FRAMES], actions, action_mask=action_mask)
        err = (v.float() - velocity_target(x_0, eps).float())[:, :, NUM_CONTEXT_FRAMES:]  # (B, C, T'-1, h, w)
        mse = err.square().mean(dim=(1, 2, 3, 4))  # (B,)
        weight = edm_velocity_weight(t, self.sigma_data) if self.weighting == "edm" else torch.ones_like(t)
        return self.loss_scale * weight * mse  # (B,)


def video_psnr(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-video PSNR ``(B,)`` in dB of videos ``(B, T, 3, H, W)`` in [0, 1] (MSE over the whole video)."""
    return peak_signal_noise_ratio(
        pred.float(), target.float(), data_range=1.0, reduction="none", dim=(1, 2, 3, 4)
    )


def video_grid(*videos: torch.Tensor) -> torch.Tensor:
    """Rows of frames ``(3, rows * H, T * W)``: one row per video ``(T, 3, H, W)``."""
    rows = [torch.cat(list(v.float().clamp(0, 1)), dim=-1) for v in videos]  # each (3, H, T*W)
    return torch.cat(rows, dim=-2)  # (3, rows*H, T*W)


@dataclass(frozen=True)
class ValidationOptions(Options):
    """The ODE rollouts SFT's validation scores by PSNR against the true frames (and the export records
    as its sampling settings).

    Args:
        num_rollouts: rollouts per validation run (from the first batches).
        num_steps: ODE steps of each rollout.
        shift: timestep shift of their schedule.
        cfg_scale: classifier-free guidance over the actions.
    """

    num_rollouts: int = 4
    num_steps: int = CPU_NUM_STEPS
    shift: float = DEFAULT_SHIFT
    cfg_scale: float = 0.0

    def problems(self) -> dict[str, str | None]:
        n = check_number
        return {
            **super().problems(),
            "num_rollouts": n(self.num_rollouts, low=0, integer=True),
            "num_steps": n(self.num_steps, low=1, integer=True),
            "shift": n(self.shift, low=0, low_open=True),
            "cfg_scale": n(self.cfg_scale),
        }


@dataclass(frozen=True)
class SFTOptions:
    """The option groups of ``SFTModule``, as ``SFTModule.options`` holds them."""

    optimizer: AdamWOptions
    schedule: LRScheduleOptions
    loss: FlowMatchingLoss
    validation: ValidationOptions


class SFTModule(GroupedOptions, L.LightningModule):
    """SFT of ``world_model`` on sequence batches (``frames (B, T, 3, H, W)``, ``actions (B, T-1, 6)``).

    Args:
        world_model: a ``WorldModel``, a preset name of ``ACTIONDIT_PRESETS`` (fresh weights), or the
            name or path of exported weights to fine-tune (``rlwg.models.load_pretrained``).
        world_model_kwargs: constructor overrides for a preset (e.g. ``parametrisation``). For exported
            weights only options that add zero-initialised modules (``GROWABLE_OPTIONS``, e.g.
            ``{camera_rays: true}``) and ``parametrisation`` are accepted: the weights are grown into
            that architecture, and a new parametrisation restarts the output layer at zero.
        autoencoder: frozen; default ``PixelAutoencoder``.
        optimizer: AdamW (``AdamWOptions``, the paper's defaults).
        schedule: the learning rate over training (``LRScheduleOptions``: warm-up, then constant, the
            paper, or a cosine over steps or wall-clock seconds). The elapsed seconds are stored in
            checkpoints (``"sft_schedule_elapsed_s"``), so a resumed run continues its cosine. The lr in
            use is logged as ``train/lr``.
        loss: the denoising loss and its action dropout (``FlowMatchingLoss``).
        validation: the validation ODE rollouts (``ValidationOptions``).
        ema_decay: EMA of the weights for validation and export (``None``: off).
        export_path: at the end of ``fit``, write the sampling weights (EMA when kept) there as
            ``.safetensors`` + ``.json`` (``rlwg.models.save_pretrained``).

    Each group is its dataclass or a dict of its fields (``--model.init_args.optimizer.lr 3e-4``).
    """

    # the flat names of the options before they were grouped (a checkpoint's hparams, an old command line)
    RENAMED_OPTIONS = {
        **{k: f"optimizer.{k}" for k in ("lr", "weight_decay", "betas", "eps")},
        "warmup_steps": "schedule.warmup_steps",
        "lr_schedule": "schedule.kind",
        "schedule_seconds": "schedule.seconds",
        "schedule_steps": "schedule.steps",
        "min_lr_ratio": "schedule.min_lr_ratio",
        **{f.name: f"loss.{f.name}" for f in fields(FlowMatchingLoss)},
        **{f"val_{k}": f"validation.{k}" for k in ("num_rollouts", "num_steps", "shift", "cfg_scale")},
    }

    def __init__(
        self,
        world_model: nn.Module | str = "ActionDiT_CPU",
        world_model_kwargs: dict | None = None,
        autoencoder: nn.Module | None = None,
        optimizer: AdamWOptions = AdamWOptions(),
        schedule: LRScheduleOptions = LRScheduleOptions(),
        loss: FlowMatchingLoss = FlowMatchingLoss(),
        validation: ValidationOptions = ValidationOptions(),
        ema_decay: float | None = 0.999,
        export_path: str | None = None,
    ):
        super().__init__()
        owner = type(self).__name__
        self.options = SFTOptions(
            optimizer=AdamWOptions.coerce(optimizer, owner, "optimizer"),
            schedule=LRScheduleOptions.coerce(schedule, owner, "schedule"),
            loss=FlowMatchingLoss.coerce(loss, owner, "loss"),
            validation=ValidationOptions.coerce(validation, owner, "validation"),
        )
        o = self.options
        save_hparams(self, ["world_model", "autoencoder"], o)
        self.schedule = LRSchedule(o.schedule)
        if isinstance(world_model, str):
            self.hparams["world_model"] = world_model
            if world_model in ACTIONDIT_PRESETS:
                world_model = build_world_model(world_model, world_model_kwargs)
            elif set(world_model_kwargs or {}) - {*GROWABLE_OPTIONS, "parametrisation"}:
                raise ValueError(
                    f"world_model_kwargs {sorted(world_model_kwargs)} only apply to a preset "
                    f"({sorted(ACTIONDIT_PRESETS)}); {world_model!r} names exported weights, whose "
                    f"architecture is fixed except for the options that add modules ({GROWABLE_OPTIONS}) "
                    "and the parametrisation (its output layer restarts at zero)"
                )
            else:
                grow = dict(world_model_kwargs or {})
                retarget = grow.pop("parametrisation", None)
                world_model = load_pretrained(world_model, grow=grow, parametrisation=retarget).train()
        self.world_model = world_model
        self.autoencoder = (autoencoder or PixelAutoencoder()).requires_grad_(False)
        self.loss_fn = o.loss
        self.ema = EMA(world_model, ema_decay) if ema_decay is not None else None

    @property
    def sampling_model(self) -> nn.Module:
        return self.ema.module if self.ema is not None else self.world_model

    @property
    def schedule_elapsed_s(self) -> float:
        """Wall-clock seconds of training the lr schedule has seen: earlier fits (checkpoint) + this one."""
        return self.schedule.clock.elapsed

    def configure_optimizers(self):
        opt = build_adamw(self.world_model.trainable_modules(), self.options.optimizer)
        return self.schedule.configure(opt, self)  # the paper's constant lr: the optimizer alone

    def on_train_start(self) -> None:
        self.schedule.clock.reset()  # the schedule's clock starts at this fit's first training step
        device = self.device  # recorded now: by on_fit_end the module may be back on the CPU
        self._train_device = torch.cuda.get_device_name(device) if device.type == "cuda" else device.type

    def on_train_batch_start(self, batch, batch_idx) -> None:
        self.schedule.clock.start()

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        frames, actions = batch["frames"], batch["actions"]  # (B, T, 3, H, W), (B, T-1, 6)
        with torch.no_grad():
            x_0 = self.autoencoder.encode(frames)  # (B, C, T', h, w)
        keep = torch.rand(frames.shape[0], device=frames.device) >= self.loss_fn.action_dropout  # (B,)
        loss = self.loss_fn(self.world_model, x_0, actions, action_mask=keep).mean()
        self.log("train/loss", loss, prog_bar=True, batch_size=frames.shape[0])
        if self._trainer is not None and self.trainer.optimizers:
            lr = self.trainer.optimizers[0].param_groups[0]["lr"]
            self.log("train/lr", lr, batch_size=frames.shape[0])
        return loss

    def on_train_batch_end(self, outputs, batch, batch_idx) -> None:
        if self.ema is not None:
            self.ema.update(self.world_model, step=self.global_step)

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        v = self.options.validation
        frames, actions = batch["frames"], batch["actions"]  # (B, T, 3, H, W), (B, T-1, 6)
        B = frames.shape[0]
        x_0 = self.autoencoder.encode(frames)  # (B, C, T', h, w)
        gen = torch.Generator(device=frames.device).manual_seed(batch_idx)
        loss = self.loss_fn(self.sampling_model, x_0, actions, generator=gen).mean()
        self.log("val/loss", loss, batch_size=B)
        n = min(B, v.num_rollouts - batch_idx * B)
        if n <= 0:
            return
        out = rollout_psnr(self.sampling_model, self.autoencoder, frames[:n], actions[:n], v, seed=batch_idx)
        psnr, copy, video = out["psnr"], out["psnr_copy_x0"], out["video"]  # (n,), (n,), (n, T, 3, H, W)
        self.log("val/psnr", psnr.mean(), batch_size=n)
        self.log("val/psnr_copy_x0", copy.mean(), batch_size=n)
        self.log("val/psnr_gain", (psnr - copy).mean(), prog_bar=True, batch_size=n)
        if batch_idx == 0 and isinstance(self.logger, TensorBoardLogger):
            grid = video_grid(*(v for i in range(min(n, 2)) for v in (frames[i], video[i])))
            self.logger.experiment.add_image("val/true_vs_rollout", grid, self.global_step)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        # Lets rlwg.models.load_world_model rebuild the model from the .ckpt alone.
        config = world_model_config(self.world_model)
        if config is not None:
            checkpoint["world_model_config"] = config
        checkpoint[ELAPSED_KEY] = self.schedule_elapsed_s

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        super().on_load_checkpoint(checkpoint)
        sched = self.options.schedule
        if ELAPSED_KEY not in checkpoint and sched.kind == "cosine" and sched.seconds is not None:
            rank_zero_warn(
                f"the checkpoint has no {ELAPSED_KEY!r} (written before the SFT lr schedule stored its "
                "clock): the wall-clock cosine restarts at 0 seconds"
            )
        self.schedule.clock.reset(float(checkpoint.get(ELAPSED_KEY, 0.0)))

    @rank_zero_only
    def on_fit_end(self) -> None:
        if self.hparams.export_path is None:
            return
        hp, v = self.hparams, self.options.validation
        metadata = {
            "stage": "sft",
            "global_step": int(self.global_step),
            "total_steps": int(self.global_step) + self._source_steps(),
            "source": hp.get("world_model", type(self.world_model).__name__),
            "ema": self.ema is not None,
            "sampling": {"num_steps": v.num_steps, "shift": v.shift, "cfg_scale": v.cfg_scale},
            "training": self._training_record(),
        }
        weights, _ = save_pretrained(self.sampling_model, hp.export_path, metadata=metadata)
        print(f"[rlwg] exported the SFT world model to {weights} (+ .json)", flush=True)

    def _source_steps(self) -> int:
        """Optimizer steps the weights had before this fit: the ``total_steps`` (or ``global_step``) of
        the export it started from, 0 for a fresh preset or a module passed in."""
        source = self.hparams.get("world_model")
        if not isinstance(source, str) or source in ACTIONDIT_PRESETS:
            return 0
        config = read_pretrained_config(source)
        return int(config.get("total_steps", config.get("global_step", 0)))

    def _training_record(self) -> dict:
        """What made the export: this fit's steps, batch, distinct clips, wall clock, device and command."""
        trainer = self.trainer
        loader = trainer.train_dataloader
        return {
            "steps": int(self.global_step),
            "batch_size": getattr(loader, "batch_size", None),
            "train_clips": len(loader.dataset) if loader is not None else None,
            "train_seconds": round(self.schedule_elapsed_s, 1),
            "device": getattr(self, "_train_device", None),
            "precision": str(trainer.precision),
            "world_model_kwargs": self.hparams.get("world_model_kwargs"),
            "command": " ".join(["python -m rlwg.fit", *sys.argv[1:]]),
        }


@torch.no_grad()
def rollout_psnr(
    model,
    autoencoder,
    frames: torch.Tensor,
    actions: torch.Tensor,
    sampling: ValidationOptions = ValidationOptions(),
    *,
    seed: int = 0,
) -> dict[str, torch.Tensor]:
    """ODE rollouts of ``frames[:, 0]`` under ``actions`` with ``sampling``'s steps, shift and guidance:
    per-video PSNR against ``frames`` and copy-x_0's.

    Returns ``{"psnr" (B,), "psnr_copy_x0" (B,), "video" (B, T, 3, H, W)}``.
    """
    s = sampling
    traj = rollout(
        model, autoencoder, frames[:, 0], actions, 1,
        num_steps=s.num_steps, shift=s.shift, eta=0.0, cfg_scale=s.cfg_scale, seed=seed,
    )  # fmt: skip
    target = frames[:, 1:]  # (B, T-1, 3, H, W)
    return {
        "psnr": video_psnr(traj.video[:, 1:], target),
        "psnr_copy_x0": video_psnr(frames[:, :1].expand_as(target), target),
        "video": traj.video,
    }


EVAL_ROWS = ("seen", "counterfactual", "unseen")


def _stack(dataset, n: int) -> dict[str, torch.Tensor]:
    samples = [dataset[i] for i in range(n)]
    out = {k: torch.stack([s[k] for s in samples]) for k in ("frames", "actions", "R", "t", "K")}
    out["scene_seed"] = torch.tensor([s["scene_seed"] for s in samples])  # (n,)
    return out


def share_start_frames(seen: dict[str, torch.Tensor], mirrored: dict[str, torch.Tensor]) -> None:
    """Give the counterfactual sequences the seen ones' start frames, after checking they are the same shot.

    By construction a counterfactual sequence is its seen sequence's scene (same scene seed) seen from
    the same first camera (pose and ``K``); only its later poses differ. Its frame 0 is a second render
    of that view, which can differ in the last float bits (a batch of other poses beside it), so what
    is compared is what defines the view, and the one shared start frame is the seen render.
    """
    same = {
        "scene seeds": torch.equal(seen["scene_seed"], mirrored["scene_seed"]),
        "first poses": torch.equal(seen["R"][:, 0], mirrored["R"][:, 0])
        and torch.equal(seen["t"][:, 0], mirrored["t"][:, 0]),
        "intrinsics": torch.equal(seen["K"], mirrored["K"]),
    }
    differ = [name for name, ok in same.items() if not ok]
    if differ:
        raise RuntimeError(
            "the counterfactual sequences are not the seen sequences' start views: their "
            f"{', '.join(differ)} differ (both must come from the same split and number of sequences)"
        )
    mirrored["frames"][:, 0] = seen["frames"][:, 0]


def evaluate_regimes(
    model,
    *,
    num: int = 16,
    split: str = "eval",
    cache_dir: str | None = "runs/cache",
    device: str | torch.device = "cpu",
    sampling: ValidationOptions = ValidationOptions(),
) -> list[dict]:
    """PSNR of ODE rollouts (``sampling``) against the true render, per regime, beside the copy-x_0 baseline.

    Rows: ``seen``, ``counterfactual`` (mirrored actions, true mirrored render), ``unseen``, and
    ``mirror_control``: the rollouts under the *original* actions scored against the mirrored
    render, which a model that ignores its actions would match.
    """
    from rlwg.data.synthetic import SyntheticSequenceDataset

    ae = PixelAutoencoder()
    data = {r: _stack(SyntheticSequenceDataset(r, split, num, cache_dir=cache_dir), num) for r in EVAL_ROWS}
    share_start_frames(data["seen"], data["counterfactual"])
    data = {r: {k: v.to(device) for k, v in d.items()} for r, d in data.items()}
    model = model.to(device)
    out = {r: rollout_psnr(model, ae, d["frames"], d["actions"], sampling) for r, d in data.items()}
    mirrored = data["counterfactual"]
    target = mirrored["frames"][:, 1:]
    control = video_psnr(out["seen"]["video"][:, 1:], target)
    change = (out["counterfactual"]["video"] - out["seen"]["video"])[:, 1:].abs().mean(dim=(1, 2, 3, 4))
    rows = []
    for r in EVAL_ROWS:
        o = out[r]
        rows.append({"regime": r, "psnr": o["psnr"], "psnr_copy_x0": o["psnr_copy_x0"]})
    rows.append(
        {"regime": "mirror_control", "psnr": control, "psnr_copy_x0": out["counterfactual"]["psnr_copy_x0"]}
    )
    rows.append({"regime": "mirror_vs_original_mean_abs_diff", "value": change})
    return rows
