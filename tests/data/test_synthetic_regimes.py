"""Trajectories, regimes, the synthetic dataset and its data module."""

import math

import numpy as np
import pytest
import torch

from rlwg.data.counterfactual import mirror_actions
from rlwg.data.synthetic import (
    REGIMES,
    SEEN_FAMILIES,
    UNSEEN_FAMILIES,
    SyntheticDataModule,
    SyntheticSequenceDataset,
    build_sequence,
    sample_sequence,
    sample_trajectory,
    scene_seed,
)
from rlwg.data.synthetic.regimes import SEED_BLOCK, SPLITS
from rlwg.geometry import actions_to_poses, consecutive_relative_poses, matrix_to_euler


def test_trajectory_is_consistent_and_navigation_like():
    traj = sample_trajectory("robot", 3, num_frames=13, fps=4.0)
    assert traj.R.shape == (13, 3, 3) and traj.t.shape == (13, 3) and traj.actions.shape == (12, 6)
    torch.testing.assert_close(traj.R[0], torch.eye(3))
    torch.testing.assert_close(traj.t[0], torch.zeros(3))
    R, t = actions_to_poses(traj.actions)
    torch.testing.assert_close(R, traj.R[1:])
    torch.testing.assert_close(t, traj.t[1:])
    # forward motion at a walking / driving speed: 0.8 - 1.4 m/s * 3 s, mostly along the heading
    R_rel, t_rel = consecutive_relative_poses(traj.R.double(), traj.t.double())
    step_fwd = -t_rel[:, 2]  # X_{k+1} = R X_k + t: moving forward makes static points come closer
    assert (step_fwd > 0.15).all() and (step_fwd < 0.5).all()
    roll, pitch, _ = matrix_to_euler(traj.R)
    assert roll.abs().max() < 0.05 and pitch.abs().max() < 0.05 and traj.t[:, 1].abs().max() < 0.05


def test_fps_sets_the_time_step():
    slow, fast = sample_trajectory("walk", 5, fps=2.0), sample_trajectory("walk", 5, fps=8.0)
    length = lambda tr: tr.t[1:].sub(tr.t[:-1]).norm(dim=-1).sum()
    assert math.isclose(float(length(slow) / length(fast)), 4.0, rel_tol=0.15)


def _yaw_rates(regime, n=48):
    rates, bob = [], []
    for i in range(n):
        seq = build_sequence(regime, "eval", i)
        rates.append(float(seq.actions[-1, 5]) / 3.0)  # mean yaw rate over 12 steps at 4 fps
        bob.append(float(seq.t[:, 1].max() - seq.t[:, 1].min()))
    return np.array(rates), np.array(bob)


def test_regime_action_statistics_differ_as_intended():
    seen, bob_seen = _yaw_rates("seen")
    cf, _ = _yaw_rates("counterfactual")
    unseen, bob_unseen = _yaw_rates("unseen")
    assert seen.mean() < -0.05 and (seen < 0).mean() > 0.7  # mostly gentle left turns
    np.testing.assert_allclose(cf, -seen, atol=1e-6)  # the exact mirror of the seen actions
    assert unseen.mean() > 0.0  # S-curves biased to the right
    assert np.median(bob_unseen) > 3 * np.median(bob_seen)  # walking bobs much more


def test_counterfactual_regime_shares_the_seen_start_frame():
    seen = sample_sequence("seen", "eval", 4, height=24, width=24)
    cf = sample_sequence("counterfactual", "eval", 4, height=24, width=24)
    assert seen["scene_seed"] == cf["scene_seed"]
    torch.testing.assert_close(cf["frames"][0], seen["frames"][0])
    torch.testing.assert_close(cf["actions"], mirror_actions(seen["actions"]))
    assert not torch.allclose(cf["frames"][-1], seen["frames"][-1])


def test_seeds_are_disjoint_and_families_held_out():
    n = 200
    seeds = {(r, s): {scene_seed(r, s, i) for i in range(n)} for r in REGIMES for s in SPLITS}
    for split_a in SPLITS:
        for split_b in SPLITS:
            if split_a != split_b:
                assert not seeds["seen", split_a] & seeds["seen", split_b]
        assert not seeds["seen", "train"] & seeds["unseen", split_a]
    assert seeds["counterfactual", "eval"] == seeds["seen", "eval"]
    assert set(REGIMES["unseen"].families).isdisjoint(SEEN_FAMILIES)
    fams = {build_sequence("unseen", "eval", i).scene.family for i in range(4)}
    assert fams == set(UNSEEN_FAMILIES)
    with pytest.raises(ValueError, match="index"):
        scene_seed("seen", "train", SEED_BLOCK)


def test_sample_dict_contract_and_determinism():
    ds = SyntheticSequenceDataset("unseen", "eval", 3, height=32, width=40, num_frames=9)
    a, b = ds[1], ds[1]
    assert set(a) == {"frames", "depth", "R", "t", "K", "actions", "index", "scene_seed", "regime"}
    assert a["frames"].shape == (9, 3, 32, 40) and a["frames"].dtype == torch.float32
    assert a["depth"].shape == (9, 32, 40) and a["R"].shape == (9, 3, 3) and a["t"].shape == (9, 3)
    assert a["K"].shape == (3, 3) and a["actions"].shape == (8, 6)
    assert 0 <= a["frames"].min() and a["frames"].max() <= 1
    for key in ("frames", "depth", "R", "t", "actions"):
        assert torch.equal(a[key], b[key])
    assert not torch.equal(ds[0]["frames"], a["frames"])
    with pytest.raises(IndexError):
        ds[3]


def test_cache_round_trip(tmp_path):
    ds = SyntheticSequenceDataset("seen", "val", 2, height=16, width=16, cache_dir=tmp_path)
    first = ds[0]
    files = list(tmp_path.rglob("*.pt"))
    assert len(files) == 1
    again = SyntheticSequenceDataset("seen", "val", 2, height=16, width=16, cache_dir=tmp_path)[0]
    for key in ("frames", "depth", "R", "t", "K", "actions"):
        assert torch.equal(first[key], again[key])
    other = SyntheticSequenceDataset("seen", "val", 2, height=16, width=20, cache_dir=tmp_path)[0]
    assert other["frames"].shape[-1] == 20  # other options land in another cache folder


def test_datamodule_loaders():
    dm = SyntheticDataModule(
        regime="seen", num_train=4, num_val=2, num_eval=2, height=16, width=16, num_frames=5, batch_size=2
    )
    batch = next(iter(dm.train_dataloader()))
    assert batch["frames"].shape == (2, 5, 3, 16, 16) and batch["actions"].shape == (2, 4, 6)
    assert batch["K"].shape == (2, 3, 3) and list(batch["regime"]) == ["seen", "seen"]
    val = next(iter(dm.val_dataloader()))
    tests = dm.test_dataloader()
    assert [next(iter(dl))["regime"][0] for dl in tests] == ["seen", "counterfactual", "unseen"]
    train_seeds = {int(s) for b in dm.train_dataloader() for s in b["scene_seed"]}
    eval_seeds = {int(s) for dl in tests for b in dl for s in b["scene_seed"]}
    assert not train_seeds & ({int(s) for s in val["scene_seed"]} | eval_seeds)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="unknown regime"):
        SyntheticSequenceDataset("mars")
    with pytest.raises(ValueError, match="unknown split"):
        SyntheticSequenceDataset("seen", "test")
    with pytest.raises(ValueError, match="unknown counterfactual"):
        build_sequence("seen", "eval", 0, counterfactual="upside_down")
    with pytest.raises(ValueError, match="unknown motion style"):
        sample_trajectory("fly", 0)
    with pytest.raises(ValueError, match="unknown regime"):
        SyntheticDataModule(eval_regimes=("seen", "moon"))
    with pytest.raises(ValueError, match="num_workers=0"):
        SyntheticDataModule(render_device="cuda", num_workers=2)


@pytest.mark.parametrize("regime", ["seen", "counterfactual", "unseen"])
def test_scenes_keep_clear_of_the_camera_path(regime):
    """No camera position comes within the clearance of a primitive's footprint (path and its mirror)."""
    for i in range(12):
        seq = build_sequence(regime, "eval", i)
        sc = seq.scene
        c, s = math.cos(sc.layout_yaw), math.sin(sc.layout_yaw)
        x, z = seq.t[:, 0].double().numpy(), seq.t[:, 2].double().numpy()
        lx, lz = c * x - s * z, s * x + c * z  # layout frame
        for (bx, _, bz), (hx, _, hz) in zip(sc.box_center.tolist(), sc.box_half.tolist()):
            gap = np.hypot(np.maximum(np.abs(lx - bx) - hx, 0), np.maximum(np.abs(lz - bz) - hz, 0))
            assert gap.min() > 0.85
        for centers, radii in ((sc.cyl_center, sc.cyl_radius), (sc.sph_center, sc.sph_radius)):
            for (cx, _, cz), r in zip(centers.tolist(), radii.tolist()):
                assert (np.hypot(lx - cx, lz - cz) - r).min() > 0.85
