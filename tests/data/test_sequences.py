"""The on-disk sequence format: round trips with synthetic clips written to tmp_path, and its errors."""

import json

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from rlwg.data.sequences import SequenceFolderDataset, SequenceFormatError, write_sequence
from rlwg.data.synthetic import sample_sequence


@pytest.fixture(scope="module")
def clip():
    return sample_sequence("unseen", "eval", 2, height=24, width=32, num_frames=17)


def _write(folder, clip, **kw):
    return write_sequence(
        folder, clip["frames"], clip["R"], clip["t"], clip["K"], depth=clip["depth"], fps=4.0, **kw
    )


def _np_relative(R, t, s):
    """Poses relative to frame s, float64 NumPy: T_s^-1 T_k."""
    Rs, ts = R[s], t[s]
    return np.einsum("ji,kjl->kil", Rs, R), np.einsum("ji,kj->ki", Rs, t - ts)


@pytest.mark.parametrize("fmt", ["png", "npz"])
def test_round_trip_reproduces_the_synthetic_sample(tmp_path, clip, fmt):
    _write(tmp_path / "seq", clip, frames_format=fmt)
    ds = SequenceFolderDataset(tmp_path / "seq", num_frames=13, window_step=4)
    assert len(ds) == 2  # windows start at frames 0 and 4 of 17
    w = ds[0]
    assert w["frames"].shape == (13, 3, 24, 32)
    assert (w["frames"] - clip["frames"][:13]).abs().max() <= 0.5 / 255 + 1e-6  # uint8 storage
    assert torch.equal(w["depth"], clip["depth"][:13])
    torch.testing.assert_close(w["R"], clip["R"][:13], atol=1e-6, rtol=0)
    torch.testing.assert_close(w["t"], clip["t"][:13], atol=1e-6, rtol=0)
    torch.testing.assert_close(w["actions"], clip["actions"][:12], atol=1e-5, rtol=0)
    torch.testing.assert_close(w["K"], clip["K"])
    torch.testing.assert_close(w["timestamps"], torch.arange(13) / 4.0)
    # the second window is re-expressed relative to its own first frame
    w4 = ds[1]
    R_ref, t_ref = _np_relative(clip["R"].double().numpy(), clip["t"].double().numpy(), 4)
    np.testing.assert_allclose(w4["R"].numpy(), R_ref[4:17], atol=1e-6)
    np.testing.assert_allclose(w4["t"].numpy(), t_ref[4:17], atol=1e-6)
    np.testing.assert_allclose(w4["R"][0].numpy(), np.eye(3), atol=1e-6)


def test_world_poses_are_converted(tmp_path, clip):
    g = torch.Generator().manual_seed(0)
    q, _ = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=torch.float64))
    Rw = q * torch.sign(torch.linalg.det(q))
    tw = torch.tensor([10.0, -2.0, 35.0], dtype=torch.float64)
    R_world = Rw @ clip["R"].double()
    t_world = clip["t"].double() @ Rw.T + tw
    write_sequence(tmp_path / "w", clip["frames"], R_world, t_world, clip["K"], pose_frame="world")
    w = SequenceFolderDataset(tmp_path / "w", num_frames=13)[0]
    torch.testing.assert_close(w["R"], clip["R"][:13], atol=1e-6, rtol=0)
    torch.testing.assert_close(w["t"], clip["t"][:13], atol=1e-5, rtol=0)
    assert torch.isnan(w["depth"]).all()  # no depth.npz: invalid everywhere


def test_resize_rescales_intrinsics(tmp_path, clip):
    _write(tmp_path / "seq", clip)
    w = SequenceFolderDataset(tmp_path / "seq", num_frames=5, height=12, width=16)[0]
    assert w["frames"].shape == (5, 3, 12, 16) and w["depth"].shape == (5, 12, 16)
    K, K0 = w["K"], clip["K"]
    torch.testing.assert_close(K[0, 0], K0[0, 0] / 2)
    torch.testing.assert_close(K[0, 2], torch.tensor((16 - 1) / 2))  # a centred principal point stays centred
    torch.testing.assert_close(K[1, 2], torch.tensor((12 - 1) / 2))
    # nearest-exact depth: output pixel (i, j) reads input pixel (2i + 1, 2j + 1)
    assert torch.equal(w["depth"], clip["depth"][:5, 1::2, 1::2])
    box = clip["frames"][:5].reshape(5, 3, 12, 2, 16, 2).mean(dim=(3, 5))
    assert (w["frames"] - box).abs().mean() < 0.03


def test_mp4_round_trip_is_close(tmp_path, clip):
    try:
        _write(tmp_path / "v", clip, frames_format="mp4")
    except RuntimeError as err:
        pytest.skip(str(err))
    w = SequenceFolderDataset(tmp_path / "v", num_frames=13)[0]
    assert w["frames"].shape == (13, 3, 24, 32)
    assert (w["frames"] - clip["frames"][:13]).abs().mean() < 0.06  # lossy codec


def test_folder_of_sequences_and_loader(tmp_path, clip):
    for name in ("a", "b"):
        _write(tmp_path / name, clip, meta={"source": "synthetic"})
    ds = SequenceFolderDataset(tmp_path, num_frames=9, window_step=8, regime="unseen")
    assert len(ds) == 4
    batch = next(iter(DataLoader(ds, batch_size=3)))
    assert batch["frames"].shape == (3, 9, 3, 24, 32) and batch["actions"].shape == (3, 8, 6)
    assert list(batch["regime"]) == ["unseen"] * 3
    meta = json.loads((tmp_path / "a" / "meta.json").read_text())
    assert meta["source"] == "synthetic" and meta["num_frames"] == 17


def test_malformed_folders_raise_clear_errors(tmp_path, clip):
    with pytest.raises(SequenceFormatError, match="no meta.json"):
        SequenceFolderDataset(tmp_path)
    folder = _write(tmp_path / "s", clip)
    (folder / "frames" / "000003.png").unlink()
    with pytest.raises(SequenceFormatError, match="16 PNGs"):
        SequenceFolderDataset(folder)
    folder = _write(tmp_path / "p", clip)
    (folder / "poses.npz").unlink()
    with pytest.raises(SequenceFormatError, match="missing poses.npz"):
        SequenceFolderDataset(folder)
    folder = _write(tmp_path / "r", clip)
    bad = clip["R"].clone()
    bad[3] *= 2.0
    np.savez(folder / "poses.npz", R=bad.numpy(), t=clip["t"].numpy(), K=clip["K"].numpy())
    with pytest.raises(SequenceFormatError, match="proper rotation"):
        SequenceFolderDataset(folder)
    folder = _write(tmp_path / "m", clip)
    meta = json.loads((folder / "meta.json").read_text())
    del meta["pose_frame"]
    (folder / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(SequenceFormatError, match="pose_frame"):
        SequenceFolderDataset(folder)
    with pytest.raises(ValueError, match="frames a window"):
        SequenceFolderDataset(_write(tmp_path / "short", clip), num_frames=18)
    with pytest.raises(ValueError, match="depth must have shape"):
        write_sequence(
            tmp_path / "d", clip["frames"], clip["R"], clip["t"], clip["K"], depth=clip["depth"][:3]
        )
    with pytest.raises(ValueError, match="frames must be"):
        write_sequence(tmp_path / "f", clip["frames"][:, :2], clip["R"], clip["t"], clip["K"])


@pytest.mark.parametrize(
    "field, pattern",
    [("t", "t holds NaN or inf"), ("K", "K holds NaN or inf"), ("focal", "focal lengths"),
     ("timestamps", "timestamps")],
)  # fmt: skip
def test_non_finite_translations_intrinsics_and_timestamps_are_refused(tmp_path, clip, field, pattern):
    folder = _write(tmp_path / "s", clip)
    with np.load(folder / "poses.npz") as p:
        arrays = {k: p[k].copy() for k in p.files}
    if field == "t":
        arrays["t"][3, 1] = np.nan
    elif field == "K":
        arrays["K"][0, 2] = np.inf
    elif field == "focal":
        arrays["K"][1, 1] = 0.0
    else:
        arrays["timestamps"][5] = np.nan
    np.savez(folder / "poses.npz", **arrays)
    with pytest.raises(SequenceFormatError, match=pattern) as err:
        SequenceFolderDataset(folder)
    assert "poses.npz" in str(err.value)


def test_split_keeps_the_folders_that_name_it(tmp_path, clip):
    for name, split in (("a", "train"), ("b", "eval"), ("c", None)):
        write_sequence(tmp_path / name, clip["frames"], clip["R"], clip["t"], clip["K"],
                       meta={"split": split} if split else None)  # fmt: skip
    folders = lambda ds: sorted(s.folder.name for s in ds.sequences)  # noqa: E731
    assert folders(SequenceFolderDataset(tmp_path, split="train")) == ["a", "c"]
    assert folders(SequenceFolderDataset(tmp_path, split="eval")) == ["b", "c"]
    assert folders(SequenceFolderDataset(tmp_path)) == ["a", "b", "c"]
    with pytest.raises(SequenceFormatError, match=r"no sequence folder of split 'val'"):
        SequenceFolderDataset([tmp_path / "a", tmp_path / "b"], split="val")
