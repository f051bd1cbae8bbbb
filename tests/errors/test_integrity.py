"""A checkpoint, an export and a sequence folder are what they claim to be, or they are refused before
anything uses them; a metric, op or advantage given input that describes nothing raises, or says NaN
where "no evidence" is its documented answer."""

import json
import zipfile

import numpy as np
import pytest
import torch
from _fault_child import Line, fit
from _references import intrinsics, random_pairs

from rlwg.data.sequences import SequenceFolderDataset, SequenceFormatError, write_sequence
from rlwg.files import atomic_folder, load_torch
from rlwg.metrics import DTRI
from rlwg.metrics.functional import dtri
from rlwg.models import ActionDiT, load_pretrained, load_world_model, save_pretrained
from rlwg.ops import so3_geodesic
from rlwg.rewards import dtri_pair_ratios, group_advantages
from rlwg.training.checkpointing import AtomicCheckpointIO, check_resume_checkpoint

# ------------------------------------------------------------------------------- checkpoints, exports


def _flip_entry_bytes(path, count=192):
    """Flip up to ``count`` bytes inside the largest tensor entry of a torch zip archive (not its headers)."""
    with zipfile.ZipFile(path) as archive:
        info = max((i for i in archive.infolist() if "/data/" in i.filename), key=lambda i: i.file_size)
    data = bytearray(path.read_bytes())
    header = info.header_offset  # local file header: 30 bytes, then the name and the extra field
    name_len = int.from_bytes(data[header + 26 : header + 28], "little")
    extra_len = int.from_bytes(data[header + 28 : header + 30], "little")
    start = header + 30 + name_len + extra_len
    for k in range(start, start + min(count, info.file_size)):
        data[k] ^= 0x5A
    path.write_bytes(bytes(data))


def test_a_checkpoint_with_flipped_bytes_is_refused_before_training(tmp_path):
    root = tmp_path / "run"
    fit(root, 2, kill_at=None, ckpt=None, lr=0.05)
    last = root / "checkpoints" / "last.ckpt"
    check_resume_checkpoint(last, Line())  # whole: accepted
    torch.load(last, weights_only=False)
    _flip_entry_bytes(last)
    torch.load(last, weights_only=False)  # torch alone loads other numbers without a word
    damaged = last.read_bytes()
    with pytest.raises(ValueError, match=f"{last} is damaged: Bad CRC-32 .*resume from another checkpoint"):
        check_resume_checkpoint(last, Line())
    (root / "final.pt").unlink()
    with pytest.raises(ValueError, match=f"{last} is damaged"):
        fit(root, 4, kill_at=None, ckpt=last, lr=0.05)
    assert last.read_bytes() == damaged and not (root / "final.pt").exists()  # nothing trained, nothing saved


def test_checkpoints_carry_their_crc_even_when_torch_is_told_not_to(tmp_path):
    path = tmp_path / "a.ckpt"
    before = torch.serialization.get_crc32_options()
    torch.serialization.set_crc32_options(False)
    try:
        AtomicCheckpointIO().save_checkpoint({"w": torch.arange(64.0)}, path)
    finally:
        torch.serialization.set_crc32_options(before)
    assert torch.equal(AtomicCheckpointIO().load_checkpoint(path)["w"], torch.arange(64.0))
    _flip_entry_bytes(path, count=8)
    with pytest.raises(ValueError, match=f"{path} is damaged"):
        AtomicCheckpointIO().load_checkpoint(path)


def test_a_world_model_ckpt_with_flipped_bytes_is_refused(tmp_path):
    model = ActionDiT(patch_size=4, dim=16, depth=1, heads=2)
    ckpt = tmp_path / "sft.ckpt"
    config = {"architecture": "ActionDiT", "model_kwargs": model.config}
    state = {f"world_model.{k}": v for k, v in model.state_dict().items()}
    torch.save({"state_dict": state, "world_model_config": config}, ckpt)
    load_world_model(ckpt)
    _flip_entry_bytes(ckpt)
    with pytest.raises(ValueError, match=f"{ckpt} is damaged"):
        load_world_model(ckpt)
    with pytest.raises(ValueError, match=f"{ckpt} is damaged"):
        load_torch(ckpt, weights_only=False)


@pytest.fixture
def export(tmp_path):
    torch.manual_seed(0)
    weights, _ = save_pretrained(ActionDiT(patch_size=4, dim=16, depth=1, heads=2), tmp_path / "wm")
    return weights


def test_world_model_weights_with_flipped_bytes_are_refused(export):
    load_pretrained(export)
    data = bytearray(export.read_bytes())
    for k in range(len(data) - 192, len(data)):  # the last tensor's bytes: still a readable file
        data[k] ^= 0x5A
    export.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=f"{export} is damaged or was replaced: its SHA-256 .* in .*wm.json"):
        load_pretrained(export)
    with pytest.raises(ValueError, match="is damaged or was replaced"):
        load_world_model(export)


def test_weights_of_another_export_beside_a_json_are_refused(export, tmp_path):
    torch.manual_seed(1)
    other, _ = save_pretrained(ActionDiT(patch_size=4, dim=16, depth=1, heads=2), tmp_path / "other")
    export.write_bytes(other.read_bytes())  # same architecture: the state dict alone would fit
    with pytest.raises(ValueError, match="is damaged or was replaced"):
        load_pretrained(export)


def test_the_shipped_world_model_passes_its_check():
    from rlwg.models.pretrained import read_pretrained_config

    assert len(read_pretrained_config("sft_default")["weights_sha256"]) == 64
    load_pretrained("sft_default")


def test_atomic_folder_refuses_to_replace_a_file(tmp_path):
    dest = tmp_path / "vae"
    dest.write_text("keep me")
    with pytest.raises(NotADirectoryError, match=f"{dest} is a file, not a folder"):
        with atomic_folder(dest) as tmp:
            (tmp / "x").write_text("new")
    assert dest.read_text() == "keep me" and sorted(p.name for p in tmp_path.iterdir()) == ["vae"]


# ------------------------------------------------------------------------------------ sequence folders

N, H, W = 4, 6, 8


def _folder(tmp_path, name="seq", h=H, w=W, **meta):
    frames = np.random.default_rng(0).integers(0, 255, (N, h, w, 3), dtype=np.uint8)
    R, t = np.tile(np.eye(3), (N, 1, 1)), np.zeros((N, 3))
    return write_sequence(tmp_path / name, frames, R, t, intrinsics(h, w).numpy(), fps=4.0, meta=meta)


def _edit_meta(folder, **fields):
    meta = json.loads((folder / "meta.json").read_text())
    (folder / "meta.json").write_text(json.dumps(meta | fields))
    return folder / "meta.json"


@pytest.mark.parametrize(
    "fields, message",
    [
        ({"split": "Train"}, "'split' must be a lower-case name such as 'train' or 'eval', got 'Train'"),
        ({"split": ["train"]}, r"'split' must be a lower-case name .* got \['train'\]"),
        ({"metric_scale": "false"}, "'metric_scale' must be true or false, got 'false'"),
        ({"fps": 0}, r"'fps' must be a number > 0 \(frames per second\), got 0"),
        ({"fps": "10"}, "'fps' must be a number > 0 .* got '10'"),
        ({"version": "1"}, "'version' must be an integer, got '1'"),
    ],
)
def test_loose_meta_fields_name_the_file_and_the_field(tmp_path, fields, message):
    meta_path = _edit_meta(_folder(tmp_path), **fields)
    with pytest.raises(SequenceFormatError, match=f"{meta_path}: {message}"):
        SequenceFolderDataset(tmp_path / "seq", num_frames=N)


@pytest.mark.parametrize("content, message", [(b"null", "must hold a JSON object, got NoneType"),
                                              (b"[1, 2]", "must hold a JSON object, got list"),
                                              (b'{"format": "\xff"}', "not UTF-8 text")])  # fmt: skip
def test_a_meta_json_that_is_no_object_names_the_file(tmp_path, content, message):
    folder = _folder(tmp_path)
    (folder / "meta.json").write_bytes(content)
    with pytest.raises(SequenceFormatError, match=f"{folder / 'meta.json'}: {message}"):
        SequenceFolderDataset(folder, num_frames=N)


def test_a_principal_point_outside_the_frames_is_refused_on_write_and_read(tmp_path):
    frames = np.zeros((N, H, W, 3), np.uint8)
    K = intrinsics(H, W).numpy()
    K[0, 2] = 100.0 * W
    with pytest.raises(ValueError, match=r"principal point cx = 800 lies outside the 8 x 6 frames"):
        write_sequence(tmp_path / "new", frames, np.tile(np.eye(3), (N, 1, 1)), np.zeros((N, 3)), K)
    folder = _folder(tmp_path)
    with np.load(folder / "poses.npz") as p:
        poses = dict(p)
    np.savez(folder / "poses.npz", **(poses | {"K": K}))
    with pytest.raises(SequenceFormatError, match=f"{folder / 'poses.npz'}: K's principal point cx = 800"):
        SequenceFolderDataset(folder, num_frames=N)


def test_poses_of_strings_name_the_file(tmp_path):
    folder = _folder(tmp_path)
    with np.load(folder / "poses.npz") as p:
        poses = dict(p)
    np.savez(folder / "poses.npz", **(poses | {"R": np.array(["eye"] * N)}))
    with pytest.raises(SequenceFormatError, match=f"{folder / 'poses.npz'}: 'R' must be numbers"):
        SequenceFolderDataset(folder, num_frames=N)


def test_two_frame_sizes_in_one_folder_are_named_at_construction(tmp_path):
    _folder(tmp_path, "a")
    _folder(tmp_path, "b", h=H + 2, w=W + 2)
    with pytest.raises(
        SequenceFormatError, match=r"a has 8 x 6 frames but .*b 10 x 8: .*pass height and width"
    ):
        SequenceFolderDataset(tmp_path, num_frames=N)
    assert len(SequenceFolderDataset(tmp_path, num_frames=N, height=H, width=W)) == 2  # resized: one size


def test_meta_split_and_metric_scale_that_are_right_still_read(tmp_path):
    _folder(tmp_path, "a", split="train", metric_scale=False)
    _folder(tmp_path, "b", split="eval", metric_scale=True)
    train = SequenceFolderDataset(tmp_path, num_frames=N, split="train")
    assert [s.folder.name for s in train.sequences] == ["a"] and train.metric_scale is False


# ------------------------------------------------------------------------------- metrics, ops, rewards


def _pairs():
    d_src, d_tgt, R, t, K = random_pairs(2, seed=0)
    return [d_src, d_tgt, R, t, K, K.clone()]


@pytest.mark.parametrize(
    "arg, index, value, problem",
    [
        (2, (0, 0, 0), float("nan"), "R holds NaN or inf"),
        (3, (0, 1), float("inf"), "t holds NaN or inf"),
        (4, (0, 0, 0), 0.0, "K_src's focal lengths fx, fy must be > 0 pixels"),
        (4, (0, 0, 2), float("nan"), "K_src holds NaN or inf"),
        (5, (0, 1, 1), -30.0, "K_tgt's focal lengths fx, fy must be > 0 pixels"),
    ],
)
def test_dtri_refuses_a_pair_without_a_camera_and_the_reward_calls_it_no_evidence(arg, index, value, problem):
    args = _pairs()
    good = dtri(*args)
    args[arg] = args[arg].clone()
    args[arg][index] = value
    with pytest.raises(ValueError, match=f"dtri: pair 0: {problem}"):
        dtri(*args)
    metric = DTRI()
    with pytest.raises(ValueError, match=f"DTRI: pair 0: {problem}"):
        metric.update(*args)
    # the reward's per-pair ratios: the broken pair has no evidence (NaN), the other keeps its value
    d_src, d_tgt, R, t, K_src, K_tgt = args
    depth = torch.stack([d_src[1], d_tgt[1]])[None]  # pair 1, untouched
    clean = dtri_pair_ratios(depth, R[1:2, None], t[1:2, None], K_src[1])
    depth0 = torch.stack([d_src[0], d_tgt[0]])[None]
    K_pair = torch.stack([K_src[0], K_tgt[0]])[None]  # (1, 2, 3, 3): frame 0's and frame 1's
    broken = dtri_pair_ratios(depth0, R[0:1, None], t[0:1, None], K_pair)
    assert torch.isnan(broken).all() and torch.isfinite(clean).all()
    assert torch.isfinite(good)


def test_so3_geodesic_of_a_matrix_with_inf_or_nan_is_nan():
    Q, _ = torch.linalg.qr(torch.randn(3, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64))
    Q = Q * torch.linalg.det(Q)  # a proper rotation with no zero entry, so inf meets no 0 (inf * 0 = NaN)
    R = Q.repeat(4, 1, 1)
    R[1, 1, 2] = float("inf")
    R[2, 0, 0] = -float("inf")
    R[3, 2, 1] = float("nan")
    angle = so3_geodesic(R, Q)
    assert angle[0].abs() < 1e-6 and torch.isnan(angle[1:]).all()


@pytest.mark.parametrize("as_dict", [False, True])
def test_complex_rewards_are_refused_by_the_group_advantage(as_dict):
    r = torch.tensor([1.0 + 2j, 0.5 + 0j, -1.0 + 0j, 0.0 + 1j])
    rewards = {"trans": r} if as_dict else r[:, None]
    name = "reward 'trans'" if as_dict else "rewards"
    with pytest.raises(ValueError, match=f"{name} must hold real numbers, got dtype torch.complex64"):
        group_advantages(rewards, group_size=2)


def test_evaluator_weights_with_flipped_bytes_are_refused(tmp_path):
    from rlwg.evaluators.tiny_geometry import TinyGeometryNet
    from rlwg.evaluators.tiny_geometry import load_pretrained as load_evaluator
    from rlwg.evaluators.tiny_geometry import save_pretrained as save_evaluator

    torch.manual_seed(0)
    weights = save_evaluator(TinyGeometryNet(dim=32, depth=1, heads=2, widths=(8, 8, 16)), "ev", tmp_path)
    assert len(json.loads((tmp_path / "ev.json").read_text())["weights_sha256"]) == 64
    load_evaluator("ev", directory=tmp_path)
    data = bytearray(weights.read_bytes())
    for k in range(len(data) - 192, len(data)):
        data[k] ^= 0x5A
    weights.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"ev.safetensors is damaged or was replaced: .* in .*ev.json"):
        load_evaluator("ev", directory=tmp_path)
    assert load_evaluator("tiny_geometry") is not None  # the shipped evaluator passes its own check
