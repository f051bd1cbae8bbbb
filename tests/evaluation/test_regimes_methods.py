"""Regime sources, the pseudo-checkpoints, checkpoint loading and the figure helpers."""

import imageio.v3 as iio
import numpy as np
import pytest
import torch

from rlwg.data.counterfactual import counterfactual_transform
from rlwg.data.regime_source import REGIMES, RegimeSource, command_poses
from rlwg.data.synthetic.render import render
from rlwg.data.synthetic.scene import Scene
from rlwg.evaluation import figures
from rlwg.evaluation.exhibits import Exhibit, load_exhibits, ode_name, save_rollouts, save_truth, to_uint8
from rlwg.evaluation.methods import CopyX0, Oracle, build_method
from rlwg.evaluation.regimes import build_sources, synthetic_sources
from rlwg.evaluation.runner import collate
from rlwg.geometry import euler_to_matrix
from rlwg.models import ActionDiT_CPU, load_world_model
from rlwg.seeds import sequence_seed

H = W = 32
FRAMES = 4


@pytest.fixture(scope="module")
def sources(tmp_path_factory):
    cache = tmp_path_factory.mktemp("renders")
    return synthetic_sources(
        ("seen", "counterfactual"), "mirror", 2, height=H, width=W, num_frames=FRAMES, cache_dir=cache
    )


def test_command_poses_follow_the_action_convention():
    actions = torch.tensor(
        [[0.1, 0.0, 0.5, 0.0, 0.0, 0.2], [0.3, -0.1, 1.0, 0.05, -0.1, 0.4]], dtype=torch.float64
    )
    R, t = command_poses(actions)
    assert torch.equal(R[0], torch.eye(3, dtype=torch.float64)) and torch.equal(
        t[0], torch.zeros(3, dtype=torch.float64)
    )
    torch.testing.assert_close(t[1:], actions[:, :3])
    # R_t = R_y(yaw) R_x(pitch) R_z(roll), written out by hand for the second action
    roll, pitch, yaw = 0.05, -0.1, 0.4
    c, s = np.cos, np.sin
    Ry = np.array([[c(yaw), 0, s(yaw)], [0, 1, 0], [-s(yaw), 0, c(yaw)]])
    Rx = np.array([[1, 0, 0], [0, c(pitch), -s(pitch)], [0, s(pitch), c(pitch)]])
    Rz = np.array([[c(roll), -s(roll), 0], [s(roll), c(roll), 0], [0, 0, 1]])
    np.testing.assert_allclose(R[2].numpy(), Ry @ Rx @ Rz, atol=1e-12)
    torch.testing.assert_close(R[1:], euler_to_matrix(actions[:, 3], actions[:, 4], actions[:, 5]))


def test_counterfactual_regime_is_the_true_render_of_the_mirrored_command(sources):
    seen, cf = sources
    for i in range(2):
        a, b = seen[i], cf[i]
        assert a["has_truth"] and b["has_truth"] and b["index"] == i
        # same scene and context frame, mirrored command (reflect: x, roll, yaw change sign)
        torch.testing.assert_close(b["frames"][0], a["frames"][0])
        torch.testing.assert_close(b["actions"], a["actions"] * torch.tensor([-1.0, 1, 1, -1, 1, -1]))
        R, t = command_poses(b["actions"])
        torch.testing.assert_close(b["t"], t, atol=1e-6, rtol=0)
        torch.testing.assert_close(b["R"], R, atol=1e-6, rtol=0)
        assert not torch.allclose(b["frames"][-1], a["frames"][-1])
    with pytest.raises(ValueError, match="unknown counterfactual"):
        counterfactual_transform("sideways")


def test_regime_source_rerenders_transformed_commands():
    """A transform plus a renderer: the frames after x_0 are the render along the new poses."""
    K = torch.tensor([[20.0, 0, 15.5], [0, 20.0, 15.5], [0, 0, 1]])
    scene = Scene.sample(5, "campus")
    actions = torch.zeros(FRAMES - 1, 6)
    actions[:, 2] = torch.arange(1, FRAMES) * 0.3
    actions[:, 5] = torch.arange(1, FRAMES) * 0.1
    R, t = command_poses(actions)
    frames, depth = render(scene, R, t, K, H, W)
    base = [dict(frames=frames, depth=depth, R=R, t=t, K=K, actions=actions)]
    turn = lambda a: a * torch.tensor([1.0, 1, 1, 1, 1, -1])  # noqa: E731
    src = RegimeSource(
        "counterfactual", base, transform=turn, renderer=lambda s, R, t: render(scene, R, t, K, H, W)
    )
    seq = src[0]
    R2, t2 = command_poses(turn(actions))
    want, want_depth = render(scene, R2, t2, K, H, W)
    torch.testing.assert_close(seq["frames"], want)
    torch.testing.assert_close(seq["depth"], want_depth)
    assert seq["has_truth"]
    # without a renderer (a real dataset) there is no truth for the new command
    blind = RegimeSource("counterfactual", base, transform=turn)[0]
    assert not blind["has_truth"] and torch.equal(blind["frames"], frames)
    torch.testing.assert_close(blind["t"], t2)
    with pytest.raises(ValueError, match="unknown regime"):
        RegimeSource("sideways", base)
    with pytest.raises(KeyError, match="lacks"):
        RegimeSource("seen", [dict(frames=frames)])[0]


def test_pseudo_checkpoints_layout(sources):
    batch = collate([sources[0][0], sources[0][1]])
    copy = CopyX0()(batch, 3, [0, 1])
    assert copy.shape == (6, FRAMES, 3, H, W)
    for n in range(6):
        assert torch.equal(copy[n], batch["frames"][n // 3, :1].expand(FRAMES, 3, H, W))
    oracle = Oracle()(batch, 2, [0, 1])
    assert torch.equal(oracle[3], batch["frames"][1]) and torch.equal(oracle[0], batch["frames"][0])
    batch["has_truth"][1] = False
    with pytest.raises(ValueError, match="true render"):
        Oracle()(batch, 2, [0, 1])
    assert sequence_seed(0, "seen", 3) == sequence_seed(0, "seen", 3) != sequence_seed(0, "unseen", 3)
    assert sequence_seed(0, "seen", 3) != sequence_seed(1, "seen", 3)


def test_world_model_from_a_lightning_checkpoint(tmp_path):
    kwargs = dict(dim=48, depth=1, heads=2, adaln_rank=8)
    policy, reference = ActionDiT_CPU(**kwargs), ActionDiT_CPU(**kwargs)
    with torch.no_grad():
        for p in policy.parameters():
            p.normal_()
    state = {f"world_model.{k}": v for k, v in policy.state_dict().items()}
    state.update({f"reference.{k}": v for k, v in reference.state_dict().items()})
    path = tmp_path / "grpo.ckpt"
    torch.save({"state_dict": state, "hyper_parameters": {"model_kwargs": kwargs}}, path)
    loaded = load_world_model(str(path))
    assert not loaded.training
    for k, v in policy.state_dict().items():  # the policy, not its frozen reference copy
        assert torch.equal(loaded.state_dict()[k], v), k
    torch.save({"state_dict": {"world_model.bogus": torch.zeros(1)}}, tmp_path / "bad.ckpt")
    with pytest.raises(ValueError, match="save_pretrained"):
        load_world_model(str(tmp_path / "bad.ckpt"))
    with pytest.raises(FileNotFoundError):
        load_world_model(str(tmp_path / "missing.ckpt"))
    m = build_method("c", "copy-x0", num_steps=1, eta=0.0, shift=1.0, cfg_scale=0.0, device="cpu")
    assert isinstance(m, CopyX0) and m.name == "c"


def test_recorded_world_model_config_is_rebuilt_exactly(tmp_path):
    # Same parameter names as the preset, another constructor option: only the recorded config can tell.
    kwargs = dict(dim=48, depth=1, heads=2, adaln_rank=8, parametrisation="context_edm", residual_std=0.3)
    policy = ActionDiT_CPU(**kwargs)
    state = {f"world_model.{k}": v for k, v in policy.state_dict().items()}
    config = {"architecture": "ActionDiT", "model_kwargs": policy.config}
    torch.save({"state_dict": state, "world_model_config": config}, tmp_path / "grpo.ckpt")
    loaded = load_world_model(str(tmp_path / "grpo.ckpt"))
    assert loaded.parametrisation == "context_edm" and loaded.residual_std == 0.3
    for k, v in policy.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k


def test_exhibits_round_trip_and_figures(tmp_path):
    gen = torch.Generator().manual_seed(0)
    video = torch.rand(2, FRAMES, 3, 16, 16, generator=gen)
    assert to_uint8(video).shape == (2, FRAMES, 16, 16, 3)
    t_cmd = torch.cumsum(torch.rand(FRAMES, 3, generator=gen), 0)
    save_truth(tmp_path, "seen", 3, t_cmd, video[0, 0], video[0])
    save_rollouts(tmp_path, "seen", 3, "m", video, t_cmd[None].expand(2, -1, -1) * 1.1)
    (ex,) = load_exhibits(tmp_path, ["m", "other"], ["seen", "unseen"])
    assert (ex.regime, ex.index) == ("seen", 3) and set(ex.rollouts) == {"m"}
    np.testing.assert_array_equal(ex.truth, to_uint8(video[0]))
    np.testing.assert_allclose(ex.t_est["m"][1], t_cmd.double().numpy() * 1.1, rtol=1e-6)
    for fn, name in ((figures.filmstrip, "f.png"), (figures.gif_clip, "c.gif")):
        assert fn(ex, tmp_path / name, ["m"]).stat().st_size > 0
    assert figures.trajectory_plot([ex], tmp_path / "t.png", ["m"]).stat().st_size > 0
    # a model's ODE rollout is drawn beside its SDE ones, and every GIF panel is labelled above
    save_rollouts(tmp_path, "seen", 3, ode_name("m"), video[:1], t_cmd[None])
    (ex,) = load_exhibits(tmp_path, ["m"], ["seen"])
    assert [name for name, _ in figures._rows(ex, ["m"], 2)] == ["truth", "m ODE", "m SDE #0", "m SDE #1"]
    figures.gif_clip(ex, tmp_path / "c2.gif", ["m"], upscale=2)
    clip = iio.imread(tmp_path / "c2.gif")  # (T, 14 + 2 H, 3 panels x 2 W + gaps, 3)
    assert clip.shape[:3] == (FRAMES, 14 + 32, 3 * 32 + 2 * 2)
    assert (clip[:, :14] < 128).any() and (clip[:, :14] > 200).mean() > 0.5  # dark text on a white strip
    empty = Exhibit("seen", 0, t_cmd.numpy(), to_uint8(video[0, 0]), None)
    with pytest.raises(ValueError, match="neither"):
        figures.filmstrip(empty, tmp_path / "e.png", ["m"])


def test_metrics_csv_reader(tmp_path):
    log = tmp_path / "metrics.csv"
    log.write_text("epoch,step,train/reward_trans,val/loss\n0,0,-2.0,\n0,1,,0.5\n0,2,-1.5,0.4\n")
    series = figures.read_metrics_csv(log)
    assert series == {"train/reward_trans": [(0.0, -2.0), (2.0, -1.5)], "val/loss": [(1.0, 0.5), (2.0, 0.4)]}
    assert figures.reward_curves({"run": log}, tmp_path / "r.png").stat().st_size > 0
    assert figures.reward_curves({"run": log}, tmp_path / "none.png", match="nothing") is None
    (tmp_path / "bad.csv").write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="step"):
        figures.read_metrics_csv(tmp_path / "bad.csv")


def test_reward_curves_legend_names_every_run(tmp_path, monkeypatch):
    # run "tr" logs no DTRI, the first panel (sorted columns): it must still be in the legend
    (tmp_path / "tr.csv").write_text("step,reward/trans/mean\n0,-3.0\n1,-2.0\n")
    (tmp_path / "trd.csv").write_text("step,reward/dtri/mean,reward/trans/mean\n0,0.2,-3.5\n1,0.3,-2.5\n")
    saved = []
    savefig = figures.Figure.savefig

    def spy(fig, *args, **kwargs):
        saved.append(fig)
        return savefig(fig, *args, **kwargs)

    monkeypatch.setattr(figures.Figure, "savefig", spy)
    figures.reward_curves({"tr": tmp_path / "tr.csv", "trd": tmp_path / "trd.csv"}, tmp_path / "r.png")
    first = saved[0].axes[0]
    assert first.get_title() == "reward/dtri/mean"
    assert [t.get_text() for t in first.get_legend().get_texts()] == ["tr", "trd"]


def test_real_dataset_regimes(sources, tmp_path):
    """A sequence folder: the recorded command has its video as truth, its counterfactual has none."""
    from rlwg.data.sequences import write_sequence

    rec = sources[0][0]
    folder = write_sequence(
        tmp_path / "seq0", rec["frames"], rec["R"], rec["t"], rec["K"], depth=rec["depth"]
    )
    with pytest.raises(ValueError, match="--unseen-data"):
        build_sources(str(folder), ["unseen"], options=dict(num_frames=FRAMES))
    seen, cf, unseen = build_sources(
        str(folder), REGIMES, unseen_data=str(folder), options=dict(num_frames=FRAMES)
    )
    a, b = seen[0], cf[0]
    assert a["has_truth"] and not b["has_truth"] and unseen[0]["has_truth"]
    torch.testing.assert_close(a["actions"], rec["actions"], atol=1e-5, rtol=0)
    torch.testing.assert_close(b["actions"], counterfactual_transform("mirror")(a["actions"]))
    torch.testing.assert_close(b["t"], command_poses(b["actions"])[1])
    torch.testing.assert_close(b["frames"][0], a["frames"][0])


def test_reward_curves_show_the_rewards_kl_and_unreadable_share_not_timings_or_spreads():
    logged = [
        "reward/sum/mean", "reward/trans/mean", "reward/trans/std", "reward/rot/mean", "reward/rot/min",
        "sec/rewards", "sec/sample", "sec_per_iter", "kl_ref", "invalid_ratio", "grad_norm", "val/reward",
        "zero_std_ratio",
    ]  # fmt: skip
    assert figures.curve_columns(logged) == [
        "reward/sum/mean", "reward/rot/mean", "reward/trans/mean", "val/reward", "kl_ref", "invalid_ratio"
    ]  # fmt: skip
    assert figures.curve_columns(["kl_ref", "sec/rewards"]) == []


def test_ode_rollouts_are_sampled_once_and_equal_the_sampler_s_group(sources, monkeypatch):
    import importlib

    # the module itself: the package exports a function of the same name
    sampler = importlib.import_module("rlwg.diffusion.rollout")
    from rlwg.diffusion.rollout import rollout
    from rlwg.evaluation.methods import ModelMethod
    from rlwg.models import PixelAutoencoder

    torch.manual_seed(0)
    model = ActionDiT_CPU(dim=48, depth=1, heads=2, adaln_rank=8)
    batch = collate([sources[0][0], sources[0][1]])
    seeds = [11, 12]
    groups = []

    def counted(*args, **kwargs):
        groups.append(args[4])
        return rollout(*args, **kwargs)

    monkeypatch.setattr(sampler, "rollout", counted)
    ode = ModelMethod("m", model, num_steps=3, eta=0.0)(batch, 3, seeds)
    assert groups == [1]  # one video per sequence, repeated
    assert ode.shape == (6, FRAMES, 3, H, W)
    # the sampler asked for the whole group (what the method did before it sampled once)
    group = rollout(
        model, PixelAutoencoder(), batch["frames"][:, 0], batch["actions"], 3, num_steps=3, eta=0.0,
        seed=seeds,
    ).video.float()  # fmt: skip
    torch.testing.assert_close(ode, group, atol=1e-5, rtol=0)
    assert not torch.equal(ode[0], ode[3])  # two sequences, two videos
    sde = ModelMethod("m", model, num_steps=3, eta=1.0)(batch, 3, seeds)
    assert groups == [1, 3]
    assert sde.shape == ode.shape and not torch.allclose(sde[0], sde[1])  # the SDE's rollouts differ
