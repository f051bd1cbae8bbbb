"""The rows of the tables: world-model checkpoints and two pseudo-checkpoints that need no model.

A :class:`Method` turns a batch of ``B`` sequences into ``K`` rollouts each, laid out as the sampler does
(``(B * K, T, 3, H, W)``, the rollouts of one context contiguous). Rollout noise comes from one seed per
sequence (not per batch), so a sequence's rollouts do not depend on the batch it was drawn in: results
are the same for any ``--batch-size`` and a resumed run repeats an uninterrupted one.

- :class:`ModelMethod`: a world model sampled by ``rlwg.diffusion.rollout`` (SDE with ``eta > 0``).
- :class:`CopyX0`: the video that repeats the context frame ``x_0`` (a model that never moves).
- :class:`Oracle`: the true render of the commanded trajectory (the synthetic world only); its T and R
  are the 3D evaluator's own error, the floor under every other row.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

import torch
from torch import nn

from rlwg.diffusion import DEFAULT_ETA, DEFAULT_SHIFT, PAPER_NUM_STEPS

COPY_X0 = "copy-x0"
ORACLE = "oracle"
PSEUDO_METHODS = (COPY_X0, ORACLE)


@runtime_checkable
class Method(Protocol):
    """``__call__(batch, rollouts, seeds) -> video (B * rollouts, T, 3, H, W)`` in [0, 1]."""

    name: str
    needs_truth: bool  # True when the method can only run where the true render is known

    def __call__(self, batch: Mapping[str, Any], rollouts: int, seeds: Sequence[int]) -> torch.Tensor: ...


class CopyX0:
    """Every generated frame is the context frame: zero motion, perfect image quality where nothing moves."""

    needs_truth = False

    def __init__(self, name: str = COPY_X0) -> None:
        self.name = name

    def __call__(self, batch: Mapping[str, Any], rollouts: int, seeds: Sequence[int]) -> torch.Tensor:
        frames = batch["frames"]  # (B, T, 3, H, W)
        x0 = frames[:, :1].expand_as(frames)  # (B, T, 3, H, W)
        return x0.repeat_interleave(rollouts, dim=0).contiguous()  # (B*K, T, 3, H, W)


class Oracle:
    """The true render of the commanded (also counterfactual) trajectory, repeated for every rollout."""

    needs_truth = True

    def __init__(self, name: str = ORACLE) -> None:
        self.name = name

    def __call__(self, batch: Mapping[str, Any], rollouts: int, seeds: Sequence[int]) -> torch.Tensor:
        if not bool(torch.as_tensor(batch["has_truth"]).all()):
            raise ValueError("the oracle method needs the true render of every sequence in the batch")
        return batch["frames"].repeat_interleave(rollouts, dim=0).contiguous()  # (B*K, T, 3, H, W)


class ModelMethod:
    """A world model's stochastic rollouts: ``K`` per sequence from the sequence's own seed. The sampler's
    settings are checked where they enter: ``python -m rlwg.evaluate``'s arguments and the sampler itself."""

    needs_truth = False

    def __init__(
        self,
        name: str,
        model: nn.Module,
        autoencoder: nn.Module | None = None,
        *,
        num_steps: int = PAPER_NUM_STEPS,
        eta: float = DEFAULT_ETA,
        shift: float = DEFAULT_SHIFT,
        cfg_scale: float = 0.0,
        device: str | torch.device = "cpu",
        sde_steps: int | None = None,
    ) -> None:
        if autoencoder is None:
            from rlwg.models import PixelAutoencoder

            autoencoder = PixelAutoencoder()
        self.name, self.device = name, torch.device(device)
        self.model = model.to(self.device).eval()
        self.autoencoder = autoencoder.to(self.device) if isinstance(autoencoder, nn.Module) else autoencoder
        self.num_steps, self.eta, self.shift, self.cfg_scale = num_steps, eta, shift, cfg_scale
        self.sde_steps = sde_steps  # None: every step draws noise; k: the first k (rlwg.diffusion.rollout)

    @torch.no_grad()
    def __call__(
        self, batch: Mapping[str, Any], rollouts: int, seeds: Sequence[int], *, eta: float | None = None
    ) -> torch.Tensor:
        """``rollouts`` per sequence at the method's ``eta``, or at ``eta`` when given (0: the ODE, whose
        rollouts of a sequence are identical, so it is sampled once per sequence and repeated)."""
        from rlwg.diffusion.rollout import rollout

        eta = self.eta if eta is None else eta
        frames, actions = batch["frames"], batch["actions"]  # (B, T, 3, H, W), (B, T-1, 6)
        # The ODE (eta 0) has no per-step noise, and a sequence's rollouts share its initial noise (the
        # sampler's same_noise, the paper's group noise): its K rollouts are one video, sampled once.
        sampled = 1 if eta == 0 else rollouts
        # one batched sampler call; each sequence draws the noise of its own seed, as it would alone
        traj = rollout(
            self.model,
            self.autoencoder,
            frames[:, 0].to(self.device),  # (B, 3, H, W)
            actions.to(self.device),  # (B, T-1, 6)
            sampled,
            num_steps=self.num_steps,
            shift=self.shift,
            eta=eta,
            sde_steps=self.sde_steps if eta > 0 else None,
            cfg_scale=self.cfg_scale,
            seed=[int(seed) for seed in seeds],
        )
        return traj.video.float().cpu().repeat_interleave(rollouts // sampled, dim=0)  # (B*K, T, 3, H, W)


def build_method(
    name: str,
    spec: str,
    *,
    num_steps: int,
    eta: float,
    shift: float,
    cfg_scale: float,
    device: str | torch.device,
    sde_steps: int | None = None,
) -> Method:
    """``copy-x0`` / ``oracle`` pseudo-checkpoints, or a world model for ``rlwg.models.load_world_model``."""
    if spec == COPY_X0:
        return CopyX0(name)
    if spec == ORACLE:
        return Oracle(name)
    from rlwg.models import load_world_model

    model = load_world_model(spec, device=device)
    return ModelMethod(
        name, model, num_steps=num_steps, eta=eta, shift=shift, cfg_scale=cfg_scale, device=device,
        sde_steps=sde_steps,
    )  # fmt: skip
