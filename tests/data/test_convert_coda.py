"""``python -m rlwg.convert coda`` on a CODa-shaped folder with known camera poses."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from convert_fixtures import CODA_P, CODA_SIZE, frame_colour, red_of, relative, write_coda

import rlwg.data.convert.common as common
from rlwg.convert import main
from rlwg.data.sequences import SequenceFolderDataset

SIZE = (24, 32)


def _convert(root, out, *extra):
    return main(["coda", str(root), "--sequence", "3", "--out", str(out), "--size", *map(str, SIZE),
                 "--eval-fraction", "0.25", "--no-progress", *extra])  # fmt: skip


@pytest.fixture
def coda(tmp_path):
    root = tmp_path / "CODa"
    return root, write_coda(root)


def _expected_K():
    """K of the rectified projection after covering SIZE and centre-cropping (pixel-centre rule)."""
    fx, fy, cx, cy = CODA_P
    h, w = CODA_SIZE
    s = max(SIZE[0] / h, SIZE[1] / w)
    rh, rw = round(h * s), round(w * s)
    sx, sy, y0, x0 = rw / w, rh / h, (rh - SIZE[0]) // 2, (rw - SIZE[1]) // 2
    return np.array(
        [[fx * sx, 0, (cx + 0.5) * sx - 0.5 - x0], [0, fy * sy, (cy + 0.5) * sy - 0.5 - y0], [0, 0, 1]]
    )


def test_poses_intrinsics_and_frames_are_recovered(coda, tmp_path):
    root, T_true = coda
    out = tmp_path / "out"
    manifest = json.loads(_convert(root, out).read_text())
    # frames 0, 1 have no pose (the pose file starts two frames late): 58 frames, 4 windows of 13;
    # the last window is eval, the one before it the gap
    assert manifest["recordings"]["coda_3_cam0"]["dropped_frames"] == 2
    assert manifest["counts"] == {"train": 2, "eval": 1}
    assert sorted(manifest["sequences"]) == [
        "coda_3_cam0_0000002",
        "coda_3_cam0_0000015",
        "coda_3_cam0_0000041",
    ]
    for name, entry in manifest["sequences"].items():
        folder = out / name
        frames = np.asarray(entry["source_frames"])
        assert frames.tolist() == list(range(frames[0], frames[0] + 13))
        with np.load(folder / "poses.npz") as p:
            T = np.tile(np.eye(4), (13, 1, 1))
            T[:, :3, :3], T[:, :3, 3] = p["R"], p["t"]
            np.testing.assert_allclose(T, relative(T_true, frames[0], frames), atol=1e-7)
            np.testing.assert_allclose(p["K"], _expected_K(), atol=1e-9)
            np.testing.assert_allclose(p["timestamps"], 0.1 * np.arange(13), atol=1e-6)
        meta = json.loads((folder / "meta.json").read_text())
        assert meta["split"] == entry["split"] and meta["metric_scale"] is True
        assert (meta["height"], meta["width"]) == SIZE
    train = SequenceFolderDataset(out, split="train")
    evals = SequenceFolderDataset(out, split="eval")
    assert len(train) == 2 and len(evals) == 1 and train.metric_scale is True
    w = train[1]
    expected = [frame_colour(k)[0] for k in range(15, 28)]
    np.testing.assert_allclose(red_of(w["frames"].numpy()), expected, atol=3)
    assert w["actions"].shape == (12, 6) and w["frames"].shape == (13, 3, *SIZE)


def test_fps_subsampling(coda, tmp_path):
    root, T_true = coda
    manifest = json.loads(_convert(root, tmp_path / "out", "--fps", "5", "--eval-fraction", "0").read_text())
    entries = list(manifest["sequences"].values())  # 29 of the 58 frames at 5 Hz: two windows
    assert [e["source_frames"][0] for e in entries] == [2, 28]
    for e in entries:
        assert np.diff(e["source_frames"]).tolist() == [2] * 12


def _break(root: Path, what: str) -> str:
    calib = root / "calibrations" / "3"
    if what == "non_orthonormal":
        text = (calib / "calib_os1_to_cam0.yaml").read_text()
        nums = text.split("[")[1].split("]")[0].split(",")
        nums[0] = str(float(nums[0]) + 0.3)
        (calib / "calib_os1_to_cam0.yaml").write_text(text.split("[")[0] + "[" + ",".join(nums) + "]\n")
        return r"calib_os1_to_cam0.yaml: the rotation part is not orthonormal"
    poses = root / "poses" / "dense" / "3.txt"
    lines = poses.read_text().splitlines()
    if what == "non_finite":
        parts = lines[4].split()
        parts[2] = "nan"
        lines[4] = " ".join(parts)
        poses.write_text("\n".join(lines) + "\n")
        return r"dense/3.txt: row 5: position is NaN or inf"
    if what == "non_unit_quaternion":
        parts = lines[7].split()
        parts[4] = "0.5"
        lines[7] = " ".join(parts)
        poses.write_text("\n".join(lines) + "\n")
        return r"dense/3.txt: row 8: quaternion .* is not a finite unit quaternion"
    if what == "never_match":
        shifted = [" ".join([f"{float(line.split()[0]) + 1000:.6f}"] + line.split()[1:]) for line in lines]
        poses.write_text("\n".join(shifted) + "\n")
        return r"timestamps/3.txt: no frame timestamp lies within 0.05 s of a pose of .*dense/3.txt"
    if what == "unreadable_image":
        (root / "2d_rect" / "cam0" / "3" / "2d_rect_cam0_3_20.jpg").write_bytes(b"\xff\xd8 truncated")
        return r"2d_rect_cam0_3_20.jpg: truncated JPEG \(no end-of-image marker\)"
    if what == "missing_calibration":
        (calib / "calib_cam0_intrinsics.yaml").unlink()
        return r"calib_cam0_intrinsics.yaml: calibration file is missing"
    if what == "missing_poses":
        shutil.rmtree(root / "poses")
        return r"no pose file for sequence 3: tried .*dense_global/3.txt, .*dense/3.txt"
    raise AssertionError(what)


@pytest.mark.parametrize(
    "what",
    ["non_orthonormal", "non_finite", "non_unit_quaternion", "never_match", "unreadable_image",
     "missing_calibration", "missing_poses"],
)  # fmt: skip
def test_malformed_inputs_name_the_file_and_the_problem(coda, tmp_path, what, capsys):
    root, _ = coda
    pattern = _break(root, what)
    with pytest.raises(SystemExit) as err:
        _convert(root, tmp_path / "out")
    assert err.value.code != 0
    import re

    assert re.search(pattern, str(err.value.code)), str(err.value.code)


def test_interrupted_conversion_resumes_to_the_same_manifest(coda, tmp_path, monkeypatch):
    root, _ = coda
    reference = json.loads(_convert(root, tmp_path / "ref").read_text())
    out = tmp_path / "out"
    real = common.write_sequence
    calls = []

    def dies_on_second(folder, *args, **kwargs):
        calls.append(Path(folder).name)
        real(folder, *args, **kwargs)  # the temp folder is complete, the rename never happens
        if len(calls) == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(common, "write_sequence", dies_on_second)
    with pytest.raises(KeyboardInterrupt):
        _convert(root, out)
    assert (out / ".partial" / calls[1]).is_dir()  # a stale temp, invisible to the readers
    assert len(SequenceFolderDataset(out)) == 1
    monkeypatch.setattr(common, "write_sequence", real)
    calls.clear()
    monkeypatch.setattr(
        common, "write_sequence", lambda f, *a, **k: (calls.append(Path(f).name), real(f, *a, **k))
    )
    manifest = json.loads(_convert(root, out).read_text())
    assert len(calls) == 2  # the finished sequence was not rewritten
    assert manifest == reference
    assert list((out / ".partial").iterdir()) == []
    with pytest.raises(SystemExit, match=r"other options or inputs \(before -> now: --seed: 0 -> 5\)"):
        _convert(root, out, "--seed", "5")
