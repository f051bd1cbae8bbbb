"""Non-finite or impossible values, wrong types and mixed devices: each refused where it enters, with a
message naming the argument; and one meaning of "no evidence" (NaN) across the DTRI metric and rewards."""

import math

import numpy as np
import pytest
import torch
from _references import intrinsics, random_pairs

from rlwg.metrics import DTRI, RotationError, TranslationError
from rlwg.metrics.functional import dtri, translation_error
from rlwg.ops import dtri_counts, gaussian_logprob, so3_geodesic
from rlwg.rewards import dtri_pair_ratios, dtri_reward, group_advantages, translation_reward

# ------------------------------------------------------------------------------------------------ ops


def _dtri_args():
    d_src, d_tgt, R, t, K = random_pairs(2, seed=0)
    return {"depth_src": d_src, "depth_tgt": d_tgt, "R": R, "t": t, "K_src": K, "K_tgt": K}


@pytest.mark.parametrize("name", ["depth_src", "depth_tgt", "R", "t", "K_src", "K_tgt"])
def test_dtri_counts_names_a_numpy_argument(name):
    args = _dtri_args()
    args[name] = args[name].numpy()
    with pytest.raises(TypeError, match=f"dtri_counts: {name} must be a torch.Tensor, got numpy.ndarray"):
        dtri_counts(*args.values())


@pytest.mark.parametrize("name", ["R1", "R2"])
def test_so3_geodesic_names_a_numpy_argument(name):
    args = {"R1": torch.eye(3)[None], "R2": torch.eye(3)[None]}
    args[name] = args[name].numpy()
    with pytest.raises(TypeError, match=f"so3_geodesic: {name} must be a torch.Tensor"):
        so3_geodesic(*args.values())


@pytest.mark.parametrize("name", ["x", "mean", "std"])
def test_gaussian_logprob_names_a_numpy_argument(name):
    args = {"x": torch.zeros(2, 3), "mean": torch.zeros(2, 3), "std": torch.ones(2)}
    args[name] = args[name].numpy()
    with pytest.raises(TypeError, match=f"gaussian_logprob: {name} must be a torch.Tensor"):
        gaussian_logprob(*args.values())


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_gaussian_logprob_refuses_an_impossible_tensor_std(bad):
    std = torch.tensor([1.0, bad])
    with pytest.raises(ValueError, match=f"std must be positive and finite, got {bad} at index 1"):
        gaussian_logprob(torch.zeros(2, 3), torch.zeros(2, 3), std)


@pytest.mark.parametrize(
    ("option", "value", "message"),
    [
        ("gamma", float("nan"), "gamma must be a finite number > 0"),
        ("gamma", -0.03, "gamma must be a finite number > 0"),
        ("gamma", 0.0, "gamma must be a finite number > 0"),
        ("min_depth", float("nan"), "min_depth must be a finite number >= 0"),
        ("min_depth", -1.0, "min_depth must be a finite number >= 0"),
        ("min_depth", float("inf"), "min_depth must be a finite number >= 0"),
    ],
)
def test_dtri_counts_refuses_impossible_thresholds(option, value, message):
    with pytest.raises(ValueError, match=f"dtri_counts: {message}"):
        dtri_counts(*_dtri_args().values(), **{option: value})


# --------------------------------------------------------------------------------- metrics and rewards


def _translations():
    g = torch.Generator().manual_seed(0)
    return torch.randn(3, 4, 3, generator=g), torch.randn(3, 4, 3, generator=g)


@pytest.mark.parametrize("bad", [0.0, -2.0, float("inf")])
def test_impossible_est_scale_is_refused_by_reward_and_metric(bad):
    t_est, t_cmd = _translations()
    scale = torch.tensor([1.0, bad, 1.0])
    with pytest.raises(ValueError, match=f"est_scale must be > 0 .* got {bad} for sequence 1"):
        translation_reward(t_est, t_cmd, scale="evaluator", est_scale=scale)
    with pytest.raises(ValueError, match="est_scale must be > 0"):
        TranslationError().update(t_est, t_cmd, est_scale=scale)


def test_nan_est_scale_is_no_evidence_for_the_reward_and_refused_by_the_metric():
    t_est, t_cmd = _translations()
    scale = torch.tensor([1.0, float("nan"), 2.0])
    r = translation_reward(t_est, t_cmd, scale="evaluator", est_scale=scale)
    assert torch.isnan(r[1]) and torch.isfinite(r[[0, 2]]).all()
    with pytest.raises(ValueError, match="est_scale holds NaN or inf"):
        translation_error(t_est, t_cmd, scale="evaluator", est_scale=scale)


def test_no_valid_pixel_is_nan_in_every_dtri_entry_point():
    H, W = 6, 8
    K = intrinsics(H, W)
    depth = torch.full((1, 3, H, W), 2.0, dtype=torch.float64)
    depth[0, 1] = float("nan")  # frame 1 has no valid depth: pairs (0, 1) and (1, 2) carry no evidence
    R = torch.eye(3, dtype=torch.float64).expand(1, 2, 3, 3)
    t = torch.zeros(1, 2, 3, dtype=torch.float64)
    assert torch.isnan(dtri_pair_ratios(depth, R, t, K)).all()
    assert torch.isnan(dtri_reward(depth, R, t, K)).all()
    pair = (depth[0, :2], depth[0, 1:], R[0], t[0], K, K)
    assert math.isnan(dtri(*pair).item()) and math.isnan(dtri(*pair, per_pair=True).item())
    for per_pair in (False, True):
        metric = DTRI(per_pair=per_pair)
        metric.update(*pair)
        assert math.isnan(metric.compute().item())
    # and a metric that has seen nothing says the same as the pose metrics do
    for metric in (DTRI(), DTRI(per_pair=True), TranslationError(), RotationError()):
        with pytest.warns(UserWarning, match="before the ``update``"):
            assert math.isnan(metric.compute().item())


def test_a_nan_dtri_marks_the_rollout_invalid_in_the_group_advantage():
    rewards = {
        "dtri": torch.tensor([0.5, float("nan"), 0.7, 0.1]),
        "trans": torch.tensor([-1.0, -2.0, -3.0, -4.0]),
    }
    adv, stats = group_advantages(rewards, group_size=4)
    assert adv[1] == 0 and stats.invalid_ratio.item() == 0.25 and (adv[[0, 2, 3]] != 0).all()


def test_reward_columns_on_two_devices_are_named():
    rewards = {"trans": torch.zeros(4), "video": torch.zeros(4, device="meta")}
    with pytest.raises(
        ValueError, match=r"every reward must be on one device, got \{'trans': 'cpu', 'video': 'meta'\}"
    ):
        group_advantages(rewards, group_size=2)


# ------------------------------------------------------------------------------- module options


def test_sft_module_lists_every_bad_option_on_its_own_line():
    from rlwg.models import ActionDiT
    from rlwg.training import SFTModule

    model = ActionDiT(patch_size=4, dim=16, depth=1, heads=2)
    with pytest.raises(ValueError) as err:
        SFTModule(model, optimizer={"lr": -1e-4, "eps": float("nan"), "betas": (0.9, 1.5)})
    lines = str(err.value).splitlines()
    assert lines[0] == "SFTModule: 3 bad options:"
    assert lines[1:] == [
        "  optimizer.lr must be a finite number >= 0, got -0.0001",
        "  optimizer.betas must be two numbers in [0, 1), got (0.9, 1.5)",
        "  optimizer.eps must be a finite number > 0, got nan",
    ]
    with pytest.raises(ValueError) as err:
        SFTModule(model, loss={"action_dropout": 1.0}, validation={"num_steps": 0})
    assert str(err.value) == "SFTModule: loss.action_dropout must be a finite number >= 0 and < 1, got 1.0"
    with pytest.raises(
        ValueError, match=r"^SFTModule: loss.weighting must be one of \('edm', 'uniform'\), got 'l2'$"
    ):
        SFTModule(model, loss={"weighting": "l2"})


def test_evaluator_module_lists_every_bad_option_on_its_own_line():
    from rlwg.training.evaluator import EvaluatorModule

    with pytest.raises(ValueError) as err:
        EvaluatorModule(loss={"depth_form": "l2", "w_rot": -1.0})
    lines = str(err.value).splitlines()
    assert lines == [
        "EvaluatorModule: 2 bad options:",
        "  loss.w_rot must be a finite number >= 0, got -1.0",
        "  loss.depth_form must be one of ('l1', 'split'), got 'l2'",
    ]
    with pytest.raises(ValueError, match=r"^EvaluatorModule: augment.mirror_p must be .* <= 1, got 1.5$"):
        EvaluatorModule(augment={"mirror_p": 1.5})
    with pytest.raises(
        ValueError, match=r"^EvaluatorModule: augment has no option\(s\) 'blurr'; its options"
    ):
        EvaluatorModule(augment={"blurr": 1.0})
    with pytest.raises(ValueError, match="clips.replay_size must be > 0 when replay_batch or batch_total"):
        EvaluatorModule(clips={"batch_total": 8})


def test_numpy_inputs_to_the_sequence_writer_are_still_welcome(tmp_path):
    """The writer converts arrays itself (it is the converters' entry point); only ops insist on tensors."""
    from rlwg.data.sequences import SequenceFolderDataset, write_sequence

    N = 3
    frames = np.zeros((N, 4, 4, 3), np.uint8)
    write_sequence(
        tmp_path / "s", frames, np.tile(np.eye(3), (N, 1, 1)), np.zeros((N, 3)), intrinsics(4, 4).numpy()
    )
    assert len(SequenceFolderDataset(tmp_path / "s", num_frames=3)) == 1
