"""``context_only``: GRPO's contexts rendered as their first frame, the rest of the sample unchanged."""

import torch

from rlwg.data.synthetic import SyntheticDataModule
from rlwg.data.synthetic.regimes import sample_sequence


def test_context_only_renders_frame_0_and_keeps_poses_and_actions():
    full = sample_sequence("seen", "train", 3)
    ctx = sample_sequence("seen", "train", 3, context_only=True)
    assert ctx["frames"].shape == (1, *full["frames"].shape[1:]) and ctx["depth"].shape[0] == 1
    # the same camera and scene: frame 0 equal up to the renderer's float summation order
    torch.testing.assert_close(ctx["frames"][0], full["frames"][0], atol=1e-6, rtol=0)
    for key in ("R", "t", "K", "actions"):
        assert torch.equal(ctx[key], full[key]), key


def test_datamodule_context_only_batches_and_cache_key(tmp_path):
    dm = SyntheticDataModule(
        num_train=2, num_val=1, num_eval=1, batch_size=2, context_only=True, cache_dir=tmp_path
    )
    batch = next(iter(dm.train_dataloader()))
    assert batch["frames"].shape == (2, 1, 3, 64, 64) and batch["actions"].shape == (2, 12, 6)
    plain = SyntheticDataModule(num_train=2, num_val=1, num_eval=1, batch_size=2, cache_dir=tmp_path)
    # a context-only render never answers for a full one: the cache folders differ
    assert dm.dataset("seen", "train").cache != plain.dataset("seen", "train").cache
