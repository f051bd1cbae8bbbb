"""ClipReplay: a ring of the last ``size`` clips, frames kept in fp16, sampled uniformly in fp32."""

import pytest
import torch

from rlwg.training.replay import ClipReplay


def _clips(ids):
    ids = torch.tensor(ids, dtype=torch.float32)
    return {"frames": ids.view(-1, 1, 1).expand(-1, 2, 3) / 8, "R": ids.view(-1, 1).expand(-1, 4).clone()}


def test_holds_the_last_clips_written():
    replay = ClipReplay(3)
    replay.add(_clips([1, 2]))
    assert len(replay) == 2
    replay.add(_clips([3, 4]))  # 4 overwrites the oldest, 1
    assert len(replay) == 3
    assert replay.data["frames"].dtype == torch.float16 and replay.data["R"].dtype == torch.float32
    torch.manual_seed(0)
    got = replay.sample(300)
    assert got["frames"].dtype == torch.float32 and got["frames"].shape == (300, 2, 3)
    ids = got["R"][:, 0]
    assert set(ids.tolist()) == {2.0, 3.0, 4.0}  # uniform over those held: all of them show up in 300 draws
    assert torch.equal(got["frames"][:, 0, 0], ids / 8)  # every key of a drawn clip comes from that clip


def test_empty_and_bad_sizes_raise():
    with pytest.raises(ValueError, match="size >= 1"):
        ClipReplay(0)
    with pytest.raises(RuntimeError, match="empty"):
        ClipReplay(2).sample(1)
