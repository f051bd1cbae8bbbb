"""GRPOModule on a tiny world model written here (it follows the WorldModel protocol).

The toy world: a "video" of T = 2 frames of 1 x 1 pixels; frame 0 is the context, frame 1 is drawn
from a two-mode distribution (dark grey or light grey) by a small velocity MLP fitted here with
flow matching. The toy reward prefers the light mode, so its optimum is known: every rollout light.
"""

import copy

import lightning as L
import pytest
import torch
from grpo_testing import assert_fsdp2_matches_single_device, cpu_trainer, grpo_module
from torch import nn
from torch.utils.data import DataLoader, Dataset

from rlwg.diffusion import predict, sde_transition
from rlwg.models.autoencoder import PixelAutoencoder
from rlwg.rewards.advantage import source_advantages
from rlwg.rewards.registry import register_reward
from rlwg.seeds import Stream
from rlwg.training.grpo import GRPOModule

LIGHT, DARK = 0.8, 0.2


class ToyFlow(nn.Module):
    """A velocity MLP on the generated frame's 3 channels; the context frame's velocity is 0.

    Its hidden layers sit in ``blocks`` (a ModuleList), where FSDP2 and checkpointing wrap them.
    """

    prediction_type = "velocity"

    def __init__(self, hidden: int = 64) -> None:
        super().__init__()
        self.inp = nn.Linear(4, hidden)
        self.blocks = nn.ModuleList([nn.Sequential(nn.SiLU(), nn.Linear(hidden, hidden))])
        self.out = nn.Sequential(nn.SiLU(), nn.Linear(hidden, 3))

    def net(self, x):
        h = self.inp(x)  # (B, hidden)
        for block in self.blocks:
            h = block(h)  # (B, hidden)
        return self.out(h)  # (B, 3)

    def forward(self, x_t, sigma, context_latent, actions, *, action_mask=None):
        x1 = x_t[:, :, 1, 0, 0]  # (B, 3)
        v1 = self.net(torch.cat([x1, sigma[:, 1:2]], dim=1))  # (B, 3)
        out = torch.zeros_like(x_t)  # (B, 3, 2, 1, 1)
        out[:, :, 1, 0, 0] = v1
        return out

    def latent_shape(self, T, H, W):
        return (3, T, H, W)

    def trainable_modules(self):
        return [self]


@register_reward("toy_light", overwrite=True)
class LightReward:
    """Higher for a brighter generated frame: ``-(mean(frame 1) - LIGHT)^2``."""

    name = "toy_light"
    higher_is_better = True

    def __call__(self, rollout, context, evaluation):
        return -((rollout.video[:, 1].mean(dim=(1, 2, 3)) - LIGHT) ** 2)


@register_reward("toy_light_readable", overwrite=True)
class ReadableIfLight:
    """0 for a light generated frame, NaN (unreadable) for a dark one: no reward variance among the
    readable rollouts, so only readability itself can teach anything."""

    name = "toy_light_readable"
    higher_is_better = True

    def __call__(self, rollout, context, evaluation):
        light = rollout.video[:, 1].mean(dim=(1, 2, 3)) > 0.5
        return torch.where(light, 0.0, float("nan"))


class Contexts(Dataset):
    def __init__(self, n: int) -> None:
        self.n = n

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        return {
            "frames": torch.full((2, 3, 1, 1), 0.5),
            "actions": torch.zeros(1, 6),
            "index": i,
        }


def _fit_toy_flow(seed: int = 0, iters: int = 400) -> ToyFlow:
    g = torch.Generator().manual_seed(seed)
    model = ToyFlow()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(iters):
        light = torch.rand(256, 1, generator=g) < 0.5
        x0 = torch.where(light, LIGHT, DARK).expand(256, 3) * 2 - 1 + 0.03 * torch.randn(256, 3, generator=g)
        eps = torch.randn(256, 3, generator=g)
        t = torch.rand(256, 1, generator=g)
        xt = (1 - t) * x0 + t * eps
        v = model.net(torch.cat([xt, t], dim=1))  # (256, 3)
        loss = ((v - (eps - x0)) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model


@pytest.fixture(scope="module")
def toy_flow():
    torch.manual_seed(0)
    return _fit_toy_flow()


def _light_fraction(module: GRPOModule, n: int = 256) -> float:
    batch = {
        "frames": torch.full((1, 2, 3, 1, 1), 0.5),
        "actions": torch.zeros(1, 1, 6),
        "index": torch.tensor([0]),
    }
    traj = module.sample(batch, n, [12345])
    brightness = traj.video[:, 1].mean(dim=(1, 2, 3))  # (n,)
    return (brightness > 0.5).float().mean().item()


def _module(world_model, **overrides) -> GRPOModule:
    kwargs = dict(
        world_model=world_model,
        autoencoder=PixelAutoencoder(),
        geometry_evaluator=None,
        rewards=["toy_light"],
        group_size=8,
        sampler={"num_steps": 8, "eta": 1.0, "shift": 1.0},
        update={"kl_beta": 0.0, "lr": 0.002, "weight_decay": 0.0, "clip_range": 0.2, "max_grad_norm": 1.0},
    )
    return grpo_module(kwargs, **overrides)


def test_toy_task_reaches_the_preferred_mode(toy_flow):
    module = _module(copy.deepcopy(toy_flow))
    before = _light_fraction(module)
    assert 0.25 < before < 0.75, f"the fitted toy flow should be bimodal, light fraction {before}"
    cpu_trainer(40).fit(module, DataLoader(Contexts(64), batch_size=2))
    after = _light_fraction(module)
    assert after > 0.9 and after > before + 0.2, (before, after)


def test_unreadable_weight_teaches_the_policy_to_stay_readable(toy_flow):
    # docs/conventions.md's exclusion (weight 0): unreadable rollouts get no advantage, the readable ones
    # all score the same, so there is no gradient at all and the policy does not move
    excluded = _module(copy.deepcopy(toy_flow), rewards=["toy_light_readable"])
    before = _light_fraction(excluded)
    cpu_trainer(30).fit(excluded, DataLoader(Contexts(64), batch_size=2))
    assert _light_fraction(excluded) == before
    for p, q in zip(excluded.world_model.parameters(), toy_flow.parameters()):
        assert torch.equal(p, q)
    # readability as a reward term: the dark (unreadable) rollouts of mixed groups are pushed down
    scored = _module(
        copy.deepcopy(toy_flow), rewards=["toy_light_readable"], advantage={"unreadable_weight": 1.0}
    )
    cpu_trainer(30).fit(scored, DataLoader(Contexts(64), batch_size=2))
    after = _light_fraction(scored)
    assert after > 0.9 and after > before + 0.2, (before, after)


def test_first_update_has_ratio_one_and_zero_kl(toy_flow):
    module = _module(copy.deepcopy(toy_flow), update={"kl_beta": 0.1})
    batch = next(iter(DataLoader(Contexts(4), batch_size=2)))
    traj = module.sample(batch, 8, module.context_seeds(batch, 0, 0))
    from rlwg.diffusion import recompute_transition, transition_log_prob

    for k in range(3):
        rows = torch.arange(16)  # every rollout per forward, as the batched rollout and the update run it
        ks = torch.full((16,), k)
        mean, std = recompute_transition(module.world_model, traj, ks, rows)
        ref_mean, _ = recompute_transition(module.reference, traj, ks, rows)
        log_prob = transition_log_prob(traj.states[k + 1, rows], mean, std)
        assert torch.equal(torch.exp(log_prob - traj.log_probs[k, rows]), torch.ones(16))
        assert torch.equal(mean[:, :, 1:], ref_mean[:, :, 1:])


def _reference_gradient(model, traj, advantages, steps, *, clip_range, beta, ref_model, kl_form="transition"):
    """Eq. 11 + beta KL over every trained step in one float64 graph, the Gaussian written out by hand.

    ``kl_form="flow_grpo"``: the KL divides by ``2 sigma_t^2`` with ``sigma_t = eta sqrt(t / (1 - t))``
    (``1 - t_next`` at ``t = 1``), as Flow-GRPO's ``kl_loss``, instead of the transition's ``2 s^2``."""
    model = copy.deepcopy(model).double()
    ref_model = copy.deepcopy(ref_model).double()
    N, S_train = steps.shape
    total = 0.0
    for i in range(N):
        for j in range(S_train):
            k = int(steps[i, j])
            x_t = traj.states[k, i : i + 1].double()
            x_next = traj.states[k + 1, i : i + 1].double()
            t, t_next = traj.timesteps[k].double(), traj.timesteps[k + 1].double()
            ctx, act = traj.context_latent[i : i + 1].double(), traj.actions[i : i + 1].double()
            mean, std = sde_transition(predict(model, x_t, t, ctx, act), x_t, t, t_next, eta=traj.eta)
            with torch.no_grad():
                ref_mean, _ = sde_transition(
                    predict(ref_model, x_t, t, ctx, act), x_t, t, t_next, eta=traj.eta
                )
            d = (x_next - mean)[:, :, 1:]
            s = std[0]
            log_prob = (
                -(d**2) / (2 * s**2) - torch.log(s) - 0.5 * torch.log(torch.tensor(2 * torch.pi))
            ).mean()
            rho = torch.exp(log_prob - traj.log_probs[k, i].double())
            A = float(advantages[i])
            surrogate = -torch.minimum(rho * A, rho.clamp(1 - clip_range, 1 + clip_range) * A)
            if kl_form == "transition":
                kl_var = s**2
            else:
                one_minus = (1 - t) if float(t) < 1 else (1 - t_next)
                kl_var = traj.eta**2 * t / one_minus
            kl = (((mean - ref_mean)[:, :, 1:]) ** 2 / (2 * kl_var)).mean()
            total = total + (surrogate + beta * kl) / (N * S_train)
    total.backward()
    return [p.grad for p in model.parameters()]


@pytest.mark.parametrize(
    ("selection", "kl_form"), [("first", "transition"), ("random", "transition"), ("first", "flow_grpo")]
)
def test_accumulated_gradient_matches_whole_graph_reference(toy_flow, selection, kl_form):
    torch.manual_seed(0)
    policy = copy.deepcopy(toy_flow)
    module = _module(
        policy,
        update={
            "kl_beta": 0.5,
            "timestep_fraction": 0.6,
            "timestep_selection": selection,
            "kl_form": kl_form,
        },
        sampler={"num_steps": 5},
    )
    # move the policy away from the reference so that ratio != 1 and the KL is not zero
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
    batch = next(iter(DataLoader(Contexts(4), batch_size=2)))
    ref_traj_model = module.reference
    traj = module.sample(batch, 4, module.context_seeds(batch, 0, 0))
    # rollouts from the reference play the old policy, so ratios are away from 1 and some get clipped
    traj_old = copy.deepcopy(traj)
    with torch.no_grad():
        N = traj.video.shape[0]
        for k in range(5):
            from rlwg.diffusion import recompute_transition, transition_log_prob

            mean, std = recompute_transition(ref_traj_model, traj, torch.full((N,), k), torch.arange(N))

            traj_old.log_probs[k] = transition_log_prob(traj.states[k + 1], mean, std)
    advantages = torch.linspace(-1.5, 1.5, N)
    valid = torch.ones(N, dtype=torch.bool)
    gen = torch.Generator().manual_seed(3)
    from rlwg.training.grpo_loss import trained_steps

    steps = trained_steps(5, 0.6, N, selection=selection, generator=gen)
    module.world_model.zero_grad()
    diag = module.update_policy(traj_old, advantages, valid, steps, backward=torch.Tensor.backward)
    got = [p.grad.double() for p in module.world_model.parameters()]
    want = _reference_gradient(
        module.world_model,
        traj_old,
        advantages,
        steps,
        clip_range=module.options.update.clip_range,
        beta=0.5,
        ref_model=module.reference,
        kl_form=kl_form,
    )
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w, rtol=2e-4, atol=1e-7)
    assert diag["kl_ref"] > 0 and diag["ratio_mean"] != 1.0


def test_invalid_rollouts_contribute_no_gradient(toy_flow):
    module = _module(copy.deepcopy(toy_flow), update={"kl_beta": 0.5}, sampler={"num_steps": 4})
    batch = next(iter(DataLoader(Contexts(2), batch_size=1)))
    traj = module.sample(batch, 4, module.context_seeds(batch, 0, 0))
    from rlwg.training.grpo_loss import trained_steps

    steps = trained_steps(4, 0.6, 4)
    adv = torch.tensor([1.0, -1.0, 0.5, -0.5])
    with torch.no_grad():
        for p in module.world_model.parameters():
            p.add_(0.05 * torch.randn_like(p))

    def grads(valid):
        module.world_model.zero_grad()
        module.update_policy(traj, adv, valid, steps, backward=torch.Tensor.backward)
        return torch.cat([p.grad.flatten() for p in module.world_model.parameters()])

    all_valid = grads(torch.tensor([True, True, True, True]))
    two_invalid = grads(torch.tensor([True, False, True, False]))
    only_first = grads(torch.tensor([True, False, False, False]))
    only_third = grads(torch.tensor([False, False, True, False]))
    torch.testing.assert_close(two_invalid, only_first + only_third, rtol=1e-5, atol=1e-8)
    assert not torch.allclose(all_valid, two_invalid)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"group_size": 1}, "group_size"),
        ({"sampler": {"eta": 0.0}}, "eta"),
        ({"reference_device": "gpu"}, "reference_device"),
        ({"update": {"timestep_selection": "last"}}, "timestep_selection"),
        ({"update": {"inner_epochs": 0}}, "inner_epochs"),
        ({"advantage": {"unreadable_weight": -1.0}}, "unreadable_weight"),
        ({"sampler": {"noise_period": 0}}, "noise_period"),
        ({"sampler": {"num_steps": 0}}, "num_steps"),
        ({"update": {"timestep_fraction": 0.0}}, "timestep_fraction"),
        ({"update": {"timestep_fraction": 1.5}}, "timestep_fraction"),
        ({"sampler": {"noise_form": "cosine"}}, "noise_form"),
        ({"update": {"lr": -0.0001}}, "lr"),
        ({"update": {"lr": float("nan")}}, "lr"),
        ({"update": {"clip_range": 0.0}}, "clip_range"),
        ({"val_group_size": 0}, "val_group_size"),
        ({"update": {"kl_beta": float("inf")}}, "kl_beta"),
        ({"update": {"kl_form": "exact"}}, "kl_form"),
        ({"advantage": {"source": "shuffled"}}, "advantage.source"),
        ({"sampler": {"batch_size": 0}}, "sampler.batch_size"),
        ({"sampler": {"num_step": 10}}, "sampler has no option.*num_step.*num_steps"),
        ({"update": {"micro_batch_size": 0}}, "micro_batch_size"),
        ({"sampler": {"sde_steps": 0}}, "sampler.sde_steps"),
        ({"sampler": {"sde_steps": 3}, "update": {"timestep_selection": "random"}}, "may train ODE steps"),
        (
            {"sampler": {"num_steps": 10, "sde_steps": 2}, "update": {"timestep_fraction": 0.3}},
            "fewer than the 3 trained steps",
        ),
    ],
)
def test_bad_options_raise(toy_flow, kwargs, match):
    with pytest.raises(ValueError, match=match):
        _module(toy_flow, **kwargs)


class _RewardLog(L.Callback):
    def __init__(self):
        self.rewards = {}

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        self.rewards[trainer.global_step] = (
            float(trainer.callback_metrics["reward/sum/mean"]),
            batch["index"].tolist(),
        )


def test_noise_period_replays_the_first_iterations_noise(toy_flow):
    # lr 0: the policy stays the SFT one, so a replayed iteration must score exactly what it scored
    # before, and a fresh one (no period) must not
    def rewards(noise_period=None):
        module = _module(
            copy.deepcopy(toy_flow),
            group_size=4,
            update={"lr": 0.0},
            sampler={"num_steps": 4, "noise_period": noise_period},
        )
        log = _RewardLog()
        trainer = cpu_trainer(5, callbacks=[log])
        trainer.fit(module, DataLoader(Contexts(2), batch_size=2))  # the same two contexts every iteration
        return [log.rewards[k][0] for k in range(1, 6)]

    replayed = rewards(noise_period=3)
    assert replayed[3] == replayed[0] and replayed[4] == replayed[1]
    assert len(set(replayed[:3])) == 3
    fresh = rewards()
    assert fresh[:3] == replayed[:3] and fresh[3] != replayed[3]


def test_resume_repeats_the_uninterrupted_run_bitwise(toy_flow, tmp_path):
    from lightning.pytorch.callbacks import ModelCheckpoint

    from rlwg.data.loader import ResumableDataLoader

    def run(max_steps, ckpt_path=None, save=False):
        module = _module(
            copy.deepcopy(toy_flow), group_size=4, update={"kl_beta": 0.1}, sampler={"num_steps": 4}
        )
        log = _RewardLog()
        callbacks = [log]
        if save:
            callbacks.append(ModelCheckpoint(dirpath=tmp_path, every_n_train_steps=3, save_top_k=-1))
        trainer = L.Trainer(
            accelerator="cpu",
            max_steps=max_steps,
            logger=False,
            enable_progress_bar=False,
            enable_model_summary=False,
            callbacks=callbacks,
            default_root_dir=tmp_path,
        )
        # 5 contexts in batches of 2: the resumed run crosses an epoch boundary
        loader = ResumableDataLoader(Contexts(5), batch_size=2, shuffle=True, seed=7)
        trainer.fit(module, loader, ckpt_path=ckpt_path)
        return module, log.rewards

    full, full_log = run(6, save=True)
    ckpt = next(p for p in tmp_path.iterdir() if p.name.endswith("step=3.ckpt"))
    resumed, resumed_log = run(6, ckpt_path=str(ckpt))
    assert sorted(resumed_log) == [4, 5, 6]
    for step in (4, 5, 6):
        assert resumed_log[step] == full_log[step]
    for a, b in zip(full.world_model.parameters(), resumed.world_model.parameters()):
        assert torch.equal(a, b)
    for a, b in zip(full.reference.parameters(), resumed.reference.parameters()):
        assert torch.equal(a, b)


@pytest.mark.parametrize("activation_checkpointing", [False, True])
def test_fsdp2_one_process_matches_single_device(toy_flow, activation_checkpointing, monkeypatch):
    def fit(strategy):
        module = _module(
            copy.deepcopy(toy_flow),
            activation_checkpointing=activation_checkpointing,
            update={"kl_beta": 0.1},
            sampler={"num_steps": 4},
        )
        cpu_trainer(2, strategy=strategy).fit(module, DataLoader(Contexts(4), batch_size=2))
        return module

    assert_fsdp2_matches_single_device(fit, monkeypatch)


def test_batched_sampling_equals_one_call_per_context(toy_flow):
    batch = next(iter(DataLoader(Contexts(3), batch_size=3)))
    alone = _module(copy.deepcopy(toy_flow), sampler={"batch_size": 1})
    together = _module(copy.deepcopy(toy_flow))  # sampler.batch_size None: all contexts in one call
    seeds = alone.context_seeds(batch, 0, 5)
    a, b = alone.sample(batch, 8, seeds), together.sample(batch, 8, seeds)
    assert torch.equal(a.states[0], b.states[0])  # the same noise, drawn per context
    torch.testing.assert_close(a.states, b.states, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(a.log_probs, b.log_probs, atol=1e-5, rtol=1e-5)


def test_null_control_advantages_are_group_zscored_noise(toy_flow):
    module = _module(copy.deepcopy(toy_flow), group_size=4, sampler={"seed": 3})
    trained = torch.tensor([True] * 4 + [True, False, True, True])

    def random_advantages(iteration):
        seed = module.iteration_seed(Stream.NULL_ADVANTAGES, iteration)
        return source_advantages("random", torch.zeros(8), trained, 4, seed)

    a = random_advantages(7)
    assert torch.equal(a, random_advantages(7))  # seeded by (seed, iteration)
    assert not torch.equal(a, random_advantages(8))
    assert module.iteration_seed(Stream.NULL_ADVANTAGES, 7) != module.iteration_seed(Stream.TRAINED_STEPS, 7)
    assert a[5] == 0  # an untrained rollout gets none
    for group in (a[:4], a[[4, 6, 7]]):
        g = group.double()
        assert abs(g.mean()) < 1e-6 and abs(g.std(correction=0) - 1) < 1e-6


def test_null_control_ignores_the_rewards(toy_flow):
    """The update of the null control does not depend on the rewards; GRPO's does."""
    batch = next(iter(DataLoader(Contexts(2), batch_size=2)))

    def grad(source, negate_reward):
        module = _module(
            copy.deepcopy(toy_flow),
            advantage={"source": source},
            sampler={"num_steps": 4},
            update={"lr": 0.0},
        )
        if negate_reward:
            rewards = module.rewards
            module.rewards = lambda traj, b, ev: {k: -v for k, v in rewards(traj, b, ev).items()}
            module.rewards.weights = rewards.weights
        opt = module.configure_optimizers()
        module.grpo_iteration(batch, 0, opt, backward=lambda loss: loss.backward())
        return torch.cat([p.grad.flatten() for p in module.world_model.parameters() if p.grad is not None])

    torch.testing.assert_close(grad("random", False), grad("random", True))
    torch.testing.assert_close(grad("group", False), -grad("negated", False), rtol=1e-4, atol=1e-7)
    assert not torch.allclose(grad("group", False), grad("group", True))


def test_export_records_the_training_settings(toy_flow, tmp_path, monkeypatch):
    import rlwg.training.grpo as grpo_mod

    captured = {}
    monkeypatch.setattr(
        grpo_mod, "export_merged", lambda net, path, metadata: captured.update(metadata) or path
    )
    module = _module(
        copy.deepcopy(toy_flow),
        update={"kl_beta": 0.1, "kl_form": "flow_grpo"},
        advantage={"source": "random"},
    )
    module.export(tmp_path / "policy")
    t = captured["training"]
    assert t["kl_form"] == "flow_grpo" and t["kl_beta"] == 0.1 and t["advantage_source"] == "random"
    assert t["rewards"] == ["toy_light"] and t["group_size"] == 8 and t["seed"] == 0


def test_hyperparameters_hold_the_option_groups_as_plain_dicts(toy_flow):
    import dataclasses

    module = _module(copy.deepcopy(toy_flow), sampler={"num_steps": 3})
    for hparams in (module.hparams, module.hparams_initial):  # what checkpoints and loggers store
        assert hparams["sampler"] == dataclasses.asdict(module.options.sampler)
        assert hparams["sampler"]["num_steps"] == 3 and hparams["sampler"]["shift"] == 1.0
        assert isinstance(hparams["update"], dict) and isinstance(hparams["advantage"], dict)
    again = GRPOModule(
        **{**module.hparams, "world_model": copy.deepcopy(toy_flow), "geometry_evaluator": None}
    )
    assert again.options == module.options  # a checkpoint's dicts build the same options


def test_sampler_sde_steps_reaches_the_rollouts(toy_flow):
    """``sampler.sde_steps`` makes the module's rollouts stochastic at the first k steps only, and the
    trained steps (the first 60 % of 8 = 5) must lie among them."""
    module = _module(toy_flow, sampler={"num_steps": 8, "eta": 1.0, "shift": 1.0, "sde_steps": 5})
    batch = {
        "frames": torch.full((1, 2, 3, 1, 1), 0.5),
        "actions": torch.zeros(1, 1, 6),
        "index": torch.tensor([0]),
    }
    traj = module.sample(batch, 4, [7])
    assert (traj.stds[:5] > 0).all() and (traj.stds[5:] == 0).all()
    with pytest.raises(ValueError, match="fewer than the 5 trained steps"):
        _module(toy_flow, sampler={"num_steps": 8, "eta": 1.0, "shift": 1.0, "sde_steps": 4})


def test_trained_parameters_train_only_the_matching_ones(toy_flow):
    """update.trained_parameters freezes every other parameter: one iteration moves the matching ones and
    leaves the rest bit for bit; a gradient check against the all-parameter update on the same rollouts
    (same seeds): the trained parameters' gradients are the same."""
    batch = next(iter(DataLoader(Contexts(2), batch_size=2)))

    def step(pattern):
        module = _module(
            copy.deepcopy(toy_flow), sampler={"num_steps": 4}, update={"trained_parameters": pattern}
        )
        before = {n: p.detach().clone() for n, p in module.world_model.named_parameters()}
        opt = module.configure_optimizers()
        module.grpo_iteration(batch, 0, opt, backward=lambda loss: loss.backward())
        named = dict(module.world_model.named_parameters())
        return module, before, named

    module, before, after = step(r"blocks\.")
    assert {n for n, p in after.items() if p.requires_grad} == {"blocks.0.1.weight", "blocks.0.1.bias"}
    for name, p in after.items():
        moved = not torch.equal(p, before[name])
        assert moved == name.startswith("blocks."), name
    _, _, full = step(None)
    assert all(p.requires_grad for p in full.values())
    # the frozen parameters do not change the trained ones' gradient (max_grad_norm rescales both alike)
    g_sub = torch.cat([after[n].grad.flatten() for n in ("blocks.0.1.weight", "blocks.0.1.bias")])
    g_full = torch.cat([full[n].grad.flatten() for n in ("blocks.0.1.weight", "blocks.0.1.bias")])
    torch.testing.assert_close(g_sub, g_full, rtol=1e-5, atol=1e-8)


def test_trained_parameters_is_checked(toy_flow):
    from rlwg.training.lora import LoRAConfig

    with pytest.raises(
        ValueError, match=r"trained_parameters 'decoder\\\\\.' matches none of the world model's 6"
    ):
        _module(toy_flow, update={"trained_parameters": r"decoder\."})
    with pytest.raises(ValueError, match="update.trained_parameters with lora"):
        _module(
            toy_flow, update={"trained_parameters": "blocks"}, lora=LoRAConfig(rank=2, target_modules=["inp"])
        )


def test_leave_one_out_baseline_trains_on_its_advantages(toy_flow):
    """advantage.baseline 'leave_one_out': the iteration trains on rlwg.rewards.leave_one_out_advantages of
    its own scores, written out here by hand (batch z-scores, minus the mean of the group's others), and
    every rollout with a finite video is trained."""
    batch = next(iter(DataLoader(Contexts(2), batch_size=2)))
    module = _module(
        copy.deepcopy(toy_flow), sampler={"num_steps": 4}, advantage={"baseline": "leave_one_out"}
    )
    out = module.grpo_iteration(
        batch, 0, module.configure_optimizers(), backward=lambda loss: loss.backward()
    )
    r = out.scores["toy_light"].double()  # (16,) all readable
    z = (r - r.mean()) / r.std(correction=0)
    g = z.reshape(2, 8)
    expected = (g - (g.sum(1, keepdim=True) - g) / 7).reshape(16)
    torch.testing.assert_close(out.advantages.double(), expected, rtol=1e-5, atol=1e-6)
    assert out.trained.all()
    eq10 = _module(copy.deepcopy(toy_flow), sampler={"num_steps": 4})
    ref = eq10.grpo_iteration(batch, 0, eq10.configure_optimizers(), backward=lambda loss: loss.backward())
    torch.testing.assert_close(ref.scores["toy_light"], out.scores["toy_light"])  # the same rollouts
    assert not torch.allclose(ref.advantages.double(), expected, atol=1e-3)  # and another advantage
