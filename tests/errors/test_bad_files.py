"""Bad files: truncated or corrupt weights, archives and images, weights of the wrong kind, checkpoints
that cannot be resumed, a sequence writer given bad values. Each error names the file and the cause; a
failed write leaves nothing."""

import json
import shutil

import numpy as np
import pytest
import torch
from _references import intrinsics

from rlwg.data.sequences import SequenceFolderDataset, SequenceFormatError, write_sequence
from rlwg.evaluators.tiny_geometry import load_init_weights
from rlwg.evaluators.tiny_geometry import load_pretrained as load_evaluator
from rlwg.files import TEMP_TAG, remove_stale_temps, temp_path
from rlwg.models import ActionDiT, load_pretrained, save_pretrained
from rlwg.models.pretrained import WEIGHTS_DIR

# ------------------------------------------------------------------------------------------- weights


@pytest.fixture
def export(tmp_path):
    torch.manual_seed(0)
    weights, _ = save_pretrained(ActionDiT(patch_size=4, dim=16, depth=1, heads=2), tmp_path / "wm")
    return weights


@pytest.mark.parametrize("damage", ["truncate", "garble"])
def test_a_damaged_safetensors_names_its_path(export, damage):
    data = export.read_bytes()
    export.write_bytes(data[: len(data) // 2] if damage == "truncate" else b"\xff" * 64 + data[64:])
    with pytest.raises(
        ValueError, match=f"{export} is not a readable .safetensors file .*export or download it again"
    ):
        load_pretrained(export)


def test_damaged_evaluator_weights_name_their_path(tmp_path):
    for suffix in (".safetensors", ".json"):
        shutil.copy(WEIGHTS_DIR / f"tiny_geometry{suffix}", tmp_path / f"tiny_geometry{suffix}")
    weights = tmp_path / "tiny_geometry.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])
    with pytest.raises(ValueError, match=f"{weights} is not a readable .safetensors file"):
        load_evaluator("tiny_geometry", directory=tmp_path)
    with pytest.raises(ValueError, match=f"{weights} is not a readable .safetensors file"):
        load_init_weights(str(weights))
    (tmp_path / "tiny_geometry.json").write_text("{not json")
    with pytest.raises(ValueError, match="tiny_geometry.json is not valid JSON"):
        load_evaluator("tiny_geometry", directory=tmp_path)


def test_weights_of_the_wrong_kind_say_what_they_are():
    with pytest.raises(
        ValueError, match=r"tiny_geometry.json does not describe a world model \(3D evaluator weights"
    ):
        load_pretrained("tiny_geometry")
    with pytest.raises(ValueError, match=r"sft_default.json has no 'config'.*\(world-model weights"):
        load_evaluator("sft_default")


def test_weights_that_do_not_fit_their_json_name_both_files(export):
    config = json.loads(export.with_suffix(".json").read_text())
    config["model_kwargs"]["dim"] = 32
    export.with_suffix(".json").write_text(json.dumps(config))
    with pytest.raises(
        ValueError, match=f"{export} does not match the architecture in {export.with_suffix('.json')}"
    ):
        load_pretrained(export)


def test_stale_temps_of_dead_writers_are_removed_and_live_ones_kept(tmp_path, export):
    dead = tmp_path / f".wm.safetensors{TEMP_TAG}999999999-0123abcd"  # no such process
    dead.write_bytes(b"half")
    live = temp_path(tmp_path / "wm.safetensors")  # this process: a write in progress
    live.write_bytes(b"half")
    assert remove_stale_temps(tmp_path) == [dead]
    assert live.exists() and not dead.exists()
    live.unlink()
    dead.write_bytes(b"half")
    save_pretrained(load_pretrained(export), tmp_path / "wm")  # a writer sweeps its folder first
    assert not dead.exists()


# ---------------------------------------------------------------------------------------- sequences

N, H, W = 4, 6, 8


def _sequence(**overrides):
    args = {
        "frames": np.random.default_rng(0).integers(0, 255, (N, H, W, 3), dtype=np.uint8),
        "R": np.tile(np.eye(3), (N, 1, 1)),
        "t": np.zeros((N, 3)),
        "K": intrinsics(H, W).numpy(),
    }
    return args | overrides


def _nan_at(shape, index):
    x = np.zeros(shape)
    x[index] = np.nan
    return x


@pytest.mark.parametrize(
    ("overrides", "kwargs", "message"),
    [
        ({"t": _nan_at((N, 3), (2, 1))}, {}, r"t holds NaN or inf \(frame 2\)"),
        ({"K": np.where(np.eye(3) == 1, np.inf, intrinsics(H, W).numpy())}, {}, "K holds NaN or inf"),
        ({"K": np.diag([0.0, 5.0, 1.0])}, {}, "focal lengths fx = K.0, 0. and fy = K.1, 1. must be > 0"),
        ({"K": np.array([[5.0, 0.3, 3.5], [0, 5.0, 2.5], [0, 0, 1]])}, {}, "no skew"),
        ({}, {"timestamps": np.array([0.0, 0.25, np.nan, 0.75])}, "timestamps must be .* finite"),
        ({}, {"timestamps": np.array([0.0, 0.25, 0.25, 0.75])}, "strictly increasing"),
        ({}, {"fps": 0.0}, "fps must be a finite number > 0"),
        ({}, {"fps": float("nan")}, "fps must be a finite number > 0"),
        ({}, {"depth": np.ones((N, H, W + 1))}, r"depth must have shape \(N, H, W\)"),
        ({}, {"meta": {"num_frames": 99}}, r"meta must not set \['num_frames'\]"),
        ({}, {"meta": {"when": object()}}, "meta must be JSON-serialisable"),
        ({"frames": np.full((N, 3, H, W), np.nan)}, {}, "frames hold NaN or inf"),
    ],
)
def test_write_sequence_checks_everything_before_writing_anything(tmp_path, overrides, kwargs, message):
    with pytest.raises(ValueError, match=message):
        write_sequence(tmp_path / "seq", **_sequence(**overrides), **kwargs)
    assert list(tmp_path.iterdir()) == []  # no folder, no temp


def test_write_sequence_replaces_a_sequence_whole_and_refuses_other_folders(tmp_path):
    folder = write_sequence(tmp_path / "seq", **_sequence(), depth=np.ones((N, H, W)))
    write_sequence(folder, **_sequence(frames=np.zeros((N, H, W, 3), np.uint8)))  # no depth this time
    assert not (folder / "depth.npz").exists()  # nothing of the old sequence survives
    assert SequenceFolderDataset(folder, num_frames=N)[0]["frames"].max() == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seq"]
    other = tmp_path / "notes"
    other.mkdir()
    (other / "todo.txt").write_text("keep me")
    with pytest.raises(ValueError, match="exists and is not a sequence folder"):
        write_sequence(other, **_sequence())
    assert (other / "todo.txt").read_text() == "keep me"


@pytest.mark.parametrize("name", ["poses.npz", "depth.npz", "frames.npz"])
def test_a_truncated_npz_names_its_file(tmp_path, name):
    folder = write_sequence(tmp_path / "seq", **_sequence(), depth=np.ones((N, H, W)), frames_format="npz")
    path = folder / name
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(SequenceFormatError, match=f"{path}: not a readable .npz .*write it again"):
        SequenceFolderDataset(folder, num_frames=N)[0]


def test_a_png_of_the_wrong_size_names_its_file(tmp_path):
    import cv2

    folder = write_sequence(tmp_path / "seq", **_sequence())
    png = folder / "frames" / "000002.png"
    cv2.imwrite(str(png), np.zeros((H, W + 2, 3), np.uint8))
    with pytest.raises(SequenceFormatError, match=f"{png}: {W + 2} x {H} pixels, meta.json says {W} x {H}"):
        SequenceFolderDataset(folder, num_frames=N)[0]


def test_non_finite_poses_on_disk_name_the_file(tmp_path):
    folder = write_sequence(tmp_path / "seq", **_sequence())
    np.savez(folder / "poses.npz", R=np.tile(np.eye(3), (N, 1, 1)), t=_nan_at((N, 3), (1, 0)),
             K=intrinsics(H, W).numpy(), timestamps=np.arange(N) / 4.0)  # fmt: skip
    with pytest.raises(SequenceFormatError, match=rf"{folder / 'poses.npz'}: t holds NaN or inf \(frame 1\)"):
        SequenceFolderDataset(folder, num_frames=N)


def test_meta_sizes_must_be_positive_integers(tmp_path):
    folder = write_sequence(tmp_path / "seq", **_sequence())
    meta = json.loads((folder / "meta.json").read_text())
    (folder / "meta.json").write_text(json.dumps(meta | {"height": "six"}))
    with pytest.raises(SequenceFormatError, match="'height' must be a positive integer, got 'six'"):
        SequenceFolderDataset(folder, num_frames=N)


# ------------------------------------------------------------------------------ evaluation records


def test_evaluate_refuses_records_whose_settings_are_unknown(tmp_path):
    from rlwg.evaluate import main

    out = tmp_path / "eval"
    out.mkdir()
    (out / "results.jsonl").write_text(
        '{"checkpoint": "copy-x0", "regime": "seen", "index": 0, "rollout": 0}\n'
    )
    for extra in ([], ["--resume"]):
        with pytest.raises(SystemExit, match="results.jsonl exists but .*run.json does not"):
            main(["--out", str(out), "--checkpoints", "copy-x0", "--regimes", "seen", *extra])
    (out / "run.json").write_text("{half")
    with pytest.raises(SystemExit, match="run.json is not valid JSON"):
        main(["--out", str(out), "--checkpoints", "copy-x0", "--regimes", "seen", "--resume"])


def test_a_corrupt_world_model_ckpt_names_its_path(tmp_path):
    from rlwg.models import load_world_model

    ckpt = tmp_path / "sft.ckpt"
    torch.save({"state_dict": {}, "world_model_config": {}}, ckpt)
    ckpt.write_bytes(ckpt.read_bytes()[:100])
    with pytest.raises(ValueError, match=f"{ckpt} is not a readable torch file"):
        load_world_model(str(ckpt))


def test_a_corrupt_render_cache_entry_names_its_path(tmp_path):
    from rlwg.data.synthetic import SyntheticSequenceDataset

    dataset = SyntheticSequenceDataset("seen", "eval", 1, height=16, width=16, cache_dir=tmp_path)
    dataset[0]
    (entry,) = tmp_path.rglob("0000000.pt")
    entry.write_bytes(entry.read_bytes()[:64])
    with pytest.raises(
        ValueError, match=f"{entry} is not a readable torch file .*delete it to render it again"
    ):
        dataset[0]
    assert not [p for p in tmp_path.rglob("*") if TEMP_TAG in p.name]
