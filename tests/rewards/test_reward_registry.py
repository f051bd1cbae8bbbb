import math
from dataclasses import dataclass

import pytest
import torch

from rlwg.evaluators import GeometryEstimate, VideoScores
from rlwg.geometry import actions_to_poses, euler_to_matrix
from rlwg.rewards import (
    REWARDS,
    DTRIReward,
    Evaluation,
    RewardSet,
    TranslationReward,
    build_rewards,
    group_advantages,
    register_reward,
    rotation_reward,
    translation_reward,
)

T, H, W = 5, 6, 8


@dataclass
class FakeRollout:
    video: torch.Tensor


def intrinsics():
    f = (W / 2) / math.tan(math.radians(35.0))
    return torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]])


def random_actions(B, generator):
    a = torch.randn(B, T - 1, 6, generator=generator)
    a[..., 3:] *= 0.2
    return a


def full_poses(actions):
    """Poses of all T frames from the T-1 actions, frame 0 the identity."""
    R, t = actions_to_poses(actions)  # (B, T-1, 3, 3), (B, T-1, 3)
    B = actions.shape[0]
    eye = torch.eye(3).expand(B, 1, 3, 3)
    return torch.cat([eye, R], 1), torch.cat([torch.zeros(B, 1, 3), t], 1)


def estimate(R, t, *, depth=None, scale=None, valid=None):
    N = R.shape[0]
    return GeometryEstimate(
        R=R,
        t=t,
        depth=torch.full((N, T, H, W), 3.0) if depth is None else depth,
        K=intrinsics().expand(N, T, 3, 3),
        metric_scale=scale,
        valid=torch.ones(N, dtype=torch.bool) if valid is None else valid,
    )


def context_of(actions):
    R, t = full_poses(actions)
    return {"actions": actions, "R": R, "t": t, "K": intrinsics().expand(actions.shape[0], 3, 3)}


@pytest.fixture
def scratch_registry():
    before = dict(REWARDS)
    yield
    REWARDS.clear()
    REWARDS.update(before)


def test_oracle_evaluator_scores_zero_pose_error():
    g = torch.Generator().manual_seed(0)
    actions = random_actions(3, g)
    R, t = full_poses(actions)
    evaluation = Evaluation(estimate(R, t), VideoScores(torch.tensor([0.2, 0.4, 0.6]), torch.ones(3)))
    rewards = build_rewards(["trans", "rot", "dtri", "video"])
    scores = rewards(FakeRollout(torch.zeros(3, T, 3, H, W)), context_of(actions), evaluation)
    assert list(scores) == ["trans", "rot", "dtri", "video"]
    torch.testing.assert_close(scores["trans"], torch.zeros(3), atol=1e-6, rtol=0)
    torch.testing.assert_close(scores["rot"], torch.zeros(3), atol=1e-3, rtol=0)
    torch.testing.assert_close(scores["video"], torch.tensor([0.6, 0.7, 0.8]))


def test_pose_rewards_use_frames_one_to_T_minus_one():
    g = torch.Generator().manual_seed(1)
    actions = random_actions(2, g)
    R_cmd, t_cmd = full_poses(actions)
    R_est = euler_to_matrix(*(0.1 * torch.randn(3, 2, T, generator=g))) @ R_cmd
    t_est = t_cmd + 0.3 * torch.randn(2, T, 3, generator=g)
    R_est[:, 0], t_est[:, 0] = torch.eye(3), 0.0
    evaluation = Evaluation(estimate(R_est, t_est))
    rollout, context = FakeRollout(torch.zeros(2, T, 3, H, W)), context_of(actions)
    trans = TranslationReward(scale="none")(rollout, context, evaluation)
    torch.testing.assert_close(trans, translation_reward(t_est[:, 1:], t_cmd[:, 1:]))
    rot = REWARDS["rot"]()(rollout, context, evaluation)
    torch.testing.assert_close(rot, rotation_reward(R_est[:, 1:], R_cmd[:, 1:]))
    # Poses alone (no actions) give the same command.
    no_actions = {"R": context["R"], "t": context["t"]}
    torch.testing.assert_close(TranslationReward(scale="none")(rollout, no_actions, evaluation), trans)


def test_command_comes_from_the_actions_for_counterfactuals():
    g = torch.Generator().manual_seed(2)
    actions = random_actions(2, g)
    mirrored = actions * torch.tensor([-1.0, 1, 1, -1, 1, -1])
    R, t = full_poses(mirrored)
    context = context_of(actions) | {"actions": mirrored}  # R, t still the recorded poses
    scores = build_rewards(["trans", "rot"])(
        FakeRollout(torch.zeros(2, T, 3, H, W)), context, Evaluation(estimate(R, t))
    )
    torch.testing.assert_close(scores["trans"], torch.zeros(2), atol=1e-6, rtol=0)
    torch.testing.assert_close(scores["rot"], torch.zeros(2), atol=1e-3, rtol=0)


def test_groups_repeat_each_context_row():
    g = torch.Generator().manual_seed(3)
    B, G = 2, 3
    actions = random_actions(B, g)
    R_est, t_est = full_poses(random_actions(B * G, g))
    evaluation = Evaluation(estimate(R_est, t_est))
    r = TranslationReward("none")(
        FakeRollout(torch.zeros(B * G, T, 3, H, W)), context_of(actions), evaluation
    )
    _, t_cmd = full_poses(actions)
    expected = translation_reward(t_est[:, 1:], t_cmd.repeat_interleave(G, 0)[:, 1:])
    torch.testing.assert_close(r, expected)
    four = Evaluation(estimate(R_est[:4], t_est[:4]))
    with pytest.raises(ValueError, match="does not divide"):
        TranslationReward()(FakeRollout(torch.zeros(4, T, 3, H, W)), context_of(random_actions(3, g)), four)


def test_scale_modes_through_the_reward():
    g = torch.Generator().manual_seed(4)
    actions = random_actions(2, g)
    R, t = full_poses(actions)
    evaluation = Evaluation(estimate(R, t / 4.0, scale=torch.full((2,), 4.0)))
    rollout, context = FakeRollout(torch.zeros(2, T, 3, H, W)), context_of(actions)
    for mode in ("evaluator", "lstsq"):
        torch.testing.assert_close(
            TranslationReward(mode)(rollout, context, evaluation), torch.zeros(2), atol=1e-6, rtol=0
        )
    assert (TranslationReward("none")(rollout, context, evaluation) < -0.01).all()
    with pytest.raises(ValueError, match="scale must be one of"):
        TranslationReward("metric")


def test_invalid_rollouts_get_nan_from_geometric_rewards():
    g = torch.Generator().manual_seed(5)
    # small motions, so that consecutive frames overlap: a pair with no valid pixel would make DTRI NaN
    # (no evidence) for a readable rollout too
    actions = random_actions(3, g) * 0.05
    R, t = full_poses(actions)
    valid = torch.tensor([True, False, True])
    evaluation = Evaluation(estimate(R, t, valid=valid), VideoScores(torch.ones(3), torch.ones(3)))
    scores = build_rewards(["trans", "rot", "dtri", "video"])(
        FakeRollout(torch.zeros(3, T, 3, H, W)), context_of(actions), evaluation
    )
    for name in ("trans", "rot", "dtri"):
        assert torch.isnan(scores[name][1]) and torch.isfinite(scores[name][[0, 2]]).all()
    assert torch.isfinite(scores["video"]).all()
    adv, stats = group_advantages(scores, 3)
    assert adv[1] == 0 and stats.invalid_ratio.item() == pytest.approx(1 / 3)


def test_dtri_reward_carries_pairs_with_the_inverse_of_the_next_pose():
    # The camera walks 0.1 m forward per frame towards a wall 3 m ahead of frame 0, so the wall's depth in
    # frame t is 3 - 0.1 t. The pair (t, t+1) must be carried by T_{t+1}^-1 T_t, which moves every point
    # 0.1 m closer: all pixels agree. The reverse transform would predict 0.2 m off (> 3 % of ~3 m).
    N = 2
    R = torch.eye(3).expand(N, T, 3, 3)
    t = torch.zeros(N, T, 3)
    t[..., 2] = 0.1 * torch.arange(T)
    depth = (3.0 - 0.1 * torch.arange(T)).view(1, T, 1, 1).expand(N, T, H, W).clone()
    depth[1, 3] += 0.3  # rollout 1: frame 3 is off, failing the pairs (2, 3) and (3, 4)
    r = DTRIReward()(FakeRollout(torch.zeros(N, T, 3, H, W)), {}, Evaluation(estimate(R, t, depth=depth)))
    # Forward motion keeps every pixel inside the next frame: rollout 0 scores 1 exactly.
    torch.testing.assert_close(r, torch.tensor([1.0, 0.5]))


def test_missing_evaluations_raise():
    rollout = FakeRollout(torch.zeros(1, T, 3, H, W))
    with pytest.raises(ValueError, match="evaluation.geometry"):
        build_rewards(["dtri"])(rollout, {}, Evaluation())
    with pytest.raises(ValueError, match="evaluation.video"):
        build_rewards(["video"])(rollout, {}, Evaluation())
    R, t = full_poses(torch.zeros(1, T - 1, 6))
    with pytest.raises(ValueError, match="context must hold"):
        build_rewards(["trans"])(rollout, {}, Evaluation(estimate(R, t)))
    with pytest.raises(ValueError, match="evaluated frames"):
        build_rewards(["rot"])(rollout, {"actions": torch.zeros(1, T, 6)}, Evaluation(estimate(R, t)))


def test_build_rewards_specs_weights_and_options():
    rs = build_rewards(
        [
            "trans",
            {"name": "rot", "weight": 2.0},
            {"name": "dtri", "gamma": 0.0103, "weight": 0.5},
            {"class_path": "rlwg.rewards.VideoQualityReward", "init_args": {"alpha": 0.7, "beta": 0.3}},
        ]
    )
    assert rs.names == ["trans", "rot", "dtri", "video"]
    assert rs.weights == {"trans": 1.0, "rot": 2.0, "dtri": 0.5, "video": 1.0}
    assert rs["dtri"].gamma == 0.0103 and rs["video"].alpha == 0.7
    assert rs["trans"].scale == "evaluator"
    assert "gamma=0.0103" in repr(rs)
    assert build_rewards("rot").names == ["rot"]
    assert len(build_rewards([TranslationReward("lstsq")])) == 1


@pytest.mark.parametrize(
    ("specs", "match"),
    [
        (["speed"], "unknown reward 'speed'"),
        ([{"name": "trans", "class_path": "rlwg.rewards.TranslationReward"}], "one of 'name'"),
        ([{"weight": 2.0}], "one of 'name'"),
        (["trans", "trans"], "unique"),
        ([{"name": "dtri", "gama": 0.1}], "bad options"),
        ([{"name": "dtri", "gamma": -0.1}], "DTRIReward: gamma must be a finite number > 0"),
        ([{"name": "dtri", "sampling": "cubic"}], "sampling must be one of"),
        ([{"name": "video", "alpha": -1.0}], "must be >= 0"),
        ([{"name": "dtri", "gamma": 0.1, "init_args": {"gamma": 0.2}}], "both inline and in init_args"),
        ([{"class_path": "rlwg.rewards.NoSuchReward"}], "cannot import"),
        ([{"class_path": "NoDots"}], "dotted path"),
        ([3.0], "a reward spec is"),
        ([], "at least one reward"),
    ],
)
def test_build_rewards_bad_specs(specs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        build_rewards(specs)


def test_register_user_class_and_function(scratch_registry):
    @register_reward("still", higher_is_better=False)
    class Stillness:
        def __init__(self, power: float = 2.0):
            self.power = power

        def __call__(self, rollout, context, evaluation):
            return (rollout.video[:, 1:] - rollout.video[:, :-1]).abs().pow(self.power).mean((1, 2, 3, 4))

    @register_reward("brightness")
    def brightness(rollout, context, evaluation):
        return rollout.video.mean((1, 2, 3, 4))

    video = torch.rand(4, T, 3, H, W)
    rs = build_rewards([{"name": "still", "power": 1.0}, "brightness"])
    scores = rs(FakeRollout(video), {}, Evaluation())
    # A lower-is-better reward is negated so every score handed to group_advantages is higher-is-better.
    torch.testing.assert_close(scores["still"], -(video[:, 1:] - video[:, :-1]).abs().mean((1, 2, 3, 4)))
    torch.testing.assert_close(scores["brightness"], video.mean((1, 2, 3, 4)))
    assert rs["still"].name == "still" and rs["still"].higher_is_better is False
    with pytest.raises(ValueError, match="already registered"):
        register_reward("brightness")(brightness)
    register_reward("brightness", overwrite=True)(
        lambda rollout, context, evaluation: rollout.video.amax((1, 2, 3, 4))
    )
    assert build_rewards(["brightness"])(FakeRollout(video), {}, Evaluation())["brightness"].shape == (4,)


def test_reward_set_checks_members_and_outputs(scratch_registry):
    with pytest.raises(TypeError, match="is not a Reward"):
        RewardSet([object()])
    with pytest.raises(ValueError, match="2 weights"):
        RewardSet([TranslationReward()], weights=[1.0, 2.0])

    @register_reward("scalar")
    def scalar(rollout, context, evaluation):
        return torch.tensor(1.0)

    with pytest.raises(ValueError, match=r"must return \(3,\)"):
        build_rewards(["scalar"])(FakeRollout(torch.zeros(3, T, 3, H, W)), {}, Evaluation())
