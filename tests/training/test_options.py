"""The training stages' options (``rlwg.options``' pattern): every field of every option group refuses a bad
value with a line naming it, a module names it as its argument's field, a checkpoint's plain dicts build the
same options, and a checkpoint written with the old flat names is refused when they differ."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from rlwg.models import ActionDiT
from rlwg.options import OptionsError
from rlwg.training.evaluator import Augment, ClipSupplyOptions, EvaluatorModule, GeometryLossOptions
from rlwg.training.grpo_options import AdvantageOptions, SamplerOptions, UpdateOptions
from rlwg.training.options import AdamWOptions, LRScheduleOptions
from rlwg.training.sft import FlowMatchingLoss, SFTModule, ValidationOptions

NAN, INF = float("nan"), math.inf
ADAMW = {
    "lr": (-1e-4, "must be a finite number >= 0, got -0.0001"),
    "weight_decay": (-0.1, "must be a finite number >= 0, got -0.1"),
    "betas": ((0.9, 1.0), "must be two numbers in [0, 1), got (0.9, 1.0)"),
    "eps": (0.0, "must be a finite number > 0, got 0.0"),
}
# one bad value per field of every group, and the rest of the line that names it
BAD = {
    AdamWOptions: ADAMW,
    LRScheduleOptions: {
        "kind": ("linear", "must be one of ('constant', 'cosine'), got 'linear'"),
        "warmup_steps": (1.5, "must be an integer >= 0, got 1.5"),
        "seconds": (INF, "must be a finite number > 0, got inf"),
        "steps": (0, "must be an integer >= 1, got 0"),
        "min_lr_ratio": (1.5, "must be a finite number >= 0 and <= 1, got 1.5"),
    },
    FlowMatchingLoss: {
        "weighting": ("l2", "must be one of ('edm', 'uniform'), got 'l2'"),
        "loss_scale": (0.0, "must be a finite number > 0, got 0.0"),
        "sigma_data": (-1.0, "must be a finite number > 0, got -1.0"),
        "p_mean": (NAN, "must be a finite number, got nan"),
        "p_std": (0.0, "must be a finite number > 0, got 0.0"),
        "shift": (-2.0, "must be a finite number > 0, got -2.0"),
        "action_dropout": (1.0, "must be a finite number >= 0 and < 1, got 1.0"),
    },
    ValidationOptions: {
        "num_rollouts": (-1, "must be an integer >= 0, got -1"),
        "num_steps": (0, "must be an integer >= 1, got 0"),
        "shift": (0.0, "must be a finite number > 0, got 0.0"),
        "cfg_scale": (INF, "must be a finite number, got inf"),
    },
    GeometryLossOptions: {
        **{w: (-1.0, "must be a finite number >= 0, got -1.0") for w in ("w_depth", "w_rot", "w_trans")},
        **{w: (NAN, "must be a finite number >= 0, got nan") for w in ("w_rel", "w_clip_scale")},
        **{w: (-2.0, "must be a finite number >= 0, got -2.0") for w in ("w_frame_scale", "w_temporal")},
        "depth_form": ("l2", "must be one of ('l1', 'split'), got 'l2'"),
    },
    Augment: {
        **{k: (1.5, "must be a finite number >= 0 and <= 1, got 1.5") for k in ("mirror_p", "p", "jpeg_p")},
        **{k: (-0.1, "must be a finite number >= 0, got -0.1") for k in ("blur_sigma", "noise_sigma")},
        **{
            k: (2.0, "must be a finite number >= 0 and <= 1, got 2.0")
            for k in ("brightness", "contrast", "saturation", "gamma")
        },
        "jpeg_quality": ((90, 30), "must be two integers 1 <= low <= high <= 100, got (90, 30)"),
    },
    ClipSupplyOptions: {
        **{
            k: (-1, "must be an integer >= 0, got -1") for k in ("replay_size", "replay_batch", "batch_total")
        },
        **{k: (0.5, "must be an integer >= 0, got 0.5") for k in ("render_threads", "render_builders")},
        **{k: (0, "must be an integer >= 1, got 0") for k in ("render_per_step", "render_queue")},
    },
    SamplerOptions: {
        "num_steps": (0, "must be an integer >= 1, got 0"),
        "eta": (0.0, "must lie in (0, 1], got 0.0: GRPO needs a stochastic sampler"),
        "shift": (-3.0, "must be a finite number > 0, got -3.0"),
        "noise_form": ("cosine", "must be one of ('flow_grpo', 'constant'), got 'cosine'"),
        "cfg_scale": (-1.0, "must be a finite number >= 0, got -1.0"),
        "same_noise": ("yes", None),  # a flag: any truth value is one
        "seed": (-1, "must be an integer >= 0, got -1"),
        "noise_period": (0, "must be an integer >= 1, got 0"),
        "batch_size": (0, "must be an integer >= 1, got 0"),
        "sde_steps": (36, "must be an integer >= 1 and <= 35, got 36"),
    },
    AdvantageOptions: {
        "source": ("shuffled", "must be one of ('group', 'random', 'negated'), got 'shuffled'"),
        "unreadable_weight": (-1.0, "must be a finite number >= 0, got -1.0"),
        "clip_max": (0.0, "must be a finite number > 0, got 0.0"),
        "baseline": ("median", "must be one of ('group', 'leave_one_out'), got 'median'"),
    },
    UpdateOptions: {
        **ADAMW,
        "timestep_fraction": (0.0, "must be a finite number > 0 and <= 1, got 0.0"),
        "timestep_selection": ("last", "must be one of ('first', 'random'), got 'last'"),
        "inner_epochs": (0, "must be an integer >= 1, got 0"),
        "clip_range": (0.0, "must be a finite number > 0, got 0.0"),
        "kl_beta": (INF, "must be a finite number >= 0, got inf"),
        "kl_form": ("exact", "must be one of ('transition', 'flow_grpo'), got 'exact'"),
        "max_grad_norm": (0.0, "must be a finite number > 0, got 0.0"),
        "micro_batch_size": (0, "must be an integer >= 1, got 0"),
        "trained_parameters": ("blocks(", "is not a regular expression (missing ), unterminated subpattern"),
    },
}
CASES = [(cls, field, *bad) for cls, table in BAD.items() for field, bad in table.items()]


def test_every_field_of_every_group_has_a_case():
    for cls, table in BAD.items():
        assert set(table) == {f.name for f in dataclasses.fields(cls)}, cls.__name__


@pytest.mark.parametrize(
    ("cls", "field", "value", "why"), CASES, ids=[f"{c.__name__}.{f}" for c, f, *_ in CASES]
)
def test_a_bad_field_is_refused_with_a_line_naming_it(cls, field, value, why):
    if why is None:
        cls(**{field: value})
        return
    with pytest.raises(OptionsError) as err:
        cls(**{field: value})
    assert str(err.value).startswith(f"{cls.__name__}: {field} {why}")
    assert set(err.value.problems) == {field}


def test_every_bad_field_of_a_group_is_listed_at_once():
    with pytest.raises(OptionsError) as err:
        AdamWOptions(lr=NAN, eps=-1.0)
    assert str(err.value).splitlines() == [
        "AdamWOptions: 2 bad options:",
        "  lr must be a finite number >= 0, got nan",
        "  eps must be a finite number > 0, got -1.0",
    ]


def test_the_leave_one_out_baseline_refuses_an_unreadable_weight():
    with pytest.raises(OptionsError) as err:
        AdvantageOptions(baseline="leave_one_out", unreadable_weight=2.0)
    assert str(err.value).startswith(
        "AdvantageOptions: unreadable_weight must be 0 with baseline 'leave_one_out'"
    )
    AdvantageOptions(baseline="leave_one_out", unreadable_weight=0.0)


def test_what_ties_fields_together_is_checked_once_the_fields_are_good():
    with pytest.raises(OptionsError, match="kind is 'constant', but seconds / steps set the horizon"):
        LRScheduleOptions(seconds=60.0)
    assert LRScheduleOptions(kind="cosine", seconds=60.0).seconds == 60.0
    with pytest.raises(OptionsError, match="replay_size must be > 0 when replay_batch or batch_total"):
        ClipSupplyOptions(replay_batch=4)
    assert ClipSupplyOptions(replay_size=8, replay_batch=4).replay_batch == 4


def test_lists_become_tuples_and_as_dict_gives_plain_values():
    options = AdamWOptions(betas=[0.8, 0.9])
    assert options.betas == (0.8, 0.9) and options.as_dict()["betas"] == [0.8, 0.9]
    assert Augment(jpeg_quality=[40, 80]).jpeg_quality == (40, 80)
    assert UpdateOptions(betas=[0.5, 0.6]) == UpdateOptions(betas=(0.5, 0.6))


def _sft(**kwargs) -> SFTModule:
    torch.manual_seed(0)
    return SFTModule(ActionDiT(patch_size=4, dim=16, depth=1, heads=2), ema_decay=None, **kwargs)


def _evaluator(**kwargs) -> EvaluatorModule:
    net = {"dim": 16, "depth": 1, "heads": 2, "widths": [8, 8, 8], "image_size": 16}
    return EvaluatorModule(net=net, **kwargs)


def test_a_module_names_the_bad_field_as_its_argument_and_refuses_unknown_ones():
    with pytest.raises(OptionsError, match=r"^SFTModule: validation.shift must be a finite number > 0"):
        _sft(validation={"shift": 0.0})
    with pytest.raises(ValueError, match=r"^SFTModule: optimizer has no option\(s\) 'learning_rate'; its"):
        _sft(optimizer={"learning_rate": 1e-3})
    with pytest.raises(
        TypeError, match="schedule must be a LRScheduleOptions or a dict of its fields, got int"
    ):
        _sft(schedule=3)
    with pytest.raises(OptionsError, match=r"^EvaluatorModule: clips.render_queue must be an integer >= 1"):
        _evaluator(clips={"render_queue": 0})
    with pytest.raises(OptionsError, match=r"^EvaluatorModule: print_every must be an integer >= 0, got -5"):
        _evaluator(print_every=-5)


def test_the_evaluators_defaults_are_its_own():
    """The evaluator's AdamW and schedule differ from SFT's (lr 1e-3, decay 0.05, a cosine after 300 warm-up
    steps to 2 % of lr); a group given in part keeps the evaluator's other defaults."""
    o = _evaluator().options
    assert (o.optimizer.lr, o.optimizer.weight_decay, o.optimizer.betas) == (1e-3, 0.05, (0.9, 0.99))
    assert (o.schedule.kind, o.schedule.warmup_steps, o.schedule.min_lr_ratio) == ("cosine", 300, 0.02)
    assert _sft().options.optimizer == AdamWOptions(lr=1e-4, weight_decay=0.1, betas=(0.9, 0.99), eps=1e-8)
    o = _evaluator(optimizer={"lr": 5e-4}, schedule={"seconds": 60.0}).options
    assert (o.optimizer.lr, o.optimizer.weight_decay) == (5e-4, 0.05)
    assert (o.schedule.kind, o.schedule.warmup_steps, o.schedule.seconds) == ("cosine", 300, 60.0)
    from rlwg.fit import build_cli

    cli = build_cli(
        ["--config", "evaluator", "--trainer.accelerator", "cpu", "--model.init_args.optimizer.lr", "5e-4"]
    )
    o = cli.model.options
    assert (o.optimizer.lr, o.optimizer.weight_decay, o.schedule.kind, o.schedule.seconds) == (
        5e-4,
        0.05,
        "cosine",
        455,
    )
    assert o.loss.depth_form == "split" and o.clips.batch_total <= 112 and o.augment == Augment()


@pytest.mark.parametrize("build", [_sft, _evaluator], ids=["sft", "evaluator"])
def test_hparams_hold_the_groups_as_plain_dicts_that_build_the_same_options(build):
    module = build(optimizer={"lr": 3e-4, "betas": (0.8, 0.9)}, schedule={"kind": "cosine", "steps": 7})
    for hparams in (module.hparams, module.hparams_initial):  # what checkpoints and loggers store
        assert hparams["optimizer"] == {"lr": 3e-4, "weight_decay": hparams["optimizer"]["weight_decay"],
                                        "betas": [0.8, 0.9], "eps": 1e-8}  # fmt: skip
        assert hparams["schedule"]["steps"] == 7
        assert all(isinstance(hparams[f.name], dict) for f in dataclasses.fields(module.options))
    rebuilt = type(module)(**{k: v for k, v in module.hparams.items() if k not in ("world_model",)})
    assert rebuilt.options == module.options


def test_a_checkpoint_with_differing_flat_hparams_is_refused_by_name(tmp_path):
    module = _sft(loss={"sigma_data": 0.5})
    state = {"state_dict": module.state_dict(), "pytorch-lightning_version": "2.6.0"}
    # written before the options were grouped: flat names; the same values pass, other ones are named
    same = {**state, "hyper_parameters": {"lr": 1e-4, "sigma_data": 0.5, "val_num_steps": 10}}
    module.on_load_checkpoint(same)
    old = {
        **state,
        "hyper_parameters": {"lr": 3e-4, "sigma_data": 1.0, "val_num_steps": 10, "ema_decay": None},
    }
    with pytest.raises(ValueError) as err:
        module.on_load_checkpoint(old)
    message = str(err.value)
    assert "lr (now optimizer.lr), sigma_data (now loss.sigma_data) differ" in message
    assert "optimizer={'lr': 0.0003}, loss={'sigma_data': 1.0}" in message
    # Lightning's own loader drops unknown hparams silently; the module refuses them instead
    path = tmp_path / "old.ckpt"
    torch.save(old, path)
    with pytest.raises(ValueError, match=r"written before its options were grouped.*lr \(now optimizer.lr\)"):
        SFTModule.load_from_checkpoint(path, world_model=ActionDiT(patch_size=4, dim=16, depth=1, heads=2))
    ev = _evaluator()
    with pytest.raises(ValueError, match=r"depth_loss \(now loss.depth_form\) differ"):
        ev.on_load_checkpoint({"hyper_parameters": {"depth_loss": "split", "lr": 1e-3}})


def test_evaluator_inference_reaches_the_evaluator_and_is_checked_by_its_group():
    """GRPOModule(evaluator_inference=...) configures TinyGeometryNet's inference, checked by its own
    option group (a bad field named as the module's argument); an evaluator without configure_inference
    is refused."""
    import torch

    from rlwg.evaluators.tiny_geometry import TinyGeometryNet
    from rlwg.models import ActionDiT_CPU
    from rlwg.options import OptionsError
    from rlwg.training.grpo import GRPOModule

    def module(evaluator, inference):
        wm = ActionDiT_CPU(dim=32, depth=1, heads=2, adaln_rank=8, patch_size=8)
        kw = dict(rewards=["trans"], group_size=2, update={"kl_beta": 0.0})
        return GRPOModule(world_model=wm, geometry_evaluator=evaluator, evaluator_inference=inference, **kw)

    net = TinyGeometryNet(dim=32, depth=2, heads=2, widths=(8, 16, 32), image_size=32).eval()
    m = module(net, {"channels_last": True, "precision": "fp32"})
    assert m.geometry_evaluator.inference.channels_last and m.geometry_evaluator.inference.precision == "fp32"
    assert m.geometry_evaluator.encoder.s1[0].weight.is_contiguous(memory_format=torch.channels_last)
    assert m.hparams.evaluator_inference == {"channels_last": True, "precision": "fp32"}
    with pytest.raises(OptionsError, match=r"GRPOModule: evaluator_inference\.precision must be one of"):
        module(net, {"precision": "fp16"})
    with pytest.raises(ValueError, match="has no option.*'channel_last'"):
        module(net, {"channel_last": True})
    from rlwg.evaluators.oracle import OracleGeometryEvaluator

    with pytest.raises(
        ValueError, match="evaluator_inference is set, but Oracle.* has no configure_inference"
    ):
        module(OracleGeometryEvaluator(), {"compile_refine": True})
