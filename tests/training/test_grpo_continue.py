"""Continuing GRPO from an exported policy: ``reference_model`` and ``start_iteration``.

The continued run is compared with the uninterrupted run it continues (the reference), never with
itself: its iteration ``k`` must draw the contexts, rollout noise and trained steps of the
uninterrupted run's iteration ``k``, and its KL anchor must be the model before post-training.
"""

import copy

import lightning as L
import pytest
import torch
from safetensors.torch import load_file
from test_grpo_module import Contexts, ToyFlow, _module
from test_grpo_module import toy_flow as toy_flow  # noqa: F401  (the fitted toy world model fixture)
from torch.utils.data import DataLoader

from rlwg.data.loader import ResumableDataLoader
from rlwg.models import save_pretrained
from rlwg.models.action_dit import ActionDiT
from rlwg.models.autoencoder import PixelAutoencoder
from rlwg.training.grpo import GRPOModule


class _Record(L.Callback):
    """Per iteration (the global step at its start): the context indices, the stored trajectory, the
    trained steps and the logged KL to the reference."""

    def __init__(self, module: GRPOModule) -> None:
        self.rows: dict[int, dict] = {}
        sample, update = module.sample, module.update_policy

        def recording_sample(batch, group_size, seeds):
            traj = sample(batch, group_size, seeds)
            if module.training:  # not validation
                self.rows[module.global_step] = {
                    "index": batch["index"].tolist(),
                    "states": traj.states.clone(),  # (S+1, N, C, T', h, w)
                    "log_probs": traj.log_probs.clone(),  # (S, N)
                }
            return traj

        def recording_update(traj, advantages, valid, steps, backward=None):
            self.rows[module.global_step]["steps"] = steps.clone()  # (N, S_train)
            return update(traj, advantages, valid, steps, backward)

        module.sample, module.update_policy = recording_sample, recording_update

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        self.rows[trainer.global_step - 1]["kl_ref"] = float(trainer.callback_metrics["kl_ref"])


OPTIONS = dict(
    group_size=4,
    update={"kl_beta": 0.1, "timestep_selection": "random", "timestep_fraction": 0.5},
    sampler={"num_steps": 4},
)


def _fit(module: GRPOModule, iterations: int, loader=None) -> dict[int, dict]:
    record = _Record(module)
    trainer = L.Trainer(
        accelerator="cpu",
        max_steps=iterations,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[record],
    )
    # 5 contexts in batches of 2 (3 batches an epoch): iterations 2 and 3 straddle an epoch boundary
    loader = (
        loader if loader is not None else ResumableDataLoader(Contexts(5), batch_size=2, shuffle=True, seed=7)
    )
    trainer.fit(module, loader)
    return record.rows


def test_continued_run_draws_the_uninterrupted_runs_contexts_noise_and_steps(toy_flow):
    full = _fit(_module(copy.deepcopy(toy_flow), **OPTIONS), 4)  # iterations 0, 1, 2, 3
    first = _module(copy.deepcopy(toy_flow), **OPTIONS)
    _fit(first, 2)  # iterations 0, 1, then "exported"
    continued = _module(
        copy.deepcopy(first.world_model),
        reference_model=copy.deepcopy(toy_flow),
        start_iteration=2,
        **OPTIONS,
    )
    rows = _fit(continued, 2)  # iterations 2, 3
    assert sorted(rows) == [0, 1] and continued.iteration == 4
    for i in (0, 1):
        ref, got = full[2 + i], rows[i]
        assert got["index"] == ref["index"]  # the data order, across the epoch boundary
        assert torch.equal(got["steps"], ref["steps"])  # the random trained-step selection
        assert torch.equal(got["states"][0], ref["states"][0])  # the rollouts' initial noise
    # iteration 2 starts from the policy after iteration 1 with the same reference: identical rollouts,
    # old log-probs and KL to the SFT model (which is not zero: the reference is not the policy)
    assert torch.equal(rows[0]["states"], full[2]["states"])
    assert torch.equal(rows[0]["log_probs"], full[2]["log_probs"])
    assert rows[0]["kl_ref"] == full[2]["kl_ref"] > 0
    # the offset matters: a continuation without it replays iteration 0's contexts and noise
    restarted = _fit(
        _module(copy.deepcopy(first.world_model), reference_model=copy.deepcopy(toy_flow), **OPTIONS), 1
    )
    assert restarted[0]["index"] == full[0]["index"] != full[2]["index"]
    assert torch.equal(restarted[0]["states"][0], full[0]["states"][0])
    assert not torch.equal(restarted[0]["states"][0], full[2]["states"][0])


@pytest.mark.filterwarnings("ignore:start_iteration=3")
def test_noise_period_pairing_follows_the_uninterrupted_iteration(toy_flow):
    # the same two contexts every iteration; noise_period 2 pairs iteration 3 with iteration 1
    options = {**OPTIONS, "sampler": {**OPTIONS["sampler"], "noise_period": 2}}
    full = _fit(_module(copy.deepcopy(toy_flow), **options), 4, DataLoader(Contexts(2), batch_size=2))
    continued = _module(
        copy.deepcopy(toy_flow), reference_model=copy.deepcopy(toy_flow), start_iteration=3, **options
    )
    rows = _fit(continued, 1, DataLoader(Contexts(2), batch_size=2))
    assert torch.equal(rows[0]["states"][0], full[3]["states"][0])
    assert torch.equal(rows[0]["steps"], full[3]["steps"])
    assert not torch.equal(rows[0]["states"][0], full[0]["states"][0])  # not iteration 0's noise


def test_plain_loader_warns_that_contexts_restart(toy_flow):
    module = _module(
        copy.deepcopy(toy_flow), reference_model=copy.deepcopy(toy_flow), start_iteration=5, **OPTIONS
    )
    with pytest.warns(UserWarning, match="contexts restart at the first batch"):
        _fit(module, 1, DataLoader(Contexts(2), batch_size=2))


def _tiny_dit(seed: int, dim: int = 16) -> ActionDiT:
    torch.manual_seed(seed)
    return ActionDiT(patch_size=8, dim=dim, depth=1, heads=2, adaln_rank=4)


def _dit_module(policy, **kw) -> GRPOModule:
    return GRPOModule(
        world_model=policy,
        autoencoder=PixelAutoencoder(),
        geometry_evaluator=None,
        rewards=["toy_light"],
        group_size=2,
        **kw,
        sampler={"num_steps": 2},
    )


def test_reference_model_is_loaded_from_its_own_file(tmp_path):
    save_pretrained(_tiny_dit(1), tmp_path / "policy")  # fp16 files, as the grounding script exports
    save_pretrained(_tiny_dit(2), tmp_path / "sft")
    module = _dit_module(
        str(tmp_path / "policy.safetensors"),
        reference_model=str(tmp_path / "sft.safetensors"),
        start_iteration=7,
    )
    policy_file = load_file(str(tmp_path / "policy.safetensors"))
    sft_file = load_file(str(tmp_path / "sft.safetensors"))
    reference, policy = module.reference.state_dict(), module.world_model.state_dict()
    assert set(reference) == set(sft_file)
    for key, value in sft_file.items():
        assert torch.equal(reference[key], value.float()), key
        assert torch.equal(policy[key], policy_file[key].float()), key
    assert any(not torch.equal(sft_file[k], policy_file[k]) for k in sft_file)
    # the reference is frozen and not trained
    assert not any(p.requires_grad for p in module.reference.parameters())
    trained = {id(p) for p in module.policy_parameters()}
    assert trained and not any(id(p) in trained for p in module.reference.parameters())
    # the export records where the run came from and the iterations since the SFT model
    import json

    module.export(tmp_path / "out")
    meta = json.loads((tmp_path / "out.json").read_text())
    assert meta["reference"] == str(tmp_path / "sft.safetensors")
    assert meta["source"] == str(tmp_path / "policy.safetensors")
    assert meta["start_iteration"] == 7 and meta["iterations"] == 7


def test_default_reference_is_a_copy_of_the_given_policy(tmp_path):
    save_pretrained(_tiny_dit(1), tmp_path / "policy")
    module = _dit_module(str(tmp_path / "policy.safetensors"))
    for key, value in load_file(str(tmp_path / "policy.safetensors")).items():
        assert torch.equal(module.reference.state_dict()[key], value.float()), key


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"start_iteration": -1}, "start_iteration"),
        ({"start_iteration": 1.5}, "start_iteration"),
        ({"start_iteration": True}, "start_iteration"),
        ({"reference_model": "REF", "update": {"kl_beta": 0.0}}, "kl_beta"),
        ({"reference_model": "REF", "lora": {"rank": 4}}, "lora"),
        ({"reference_model": "WIDER"}, "config differs.*dim"),
        ({"reference_model": "TOY"}, "ToyFlow.*architecture"),
    ],
)
def test_bad_values_raise(tmp_path, kwargs, match):
    save_pretrained(_tiny_dit(1), tmp_path / "policy")
    save_pretrained(_tiny_dit(2), tmp_path / "ref")
    save_pretrained(_tiny_dit(3, dim=32), tmp_path / "wider")
    names = {
        "REF": str(tmp_path / "ref.safetensors"),
        "WIDER": str(tmp_path / "wider.safetensors"),
        "TOY": ToyFlow(),
    }
    if "reference_model" in kwargs:
        kwargs = {**kwargs, "reference_model": names[kwargs["reference_model"]]}
    with pytest.raises(ValueError, match=match):
        _dit_module(str(tmp_path / "policy.safetensors"), **kwargs)


def test_reference_with_other_parameter_shapes_raises(toy_flow):
    with pytest.raises(ValueError, match="parameters differ from the policy's"):
        _module(copy.deepcopy(toy_flow), reference_model=ToyFlow(hidden=32), update={"kl_beta": 0.1})
    with pytest.raises(FileNotFoundError, match="no pretrained world model"):
        _module(copy.deepcopy(toy_flow), reference_model="no/such/model.safetensors", update={"kl_beta": 0.1})
