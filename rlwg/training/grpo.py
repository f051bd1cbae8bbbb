"""GRPO post-training of an action-conditioned video world model (GrndCtrl, paper 3.3, appendix).

``GRPOModule`` is the Lightning shell of one iteration (``training_step``, manual optimisation): take ``B``
contexts, sample ``G`` SDE rollouts of each (``rlwg.training.policy.sample_groups``), read them with the
frozen evaluators and score the rewards (``rlwg.rewards``), form the group advantages of eq. 10
(``group_advantages``; the null control and the sign test: ``source_advantages``), and accumulate the
clipped surrogate of eq. 11 plus the KL to the reference over the trained steps, one backward per step
(``rlwg.training.grpo_loss.accumulate_update``), then clip and step AdamW. The seed streams are
``rlwg.seeds.Stream``; the logged metrics are ``rlwg.training.grpo_iteration.IterationResult.metrics``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.utilities import rank_zero_only, rank_zero_warn
from torch import nn

from rlwg.data.loader import advance_fresh_loader
from rlwg.diffusion import Trajectory, recompute_transition
from rlwg.evaluators.offload import call_evaluator
from rlwg.evaluators.protocols import GeometryEvaluator, VideoEvaluator
from rlwg.evaluators.tiny_geometry import configure_evaluator
from rlwg.rewards.advantage import batch_advantages, source_advantages
from rlwg.rewards.registry import Evaluation, build_rewards
from rlwg.rewards.scores import metric_scores
from rlwg.seeds import Stream, mix_seed
from rlwg.training.callbacks import heldout_batch, heldout_summary
from rlwg.training.common import build_adamw, freeze, save_hparams, world_model_config
from rlwg.training.grpo_iteration import IterationResult, PhaseTimer
from rlwg.training.grpo_loss import GRPOStepLoss, accumulate_update, clip_gradients, trained_steps
from rlwg.training.grpo_options import (
    AdvantageOptions,
    GRPOOptions,
    SamplerOptions,
    UpdateOptions,
    check_module_options,
)
from rlwg.training.lora import LoRAConfig, adapters_disabled, as_lora_config, export_merged
from rlwg.training.policy import (
    build_networks,
    export_metadata,
    policy_modules,
    prepare_blocks,
    sample_groups,
    trainable_parameters,
)

__all__ = ["GRPOModule"]

RewardSpec = str | dict[str, Any]


class GRPOModule(L.LightningModule):
    """GRPO post-training (GrndCtrl) of ``world_model`` against verifiable rewards.

    Args:
        world_model: the policy ``W_theta`` (a ``WorldModel``); a string names shipped weights for
            ``rlwg.models.load_pretrained`` (``"sft_default"``) or, if it is a key of
            ``ACTIONDIT_PRESETS``, a randomly initialised preset.
        autoencoder: frozen pixel <-> latent map; default ``PixelAutoencoder``.
        geometry_evaluator, video_evaluator: the frozen evaluators ``E`` and ``V``; either may be
            ``None`` when no configured reward reads it. A string names shipped ``TinyGeometryNet``
            weights (``"tiny_geometry"``).
        rewards: reward specs for ``rlwg.rewards.build_rewards`` (names, or dicts with ``weight``).
        group_size: ``G`` rollouts per context.
        sampler, advantage, update: how the rollouts are drawn (``SamplerOptions``), how a group's rewards
            become advantages (``AdvantageOptions``), how the policy is trained on them (``UpdateOptions``),
            each or a dict of its fields; ``rlwg.training.grpo_options`` documents each field.
        reference_device: ``"same"`` keeps the frozen reference copy beside the policy, ``"cpu"``
            holds it (and runs it) on the CPU.
        lora: ``None`` (the paper): full fine-tuning against a frozen copy of the model. A
            ``LoRAConfig`` (or a dict of its fields) trains LoRA adapters (``rlwg.training.lora``,
            ``pip install 'rlwg[lora]'``) and the reference policy is the same network with its
            adapters off, so no second copy is held.
        export_path: at the end of ``fit``, write the policy as a plain world model there (adapters
            merged), as ``export`` does.
        reference_model: ``None``: the reference policy (the KL anchor) is a frozen copy of ``world_model``
            as given. Else it is loaded as ``world_model`` is (a name, ``.safetensors``, SFT ``.ckpt`` or a
            module) and must have the policy's architecture; it needs ``update.kl_beta > 0`` and no ``lora``.
        start_iteration: the first iteration's number (0: a fresh run); ``k`` continues an exported policy
            (``reference_model`` the model before post-training, paper I3) with the rollout noise, trained
            steps, ``noise_period`` pairing and (one process) contexts of the uninterrupted run's
            iterations ``k, k+1, ..``; AdamW's moments and callbacks' state restart (a Lightning
            checkpoint resumes everything exactly).
        compile_blocks: ``torch.compile`` each transformer block of the policy and the reference in
            place (no module replaced: state dicts, exports and FSDP2 are unchanged).
        offload_evaluators: keep the evaluators on the CPU and move them to the device only for their call.
        evaluator_inference: the geometry evaluator's ``InferenceOptions`` (``rlwg.evaluators.tiny_geometry``)
            as a dict, e.g. ``{"compile_refine": true}``; ``None`` leaves it as it comes.
        activation_checkpointing: recompute each transformer block in backward (``configure_model``).
        val_group_size: rollouts per context in validation and the held-out tables.
    """

    def __init__(
        self,
        world_model: nn.Module | str = "sft_default",
        autoencoder: nn.Module | None = None,
        geometry_evaluator: GeometryEvaluator | str | None = "tiny_geometry",
        video_evaluator: VideoEvaluator | None = None,
        rewards: Sequence[RewardSpec] = ("trans", "rot", "dtri", "video"),
        group_size: int = 8,
        sampler: SamplerOptions = SamplerOptions(),
        advantage: AdvantageOptions = AdvantageOptions(),
        update: UpdateOptions = UpdateOptions(),
        reference_device: str = "same",
        compile_blocks: bool = False,
        offload_evaluators: bool = False,
        evaluator_inference: dict | None = None,
        activation_checkpointing: bool = False,
        val_group_size: int = 2,
        lora: LoRAConfig | None = None,
        export_path: str | None = None,
        reference_model: nn.Module | str | None = None,
        start_iteration: int = 0,
    ) -> None:
        super().__init__()
        self.options = GRPOOptions(
            sampler=SamplerOptions.coerce(sampler, "GRPOModule", "sampler"),
            advantage=AdvantageOptions.coerce(advantage, "GRPOModule", "advantage"),
            update=UpdateOptions.coerce(update, "GRPOModule", "update"),
        )
        check_module_options(self.options, locals())
        nets = ["world_model", "autoencoder", "geometry_evaluator", "video_evaluator", "reference_model"]
        save_hparams(self, nets, self.options)
        self.automatic_optimization = False
        u = self.options.update
        if isinstance(world_model, str):
            self.hparams["world_model"] = world_model
        # a module given as the reference is not a hyperparameter; its weights are in the state dict
        self.hparams["reference_model"] = reference_model if isinstance(reference_model, str) else None
        if lora is not None:
            lora = as_lora_config(lora)
            self.hparams["lora"] = asdict(lora)  # a plain dict in the checkpoint and hparams.yaml
        given = (world_model, reference_model, geometry_evaluator, autoencoder, lora)
        nets = build_networks(*given, u.kl_beta, u.trained_parameters)
        self.world_model, self.autoencoder, self.geometry_evaluator, reference = nets
        self.video_evaluator = freeze(video_evaluator)
        configure_evaluator(self.geometry_evaluator, evaluator_inference)
        self.reference = reference  # pi_ref, the KL anchor (paper I3); None: none kept (LoRA, or no KL)
        clip_max = self.options.advantage.clip_max
        self.step_loss = GRPOStepLoss(
            epsilon=u.clip_range, beta=u.kl_beta, kl_form=u.kl_form, adv_clip_max=clip_max
        )
        self.rewards = build_rewards(list(rewards))
        self.metric_rewards = build_rewards(["trans", "rot", "dtri", "video"])
        self._heldout: dict[str, dict[str, torch.Tensor]] = {}

    def configure_model(self) -> None:
        """Compile, checkpoint and (``ModelParallelStrategy`` sets ``device_mesh``) FSDP2-shard the blocks of
        the policy and the reference (``rlwg.training.policy.prepare_blocks``)."""
        nets = [net for net in (self.world_model, self.reference) if net is not None]
        h = self.hparams
        prepare_blocks(nets, h.compile_blocks, h.activation_checkpointing, self.device_mesh)

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return build_adamw(policy_modules(self.world_model), self.options.update)

    def policy_parameters(self) -> list[nn.Parameter]:
        """The trained parameters: those of ``world_model.trainable_modules()`` that require grad."""
        return trainable_parameters(policy_modules(self.world_model))

    def on_train_start(self) -> None:
        """A continued run (``start_iteration > 0``, not resumed from a checkpoint) skips the batches the
        uninterrupted run consumed before ``start_iteration``. Runs after Lightning built the train loader
        (and restored its state from a checkpoint) and before its first batch is drawn."""
        start = self.hparams.start_iteration
        if start == 0 or self.global_step > 0:
            return  # fresh, or resumed from a checkpoint whose loader state already holds the offset
        if advance_fresh_loader(self.trainer.train_dataloader, start):
            return
        loader = self.trainer.train_dataloader
        rank_zero_warn(
            f"start_iteration={start}: the train loader ({type(loader).__name__}) cannot be advanced, so "
            "the contexts restart at the first batch (the rollout noise and trained steps still follow "
            "the uninterrupted run); the synthetic datamodule on one process gives a ResumableDataLoader"
        )

    def on_fit_start(self) -> None:
        if self.reference is not None and self.hparams.reference_device == "cpu":
            self.reference.to("cpu")
        for ev in (self.geometry_evaluator, self.video_evaluator):
            if ev is not None and self.hparams.offload_evaluators:
                ev.to("cpu")

    def context_seeds(self, batch: Mapping[str, Any], stream: int, step: int) -> list[int]:
        """One rollout seed per context from ``(seed, stream, step, context index)``.

        The context index is the dataset's ``index`` when the batch carries one, so a context's
        rollouts do not depend on the batch or the rank it lands on (one process with a batch of
        two matches two processes with one each), and a resumed run repeats the noise of an
        uninterrupted one without saving generator states.
        """
        B = batch["frames"].shape[0]
        index = batch["index"] if "index" in batch else [self.global_rank * B + b for b in range(B)]
        return [
            mix_seed(self.options.sampler.seed, stream, step, int(i))
            for i in torch.as_tensor(index).reshape(-1)
        ]

    def sample(self, batch: Mapping[str, Any], group_size: int, seeds: Sequence[int]) -> Trajectory:
        """``group_size`` SDE rollouts per context of ``batch``; rollout ``i`` is of context ``i // G``."""
        frames, actions = batch["frames"], batch["actions"]  # (B, T, 3, H, W), (B, T-1, 6)
        return sample_groups(
            self.world_model, self.autoencoder, frames, actions, group_size, self.options.sampler, seeds
        )

    @torch.no_grad()
    def evaluate(self, video: torch.Tensor) -> Evaluation:
        """The frozen evaluators' reading of ``video (N, T, 3, H, W)`` (on the CPU between calls with
        ``offload_evaluators``)."""
        offload = self.hparams.offload_evaluators
        return Evaluation(
            geometry=call_evaluator(self.geometry_evaluator, video, offload),
            video=call_evaluator(self.video_evaluator, video, offload),
        )

    @torch.no_grad()
    def reference_mean(self, traj: Trajectory, k: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """The reference policy's transition mean ``(n, C, T', h, w)`` at stored steps ``k`` of rollouts
        ``rows``: the frozen copy, or with LoRA the policy with its adapters off."""
        if self.reference is not None:
            return recompute_transition(self.reference, traj, k, rows)[0]
        with adapters_disabled(self.world_model):
            return recompute_transition(self.world_model, traj, k, rows)[0]

    def update_policy(
        self,
        traj: Trajectory,
        advantages: torch.Tensor,
        trained: torch.Tensor,
        steps: torch.Tensor,
        backward: Callable[[torch.Tensor], None] | None = None,
    ) -> dict[str, float]:
        """Accumulate the gradient of eq. 11 (+ beta KL) of ``trained (N,)`` rollouts over their ``steps
        (N, S_train)`` (``rlwg.training.grpo_loss.accumulate_update``) and return its diagnostics;
        ``backward`` (default ``manual_backward``) back-propagates each step's loss, e.g. a plain
        ``loss.backward()`` for a benchmark driving the module without a Trainer."""
        u, per_call = self.options.update, self.options.sampler.batch_size
        # by default the rollouts of one sampler call per forward: the shapes of the rollout's own
        # forwards, so at the first update the recomputed log-probs equal the stored ones bit for bit
        chunk = u.micro_batch_size or (steps.shape[0] if per_call is None else per_call * traj.group_size)
        return accumulate_update(
            self.step_loss,
            self.world_model,
            traj,
            advantages,
            trained,
            steps,
            backward=backward or self.manual_backward,
            chunk=chunk,
            device=self.device,
            reference=self.reference_mean if u.kl_beta > 0 else None,
        )

    def grpo_iteration(
        self,
        batch: Mapping[str, Any],
        iteration: int,
        optimizer,
        *,
        advantage_source: str | None = None,
        backward=None,
    ) -> IterationResult:
        """One GRPO iteration on ``batch``: sample, evaluate, rewards, advantages (eq. 10), the update.

        ``iteration`` seeds the rollout noise (through ``sampler.noise_period``), the trained steps and the
        null control. ``optimizer`` is stepped ``update.inner_epochs`` times. ``advantage_source``
        overrides ``advantage.source``; ``backward`` replaces ``manual_backward`` (``update_policy``).
        """
        s, a, u = self.options.sampler, self.options.advantage, self.options.update
        G = self.hparams.group_size
        source = advantage_source or a.source
        noise_iteration = iteration if s.noise_period is None else iteration % s.noise_period
        lap = PhaseTimer(self.device)
        traj = self.sample(batch, G, self.context_seeds(batch, Stream.TRAINING, noise_iteration))
        lap("sample")
        evaluation = self.evaluate(traj.video)
        lap("evaluate")
        scores = self.rewards(traj, batch, evaluation)  # name -> (N,)
        lap("rewards")
        advantages, stats, valid, trained = batch_advantages(
            scores, traj.video, G, self.rewards.weights, a.baseline, a.unreadable_weight
        )  # (N,), eq. 10 or leave-one-out
        seed = self.iteration_seed(Stream.NULL_ADVANTAGES, iteration)
        advantages = source_advantages(source, advantages, trained, G, seed)  # (N,)
        gen = torch.Generator().manual_seed(self.iteration_seed(Stream.TRAINED_STEPS, iteration))
        steps = trained_steps(
            s.num_steps, u.timestep_fraction, len(advantages), selection=u.timestep_selection, generator=gen
        )
        steps = steps.to(self.device)  # (N, S_train)
        advantages, trained = advantages.to(self.device), trained.to(self.device)
        valid = valid.to(self.device)

        # the policy is the deterministic network: rollouts and update both run it in eval mode
        self.world_model.eval()
        for _ in range(u.inner_epochs):
            optimizer.zero_grad(set_to_none=True)
            diag = self.update_policy(traj, advantages, trained, steps, backward)
            grad_norm = clip_gradients(self.policy_parameters(), u.max_grad_norm)
            optimizer.step()
        lap("update")
        return IterationResult(
            traj, evaluation, scores, advantages, valid, trained, stats, diag, grad_norm, lap.phases
        )

    def training_step(self, batch: Mapping[str, Any], batch_idx: int) -> None:
        start = time.perf_counter()
        if self.device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(self.device)
        out = self.grpo_iteration(batch, self.iteration, self.optimizers())
        logs = out.metrics(self.rewards)
        logs["sec_per_iter"] = torch.tensor(time.perf_counter() - start)
        if self.device.type == "cuda":
            logs["peak_mem_gb"] = torch.tensor(torch.cuda.max_memory_allocated(self.device) / 2**30)
        logs = {k: v.detach().to(self.device) for k, v in logs.items()}
        B = batch["frames"].shape[0]
        self.log_dict(logs, on_step=True, batch_size=B)
        progress = {"reward": logs["reward/sum/mean"], "kl": logs["kl_ref"]}
        self.log_dict(progress, on_step=True, prog_bar=True, logger=False, batch_size=B)
        self.last_scores = {name: r.detach().cpu() for name, r in out.scores.items()}
        self.last_rollout = out.first_group(self.hparams.group_size)

    def iteration_seed(self, stream: Stream, iteration: int) -> int:
        """``mix_seed(seed, stream, iteration, rank)``: the seed of ``stream`` at ``iteration`` here."""
        return mix_seed(self.options.sampler.seed, stream, iteration, self.global_rank)

    @property
    def iteration(self) -> int:
        """The GRPO iteration of the next (or current) ``training_step``: ``start_iteration`` plus the
        batches trained on in this run (``update.inner_epochs`` optimizer steps each)."""
        return self.hparams.start_iteration + self.global_step // self.options.update.inner_epochs

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        # Lets the evaluation CLI rebuild the exact architecture (parametrisation included) from the
        # .ckpt alone; a LoRA policy must be exported first (its state holds adapter weights).
        config = world_model_config(self.world_model)
        if self.hparams.lora is None and config is not None:
            checkpoint["world_model_config"] = config

    @rank_zero_only
    def on_fit_end(self) -> None:
        if self.hparams.export_path is not None:
            print(f"exported the policy to {self.export(self.hparams.export_path)}", flush=True)

    def export(self, path: str | Path) -> Path:
        """Write the policy as a plain world model (LoRA merged, float32) for ``rlwg.models.load_pretrained``
        and ``python -m rlwg.evaluate``; returns the weights' path. The module keeps training unchanged."""
        source = self.hparams.get("world_model", type(self.world_model).__name__)
        meta = export_metadata(self.hparams, self.options, source, int(self.global_step), int(self.iteration))
        return export_merged(self.world_model, path, metadata=meta)

    @torch.no_grad()
    def score_contexts(
        self, batch: Mapping[str, Any], group_size: int, stream: int, world_model: nn.Module | None = None
    ) -> dict[str, torch.Tensor]:
        """T, R, V, DTRI and the summed reward of ``group_size`` rollouts per context, ``(N,)`` each, of
        ``world_model`` (default: the policy)."""
        model = self.world_model if world_model is None else world_model
        seeds, s = self.context_seeds(batch, stream, 0), self.options.sampler
        traj = sample_groups(model, self.autoencoder, batch["frames"], batch["actions"], group_size, s, seeds)
        evaluation = self.evaluate(traj.video)
        out = metric_scores(traj, batch, evaluation, self.metric_rewards)
        out["reward"] = self.rewards.weighted_sum(self.rewards(traj, batch, evaluation))
        return out

    def validation_step(self, batch: Mapping[str, Any], batch_idx: int) -> None:
        out = self.score_contexts(batch, self.hparams.val_group_size, stream=Stream.VALIDATION)
        n = out["reward"].shape[0]
        for key, value in out.items():
            # invalid rollouts (NaN) are left out; an all-invalid batch logs NaN (checkpointing ranks it last)
            finite = torch.isfinite(value).any()
            value = value.float().nanmean() if finite else value.float().new_tensor(torch.nan)
            self.log(f"val/{key}", value, batch_size=n, sync_dist=True, prog_bar=key == "reward")

    def heldout_metrics(
        self, regime: str, num_sequences: int, world_model: nn.Module | None = None
    ) -> dict[str, float]:
        """Mean T, R, V, DTRI over ``num_sequences`` held-out sequences of ``regime`` and their standard
        errors (``callbacks.heldout_summary``), of ``world_model`` (default: the policy; e.g. a shipped GRPO
        policy) on the same contexts and rollout noise."""
        key = f"{regime}:{num_sequences}"
        if key not in self._heldout:
            self._heldout[key] = heldout_batch(self._trainer, regime, num_sequences)
        batch = {k: v.to(self.device) if torch.is_tensor(v) else v for k, v in self._heldout[key].items()}
        if world_model is not None:
            world_model = world_model.to(self.device).eval()
        out = self.score_contexts(batch, self.hparams.val_group_size, Stream.HELDOUT, world_model)
        return heldout_summary(out, self.hparams.val_group_size)
