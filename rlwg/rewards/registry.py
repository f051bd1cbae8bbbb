"""Reward objects the GRPO loop calls, their registry, and config-driven selection.

A reward is any object with a ``name``, ``higher_is_better`` and ``__call__(rollout, context,
evaluation) -> (N,)`` (the :class:`Reward` protocol). The built-in four are registered as ``trans``,
``rot``, ``dtri`` and ``video``; a user adds one with :func:`register_reward` without editing the
library (a reward read from the 3D evaluator subclasses :class:`GeometryReward` and writes only its
formula, ``score(geometry, context) -> (N,)``), and a config picks rewards and weights through
:func:`build_rewards`::

    rewards = build_rewards(["trans", "rot", {"name": "dtri", "weight": 0.5, "gamma": 0.0103}])
    scores = rewards(trajectory, batch, Evaluation(geometry_estimate, video_scores))  # name -> (N,)
    advantages, stats = group_advantages(scores, group_size, rewards.weights)

``N`` rollouts may outnumber the ``B`` contexts of the batch: with ``N = B * G`` and groups laid out
contiguously (as ``group_advantages`` expects), each context row is repeated ``G`` times.
"""

from __future__ import annotations

import importlib
import inspect
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import torch
from torch import Tensor

from rlwg.evaluators.protocols import GeometryEstimate, VideoScores
from rlwg.geometry import actions_to_poses, consecutive_relative_poses
from rlwg.metrics.functional.dtri import DTRI_DEFAULTS
from rlwg.metrics.functional.pose import check_scale_mode
from rlwg.metrics.functional.video import check_quality_weights
from rlwg.ops.reference import check_dtri_options
from rlwg.rewards.functional import (
    dtri_reward,
    rotation_reward,
    translation_reward,
    video_quality_reward,
)


class Rollout(Protocol):
    """What a reward reads from the sampler: ``video (N, T, 3, H, W)`` in [0, 1] (a ``Trajectory`` fits)."""

    video: Tensor


@dataclass(frozen=True)
class Evaluation:
    """The frozen evaluators' reading of ``N`` rollouts; a reward that needs a missing part raises."""

    geometry: GeometryEstimate | None = None
    video: VideoScores | None = None


@runtime_checkable
class Reward(Protocol):
    """A verifiable reward: ``__call__(rollout, context, evaluation) -> (N,)``, NaN where unreadable."""

    name: str
    higher_is_better: bool

    def __call__(self, rollout: Rollout, context: Mapping[str, Any], evaluation: Evaluation) -> Tensor: ...


REWARDS: dict[str, Callable[..., Reward]] = {}


class FunctionReward:
    """A plain function ``fn(rollout, context, evaluation) -> (N,)`` registered as a reward."""

    def __init__(self, name: str, fn: Callable[..., Tensor], higher_is_better: bool = True) -> None:
        self.name, self.fn, self.higher_is_better = name, fn, higher_is_better

    def __call__(self, rollout: Rollout, context: Mapping[str, Any], evaluation: Evaluation) -> Tensor:
        return self.fn(rollout, context, evaluation)

    def __repr__(self) -> str:
        return f"FunctionReward({self.name!r}, {self.fn.__qualname__})"


def register_reward(name: str, *, higher_is_better: bool = True, overwrite: bool = False) -> Callable:
    """Decorator adding a reward class (built with a config's options) or function to :data:`REWARDS`.

    A class gets ``name`` and ``higher_is_better`` class attributes where it defines none; a function
    ``fn(rollout, context, evaluation) -> (N,)`` becomes a :class:`FunctionReward` without options.
    Re-registering a taken name raises unless ``overwrite=True``.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"a reward name must be a non-empty string, got {name!r}")

    def decorator(obj):
        if name in REWARDS and not overwrite:
            raise ValueError(f"a reward named {name!r} is already registered; pass overwrite=True to replace")
        if inspect.isclass(obj):
            if not hasattr(obj, "name"):
                obj.name = name
            if not hasattr(obj, "higher_is_better"):
                obj.higher_is_better = higher_is_better
            REWARDS[name] = obj
        elif callable(obj):
            REWARDS[name] = lambda: FunctionReward(name, obj, higher_is_better)
        else:
            raise TypeError(f"register_reward({name!r}) takes a class or function, not {type(obj).__name__}")
        return obj

    return decorator


def _geometry(evaluation: Evaluation, who: str) -> GeometryEstimate:
    geometry = getattr(evaluation, "geometry", None)
    if geometry is None:
        raise ValueError(f"the {who!r} reward needs evaluation.geometry (a 3D evaluator's GeometryEstimate)")
    return geometry


def _per_rollout(x: Tensor, n: int, key: str) -> Tensor:
    """Repeat each of the ``B`` context rows for its ``n // B`` contiguous rollouts."""
    B = x.shape[0]
    if B == n:
        return x
    if B == 0 or n % B != 0:
        raise ValueError(f"context[{key!r}] has {B} rows, which does not divide the {n} rollouts into groups")
    return x.repeat_interleave(n // B, dim=0)


def commanded_poses(context: Mapping[str, Any], n: int, like: Tensor) -> tuple[Tensor, Tensor]:
    """The commanded poses of the evaluated frames 1..T-1: ``(R (n, T-1, 3, 3), t (n, T-1, 3))``.

    The command is ``context["actions"]`` (what the world model was conditioned on, so counterfactual
    actions are scored against themselves); without actions, frames ``1:`` of ``context["R"]`` and
    ``context["t"]``. Returned on ``like``'s device and dtype. (``rlwg.data.regime_source.command_poses``
    is one sequence's poses of all ``T`` frames, frame 0 the identity, from its actions alone.)
    """
    if "actions" in context:
        actions = torch.as_tensor(context["actions"])
        if actions.ndim != 3 or actions.shape[-1] != 6:
            raise ValueError(f"context['actions'] must have shape (B, T-1, 6), got {tuple(actions.shape)}")
        R, t = actions_to_poses(_per_rollout(actions, n, "actions").to(like))  # (n, T-1, 3, 3), (n, T-1, 3)
        return R, t
    if "R" in context and "t" in context:
        R = _per_rollout(torch.as_tensor(context["R"]), n, "R").to(like)  # (n, T, 3, 3)
        t = _per_rollout(torch.as_tensor(context["t"]), n, "t").to(like)  # (n, T, 3)
        return R[:, 1:], t[:, 1:]
    raise ValueError(
        "context must hold the commanded 'actions' (B, T-1, 6), or poses 'R' (B, T, 3, 3) and 't' (B, T, 3)"
    )


class BuiltinReward:
    """What the built-in rewards share: a ``__repr__`` of the options they were built with (each option
    is an attribute of the same name) and ``higher_is_better``."""

    name: str
    higher_is_better = True

    def __repr__(self) -> str:
        options = ", ".join(f"{key}={value!r}" for key, value in vars(self).items())
        return f"{type(self).__name__}({options})"


class GeometryReward(BuiltinReward, ABC):
    """A reward read from the 3D evaluator's :class:`GeometryEstimate`: :meth:`score` is the formula,
    and a rollout the evaluator could not read (``geometry.valid`` False) scores NaN."""

    @abstractmethod
    def score(self, geometry: GeometryEstimate, context: Mapping[str, Any]) -> Tensor:
        """The reward of every rollout, ``(N,)``, from the evaluator's reading and the context."""

    def __call__(self, rollout: Rollout, context: Mapping[str, Any], evaluation: Evaluation) -> Tensor:
        geometry = _geometry(evaluation, self.name)
        r = self.score(geometry, context)  # (N,)
        return torch.where(geometry.valid.to(r.device), r, torch.full_like(r, float("nan")))  # (N,)


def evaluated_and_commanded(
    geometry: GeometryEstimate, context: Mapping[str, Any], who: str
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The evaluated and commanded poses of frames 1..T-1: ``R_est, t_est, R_cmd, t_cmd``, ``(N, T-1, 3, 3)``
    and ``(N, T-1, 3)``; a clear error when the evaluator read another number of frames."""
    R_est, t_est = geometry.R[:, 1:], geometry.t[:, 1:]  # (N, T-1, 3, 3), (N, T-1, 3)
    R_cmd, t_cmd = commanded_poses(context, t_est.shape[0], t_est)  # (N, T-1, 3, 3), (N, T-1, 3)
    if t_est.shape[1] != t_cmd.shape[1]:
        raise ValueError(
            f"the {who!r} reward compares {t_est.shape[1]} evaluated frames with {t_cmd.shape[1]} commanded; "
            "the evaluator must read all T frames (context frame included) and the context carry T-1 actions"
        )
    return R_est, t_est, R_cmd, t_cmd


@register_reward("trans")
class TranslationReward(GeometryReward):
    """``r_trans`` of the evaluated frames 1..T-1 against the command (paper 3.2 (1), eqs. 1-2).

    ``scale`` picks the alignment of the evaluator's translations: ``"evaluator"`` (default, the paper's
    choice: multiply by the estimate's ``metric_scale``, 1 when it is ``None``), ``"lstsq"`` or ``"none"``.
    """

    name = "trans"

    def __init__(self, scale: str = "evaluator") -> None:
        check_scale_mode(scale, "TranslationReward")
        self.scale = scale

    def score(self, geometry: GeometryEstimate, context: Mapping[str, Any]) -> Tensor:
        _, t_est, _, t_cmd = evaluated_and_commanded(geometry, context, self.name)
        return translation_reward(t_est, t_cmd, scale=self.scale, est_scale=geometry.metric_scale)  # (N,)


@register_reward("rot")
class RotationReward(GeometryReward):
    """``r_rot`` of the evaluated frames 1..T-1 against the command (paper 3.2 (2), eqs. 3-4)."""

    name = "rot"

    def score(self, geometry: GeometryEstimate, context: Mapping[str, Any]) -> Tensor:
        R_est, _, R_cmd, _ = evaluated_and_commanded(geometry, context, self.name)
        return rotation_reward(R_est, R_cmd)  # (N,)


@register_reward("dtri")
class DTRIReward(GeometryReward):
    """``r_dtr``: mean depth temporal reprojection inlier ratio over consecutive pairs (paper 3.2 (3),
    eqs. 5-7).

    Uses the evaluator's own depths, intrinsics and poses; pair ``(t, t+1)`` is carried by
    ``T_{t+1}^-1 T_t`` and the pairs include the context frame's ``(0, 1)``.
    """

    name = "dtri"

    def __init__(
        self,
        gamma: float = DTRI_DEFAULTS["gamma"],
        min_depth: float = DTRI_DEFAULTS["min_depth"],
        sampling: str = DTRI_DEFAULTS["sampling"],
    ) -> None:
        check_dtri_options(gamma, min_depth, sampling, "DTRIReward")
        self.gamma, self.min_depth, self.sampling = gamma, min_depth, sampling

    def score(self, geometry: GeometryEstimate, context: Mapping[str, Any]) -> Tensor:
        R_rel, t_rel = consecutive_relative_poses(geometry.R, geometry.t)  # (N, T-1, 3, 3), (N, T-1, 3)
        options = dict(gamma=self.gamma, min_depth=self.min_depth, sampling=self.sampling)
        return dtri_reward(geometry.depth, R_rel, t_rel, geometry.K, **options)  # (N,)


@register_reward("video")
class VideoQualityReward(BuiltinReward):
    """``r_v = alpha s_vis + beta s_mot`` from the video evaluator (paper 3.2 (4), eq. 9)."""

    name = "video"

    def __init__(self, alpha: float = 0.5, beta: float = 0.5) -> None:
        check_quality_weights(alpha, beta, "VideoQualityReward")
        self.alpha, self.beta = alpha, beta

    def __call__(self, rollout: Rollout, context: Mapping[str, Any], evaluation: Evaluation) -> Tensor:
        scores = getattr(evaluation, "video", None)
        if scores is None:
            raise ValueError("the 'video' reward needs evaluation.video (VideoScores from a video evaluator)")
        return video_quality_reward(scores.s_vis, scores.s_mot, self.alpha, self.beta)


class RewardSet:
    """An ordered selection of uniquely named rewards with their eq. 10 weights.

    Calling it scores ``N`` rollouts with every reward and returns ``{name: (N,)}`` oriented so higher
    is better (a reward with ``higher_is_better = False`` is negated), ready for ``group_advantages``.
    """

    def __init__(self, rewards: Sequence[Reward], weights: Sequence[float] | None = None) -> None:
        rewards = list(rewards)
        if not rewards:
            raise ValueError("a RewardSet needs at least one reward")
        for reward in rewards:
            if not isinstance(reward, Reward):
                raise TypeError(
                    f"{reward!r} is not a Reward: it needs `name`, `higher_is_better` and "
                    "__call__(rollout, context, evaluation) -> (N,)"
                )
        names = [reward.name for reward in rewards]
        if len(set(names)) != len(names):
            raise ValueError(f"reward names must be unique within one selection, got {names}")
        weights = [1.0] * len(rewards) if weights is None else [float(w) for w in weights]
        if len(weights) != len(rewards):
            raise ValueError(f"got {len(weights)} weights for {len(rewards)} rewards {names}")
        self.rewards = rewards
        self.weights = dict(zip(names, weights))

    @property
    def names(self) -> list[str]:
        return [reward.name for reward in self.rewards]

    def __len__(self) -> int:
        return len(self.rewards)

    def __iter__(self) -> Iterator[Reward]:
        return iter(self.rewards)

    def __getitem__(self, name: str) -> Reward:
        for reward in self.rewards:
            if reward.name == name:
                return reward
        raise KeyError(f"no reward named {name!r} in {self.names}")

    def __call__(
        self, rollout: Rollout, context: Mapping[str, Any], evaluation: Evaluation
    ) -> dict[str, Tensor]:
        return {name: self.score(name, rollout, context, evaluation) for name in self.names}

    def score(
        self, name: str, rollout: Rollout, context: Mapping[str, Any], evaluation: Evaluation
    ) -> Tensor:
        """The reward ``name`` of every rollout, ``(N,)``, pointed so that higher is better: the one place
        a reward's ``higher_is_better`` is read."""
        reward = self[name]
        n = rollout.video.shape[0]
        r = reward(rollout, context, evaluation)
        if not isinstance(r, Tensor) or tuple(r.shape) != (n,):
            got = tuple(r.shape) if isinstance(r, Tensor) else type(r).__name__
            raise ValueError(f"reward {reward.name!r} must return ({n},), one per rollout, not {got}")
        return r if reward.higher_is_better else -r

    def weighted_sum(self, scores: Mapping[str, Tensor]) -> Tensor:
        """``sum_k w_k r_k`` per rollout, ``(N,)``, of the oriented ``scores`` this set returned."""
        return torch.stack([scores[name] * self.weights[name] for name in scores], dim=-1).sum(-1)

    def __repr__(self) -> str:
        inner = ", ".join(f"{r!r} x {self.weights[r.name]:g}" for r in self.rewards)
        return f"RewardSet({inner})"


def _import_class(path: str) -> Callable[..., Reward]:
    module, _, attr = path.rpartition(".")
    if not module:
        raise ValueError(f"class_path must be a dotted path 'package.module.Class', got {path!r}")
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as err:
        raise ValueError(f"cannot import reward class_path {path!r}: {err}") from err


def _build_one(spec: str | Mapping[str, Any] | Reward) -> tuple[Reward, float]:
    if isinstance(spec, str):
        spec = {"name": spec}
    elif not isinstance(spec, Mapping):
        if isinstance(spec, Reward):
            return spec, 1.0
        raise TypeError(f"a reward spec is a name, a dict or a Reward object, got {type(spec).__name__}")
    spec = dict(spec)
    weight = float(spec.pop("weight", 1.0))
    init_args = dict(spec.pop("init_args", None) or {})
    if ("name" in spec) == ("class_path" in spec):
        raise ValueError(f"a reward spec needs one of 'name' (registered) or 'class_path', got {spec}")
    if "name" in spec:
        key = spec.pop("name")
        if key not in REWARDS:
            raise ValueError(f"unknown reward {key!r}; registered: {sorted(REWARDS)} (see @register_reward)")
        factory = REWARDS[key]
    else:
        factory = _import_class(spec.pop("class_path"))
    clash = set(spec) & set(init_args)
    if clash:
        raise ValueError(f"reward options {sorted(clash)} given both inline and in init_args")
    init_args.update(spec)
    try:
        reward = factory(**init_args)
    except TypeError as err:
        raise ValueError(f"bad options {init_args} for reward {factory!r}: {err}") from err
    return reward, weight


def build_rewards(specs: Sequence[str | Mapping[str, Any] | Reward]) -> RewardSet:
    """A :class:`RewardSet` from a config's list of rewards, e.g. ``["trans", "rot", "dtri", "video"]``.

    Each entry is a registered name, a :class:`Reward` object, or a dict with ``name`` (registered) or
    ``class_path`` (``"pkg.module.Class"``), an optional ``weight`` (default 1) and the reward's options
    either inline or under ``init_args``.
    """
    if isinstance(specs, (str, Mapping)):
        specs = [specs]
    built = [_build_one(spec) for spec in specs]
    return RewardSet([reward for reward, _ in built], [weight for _, weight in built])
