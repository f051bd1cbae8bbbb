"""SFT and GRPO of the Cosmos world model through ``python -m rlwg.fit`` with ``configs/cosmos_tiny.yaml``.

Two iterations each, in-process. The clips are cut to 5 frames (4 actions) here so that the tiny Wan
VAE, slow on 2 CPU cores, keeps the tests short; the config itself runs 13 frames.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

pytest.importorskip("diffusers")

CONFIG = str(Path(__file__).resolve().parents[2] / "configs" / "cosmos_tiny.yaml")
SHORT = ["--data.init_args.num_frames=5", "--model.init_args.world_model.init_args.num_actions=4"]


def _moved(model: torch.nn.Module, reference: torch.nn.Module) -> bool:
    pairs = zip(model.parameters(), reference.parameters())
    return any(not torch.equal(p.detach().cpu(), q.detach().cpu()) for p, q in pairs)


def test_grpo_two_iterations_through_the_cli(tmp_path):
    pytest.importorskip("rlwg.training.grpo")
    from rlwg.fit import main
    from rlwg.models.cosmos import CosmosActionWorldModel

    cli = main(["--config", CONFIG, *SHORT, f"--trainer.default_root_dir={tmp_path}"])
    assert cli.trainer.global_step == 2
    policy = cli.model.world_model
    assert isinstance(policy, CosmosActionWorldModel)
    assert all(torch.isfinite(p).all() for p in policy.parameters())
    # The frozen reference is the model before post-training: the policy has moved away from it.
    assert _moved(policy.action_embedder, cli.model.reference.action_embedder)
    assert _moved(policy.transformer, cli.model.reference.transformer)


def test_sft_two_iterations_through_the_cli(tmp_path):
    """The same config with the SFT module swapped in (the world model and VAE init_args carry over)."""
    pytest.importorskip("rlwg.training.sft")
    from rlwg.fit import main
    from rlwg.models.cosmos import CosmosActionWorldModel, WanAutoencoder

    swap = ["--model=rlwg.training.SFTModule", "--model.init_args.validation.num_rollouts=1"]
    cli = main(["--config", CONFIG, *SHORT, *swap, f"--trainer.default_root_dir={tmp_path}"])
    assert cli.trainer.global_step == 2
    assert isinstance(cli.model.world_model, CosmosActionWorldModel)
    assert isinstance(cli.model.autoencoder, WanAutoencoder)
    assert all(torch.isfinite(p).all() for p in cli.model.world_model.parameters())
    # The EMA trails the trained weights: they differ only if the optimizer moved them.
    assert _moved(cli.model.world_model.transformer, cli.model.ema.module.transformer)
    assert _moved(cli.model.world_model.action_embedder, cli.model.ema.module.action_embedder)
