"""rlwg: GRPO post-training of action-conditioned video world models against verifiable geometric rewards.

The package follows one rollout through the method (GrndCtrl, section 3): ``data`` -> ``models``
(world model) -> ``diffusion`` (sampler, rollouts with log-probs) -> ``evaluators`` -> ``rewards``
(verifiable rewards, group advantage) -> ``training`` (SFT and GRPO LightningModules).
"""

__version__ = "0.1.0"
