import pytest
import torch

from rlwg.data.synthetic import PreloadedSequences, SyntheticDataModule, SyntheticSequenceDataset


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    return SyntheticSequenceDataset("seen", "train", 3, height=16, width=16, num_frames=5,
                                    cache_dir=tmp_path_factory.mktemp("cache"))  # fmt: skip


def test_preloaded_items_are_the_8_bit_originals(small):
    pre = PreloadedSequences(small, threads=2)
    assert len(pre) == 3 and pre.data["frames"].dtype == torch.uint8
    for i in range(3):
        a, b = small[i], pre[i]
        assert set(b) == {"frames", "actions"}
        assert torch.equal(b["actions"], a["actions"])
        assert (b["frames"] - a["frames"]).abs().max() <= 1 / 510 + 1e-7
        # exactly what an independent 8-bit quantisation gives
        assert torch.equal(b["frames"], torch.round(a["frames"].clamp(0, 1) * 255) / 255)


def test_preload_rejects_unknown_keys(small):
    with pytest.raises(KeyError, match="no \\['speed'\\]"):
        PreloadedSequences(small, keys=("frames", "speed"))


def test_datamodule_preload_serves_the_same_batches(tmp_path):
    kw = dict(num_train=4, num_val=2, height=16, width=16, num_frames=5, batch_size=2)
    kw["cache_dir"] = str(tmp_path)
    plain = next(iter(SyntheticDataModule(**kw).train_dataloader()))
    pre = next(iter(SyntheticDataModule(**kw, preload=True).train_dataloader()))
    assert torch.equal(pre["actions"], plain["actions"])  # same order: same shuffle seed
    assert (pre["frames"] - plain["frames"]).abs().max() <= 1 / 510 + 1e-7


def test_concurrent_renders_of_one_index_share_the_cache(tmp_path):
    # several processes or threads may render the same clip into one cache at once (two SFT runs
    # side by side): each writes its own temporary file, and every reader gets the same sample
    from concurrent.futures import ThreadPoolExecutor

    ds = SyntheticSequenceDataset("seen", "val", 1, height=16, width=16, num_frames=3, cache_dir=tmp_path)
    with ThreadPoolExecutor(4) as pool:
        samples = list(pool.map(lambda _: ds[0], range(4)))
    for s in samples[1:]:
        assert torch.equal(s["frames"], samples[0]["frames"])
    assert not list(ds.cache.glob("*.tmp"))
