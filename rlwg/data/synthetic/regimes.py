"""Evaluation regimes of the paper (section 4, "Evaluation Regimes") for the synthetic world, and the
function that turns ``(regime, split, index)`` into one sequence sample.

- ``seen``: the training scene families with the training action distribution (robot, mostly
  gentle left turns).
- ``counterfactual``: the seen regime's scenes and start frames with counterfactual actions (by
  default the exact mirror); the video is the true render along the counterfactual trajectory.
- ``unseen``: held-out scene families (other layouts, palettes, textures) and another motion style
  (walking with stronger bob and sway, S-curves biased to the right).

Seeds: each (scene group, split) owns a block of :data:`SEED_BLOCK` scene seeds, so train, val and
eval sets never share a scene and every index always gives the same sequence.
"""

from dataclasses import dataclass

import torch

from rlwg.data.counterfactual import counterfactual_transform
from rlwg.data.synthetic.options import RenderOptions
from rlwg.data.synthetic.render import render
from rlwg.data.synthetic.scene import SEEN_FAMILIES, UNSEEN_FAMILIES, Scene
from rlwg.data.synthetic.trajectory import MOTION_STYLES, sample_trajectory
from rlwg.geometry import actions_to_poses

SPLITS = ("train", "val", "eval")
SEED_BLOCK = 1_000_000


@dataclass(frozen=True)
class Regime:
    name: str
    families: tuple[str, ...]
    motion: str
    seed_group: int  # regimes sharing a group share their scenes (counterfactual reuses seen)
    counterfactual: str | None = None


REGIMES = {
    "seen": Regime("seen", SEEN_FAMILIES, "robot", seed_group=0),
    "counterfactual": Regime("counterfactual", SEEN_FAMILIES, "robot", seed_group=0, counterfactual="mirror"),
    "unseen": Regime("unseen", UNSEEN_FAMILIES, "walk", seed_group=1),
}


def get_regime(name: str) -> Regime:
    if name not in REGIMES:
        raise ValueError(f"unknown regime {name!r}; choose one of {tuple(REGIMES)}")
    return REGIMES[name]


def scene_seed(regime: str, split: str, index: int) -> int:
    """The scene (and trajectory) seed of sample ``index`` of ``split`` in ``regime``."""
    group = get_regime(regime).seed_group
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose one of {SPLITS}")
    if not 0 <= index < SEED_BLOCK:
        raise ValueError(f"index must be in [0, {SEED_BLOCK}), got {index}")
    return (group * len(SPLITS) + SPLITS.index(split) + 1) * SEED_BLOCK + index


@dataclass(frozen=True)
class SequenceSpec:
    """Everything that defines one sequence before rendering."""

    scene: Scene
    R: torch.Tensor  # (T, 3, 3)
    t: torch.Tensor  # (T, 3)
    actions: torch.Tensor  # (T-1, 6)
    seed: int


def build_sequence(
    regime: str,
    split: str,
    index: int,
    options: RenderOptions | None = None,
    *,
    counterfactual: str | None = None,
    **overrides,
) -> SequenceSpec:
    """Scene, poses and actions of sample ``index`` of ``split`` in ``regime``: ``options.num_frames``
    frames at ``options.fps`` (``overrides``: fields of ``options`` to replace, e.g. ``num_frames=5``).

    ``counterfactual`` overrides the regime's counterfactual (a key of ``COUNTERFACTUALS``).
    """
    options = RenderOptions.of(options, **overrides)
    spec = get_regime(regime)
    seed = scene_seed(regime, split, index)
    cf = counterfactual if counterfactual is not None else spec.counterfactual
    transform = None if cf is None else counterfactual_transform(cf)
    traj = sample_trajectory(
        MOTION_STYLES[spec.motion], seed, options.num_frames, options.fps, speed_scale=options.speed_scale
    )
    actions = traj.actions if transform is None else transform(traj.actions)
    R, t = actions_to_poses(torch.cat([torch.zeros(1, 6), actions]))  # (T, 3, 3), (T, 3)
    # Keep the scene clear of the path and of its mirror, so every counterfactual of it is collision-free.
    path = torch.cat([traj.ground_path, traj.ground_path * torch.tensor([-1.0, 1.0])])
    family = spec.families[seed % len(spec.families)]
    scene = Scene.sample(seed, family, camera_height=traj.camera_height, keep_clear=path)
    return SequenceSpec(scene=scene, R=R, t=t, actions=actions, seed=seed)


def sample_sequence(
    regime: str,
    split: str,
    index: int,
    options: RenderOptions | None = None,
    *,
    counterfactual: str | None = None,
    device: str | torch.device = "cpu",
    context_only: bool = False,
    **overrides,
) -> dict:
    """One sequence sample (the dict of ARCHITECTURE.md) filmed with ``options`` (``overrides``: fields
    to replace, e.g. ``height=32``), rendered on ``device`` and returned on CPU.

    ``context_only``: render frame 0 alone (``frames (1, 3, H, W)``, ``depth (1, H, W)``), what GRPO
    reads of a context; poses and actions still cover all ``num_frames``.
    """
    options = RenderOptions.of(options, **overrides)
    seq = build_sequence(regime, split, index, options, counterfactual=counterfactual)
    K = options.intrinsics()
    shown = slice(0, 1) if context_only else slice(None)
    R, t = seq.R[shown].to(device), seq.t[shown].to(device)  # (T, 3, 3), (T, 3); T = 1 if context_only
    frames, depth = render(seq.scene, R, t, K.to(device), options.height, options.width, ssaa=options.ssaa)
    return {
        "frames": frames.cpu(),  # (T, 3, H, W)
        "depth": depth.cpu(),  # (T, H, W)
        "R": seq.R,  # (T, 3, 3)
        "t": seq.t,  # (T, 3)
        "K": K,  # (3, 3)
        "actions": seq.actions,  # (T-1, 6)
        "index": index,
        "scene_seed": seq.seed,
        "regime": regime,
    }
