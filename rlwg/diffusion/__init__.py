"""Rectified-flow sampling of the world model with per-step Gaussian log-probs (paper 3.3)."""

from rlwg.diffusion.rollout import Trajectory, concat_trajectories, predict, recompute_transition, rollout
from rlwg.diffusion.schedule import (
    CPU_NUM_STEPS,
    DEFAULT_SHIFT,
    PAPER_NUM_STEPS,
    add_noise,
    timesteps,
    velocity_target,
)
from rlwg.diffusion.sde import (
    DEFAULT_ETA,
    DEFAULT_NOISE_FORM,
    NOISE_FORMS,
    StepOutput,
    ode_step,
    sde_sigma,
    sde_step,
    sde_transition,
    transition_log_prob,
)

__all__ = [
    "CPU_NUM_STEPS",
    "DEFAULT_ETA",
    "DEFAULT_NOISE_FORM",
    "DEFAULT_SHIFT",
    "NOISE_FORMS",
    "PAPER_NUM_STEPS",
    "StepOutput",
    "Trajectory",
    "add_noise",
    "concat_trajectories",
    "ode_step",
    "predict",
    "recompute_transition",
    "rollout",
    "sde_sigma",
    "sde_step",
    "sde_transition",
    "timesteps",
    "transition_log_prob",
    "velocity_target",
]
