"""RenderOptions: one set of render defaults and checks for every synthetic dataset, data module and clip
renderer; the cache folders keep the names earlier versions gave them."""

import hashlib
import math

import pytest
import torch

from rlwg.data.synthetic import (
    RenderOptions,
    SyntheticDataModule,
    SyntheticSequenceDataset,
    build_sequence,
    sample_sequence,
)


def test_defaults_are_the_embedded_worlds():
    o = RenderOptions()
    assert (o.height, o.width, o.num_frames, o.fps, o.hfov_deg, o.ssaa) == (64, 64, 13, 4.0, 70.0, 1)
    dm = SyntheticDataModule()
    assert dm.render_options == o and dm.dataset("seen", "val").options == o


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"height": 0}, "height must be an integer >= 1, got 0"),
        ({"width": 32.0}, "width must be an integer >= 1, got 32.0"),
        ({"num_frames": 1}, "num_frames must be an integer >= 2, got 1"),
        ({"ssaa": True}, "ssaa must be an integer >= 1, got True"),
        ({"fps": 0.0}, "fps must be a finite number > 0, got 0.0"),
        ({"fps": math.inf}, "fps must be a finite number > 0, got inf"),
        ({"hfov_deg": 180.0}, "hfov_deg must be a finite number > 0 and < 180, got 180.0"),
    ],
)
def test_a_bad_option_is_named(changes, message):
    with pytest.raises(ValueError, match=f"^RenderOptions: {message}$"):
        RenderOptions(**changes)
    with pytest.raises(ValueError, match=message):  # the data module checks at construction
        SyntheticDataModule(**changes)


def test_every_bad_option_is_named_at_once_and_unknown_names_are_refused():
    with pytest.raises(ValueError) as err:
        RenderOptions(height=-1, fps=float("nan"))
    assert "height must be" in str(err.value) and "fps must be" in str(err.value)
    with pytest.raises(ValueError, match=r"unknown render options \['heigth'\]"):
        SyntheticSequenceDataset("seen", "val", 1, heigth=32)
    with pytest.raises(ValueError, match="render must be a RenderOptions"):
        RenderOptions.of({"height": 32})


def test_of_replaces_only_the_named_fields():
    base = RenderOptions(height=16, width=24, num_frames=5)
    assert RenderOptions.of(base, width=40) == RenderOptions(height=16, width=40, num_frames=5)
    assert RenderOptions.of(None, fps=8.0) == RenderOptions(fps=8.0)


def test_intrinsics_are_the_pinhole_of_the_field_of_view():
    K = RenderOptions(height=30, width=40, hfov_deg=90.0).intrinsics()
    f = 20.0 / math.tan(math.radians(45.0))  # (W / 2) / tan(hfov / 2)
    want = torch.tensor([[f, 0.0, 19.5], [0.0, f, 14.5], [0.0, 0.0, 1.0]])
    torch.testing.assert_close(K, want, rtol=1e-6, atol=1e-6)


def test_the_object_and_flat_fields_film_the_same_sequence():
    options = RenderOptions(height=12, width=20, num_frames=3, fps=5.0)
    a = sample_sequence("seen", "val", 1, options)
    b = sample_sequence("seen", "val", 1, height=12, width=20, num_frames=3, fps=5.0)
    assert a["frames"].shape == (3, 3, 12, 20) and a["actions"].shape == (2, 6)
    for key in ("frames", "depth", "R", "t", "K", "actions"):
        assert torch.equal(a[key], b[key]), key
    assert torch.equal(build_sequence("seen", "val", 1, options).R, a["R"])


def test_cache_folders_keep_their_names(tmp_path):
    # the key earlier versions wrote for these arguments, spelled out
    key = (
        '{"counterfactual": null, "fps": 4.0, "height": 16, "hfov_deg": 70.0, "num_frames": 13, '
        '"regime": "seen", "split": "val", "ssaa": 1, "width": 16}'
    )
    ds = SyntheticSequenceDataset("seen", "val", 1, height=16, width=16, cache_dir=tmp_path)
    assert ds.cache.name == f"seen_val_{hashlib.sha1(key.encode()).hexdigest()[:12]}"
    assert (ds.cache / "options.json").read_text() == key
    context = key.replace('"counterfactual": null,', '"context_only": true, "counterfactual": null,')
    ds = SyntheticSequenceDataset(
        "seen", "val", 1, height=16, width=16, cache_dir=tmp_path, context_only=True
    )
    assert ds.cache.name == f"seen_val_{hashlib.sha1(context.encode()).hexdigest()[:12]}"


def test_speed_scale_scales_translation_alone_and_leaves_the_default_clips_unchanged(tmp_path):
    """(1, 1) films exactly the clips of no option (the cache key is unchanged too); (2, 2) doubles every
    translation of the same clip and leaves its rotations; a range draws one factor per clip inside it."""
    small = dict(height=8, width=8, num_frames=7)
    plain = sample_sequence("seen", "train", 3, **small)
    same = sample_sequence("seen", "train", 3, speed_scale=(1.0, 1.0), **small)
    for key in ("frames", "R", "t", "actions"):
        assert torch.equal(plain[key], same[key]), key
    double = sample_sequence("seen", "train", 3, speed_scale=[2.0, 2.0], **small)  # a config's list
    torch.testing.assert_close(double["R"], plain["R"], rtol=0, atol=1e-6)
    # the ground path (x, z) doubles; the bob (y) is body motion, not speed, so it stays
    torch.testing.assert_close(double["t"][:, [0, 2]], 2 * plain["t"][:, [0, 2]], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(double["t"][:, 1], plain["t"][:, 1], rtol=0, atol=1e-6)
    factors = []
    for i in range(12):
        a = sample_sequence("seen", "train", i, num_frames=3, height=8, width=8)
        b = sample_sequence("seen", "train", i, num_frames=3, height=8, width=8, speed_scale=(0.25, 2.0))
        factors.append(float(b["t"][-1, 2] / a["t"][-1, 2]))
    assert all(0.25 - 1e-4 <= f <= 2.0 + 1e-4 for f in factors) and max(factors) - min(factors) > 0.5
    key_default = SyntheticSequenceDataset("seen", "val", 1, cache_dir=tmp_path, speed_scale=(1, 1)).cache
    assert key_default == SyntheticSequenceDataset("seen", "val", 1, cache_dir=tmp_path).cache
    scaled = SyntheticSequenceDataset("seen", "val", 1, cache_dir=tmp_path, speed_scale=(0.5, 2.0)).cache
    assert scaled != key_default and '"speed_scale": [0.5, 2.0]' in (scaled / "options.json").read_text()
    module = SyntheticDataModule(speed_scale=(0.5, 2.0))
    assert module.dataset("seen", "val").options.speed_scale == (0.5, 2.0)


@pytest.mark.parametrize("bad", [(2.0, 1.0), (-0.5, 1.0), (1.0,), (0.0, math.inf), "fast"])
def test_a_bad_speed_scale_is_named(bad):
    with pytest.raises(ValueError, match="speed_scale must be two finite numbers 0 <= lo <= hi"):
        RenderOptions(speed_scale=bad)
