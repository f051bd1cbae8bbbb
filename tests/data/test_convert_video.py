"""``python -m rlwg.convert video`` on an MP4 written by cv2.VideoWriter with a TUM trajectory."""

import json

import numpy as np
import pytest
from convert_fixtures import frame_offset, relative, write_video

from rlwg.convert import main
from rlwg.data.sequences import SequenceFolderDataset

INTRINSICS = ("40", "41", "31.5", "23.5")


def _convert(video, traj, out, *extra):
    return main(["video", str(video), str(traj), "--intrinsics", *INTRINSICS, "--out", str(out),
                 "--size", "48", "64", "--eval-fraction", "0", "--no-progress", *extra])  # fmt: skip


def test_video_and_tum_poses_are_recovered(tmp_path):
    video, traj, T_true = write_video(tmp_path / "src", n=40, skip=(20,))
    manifest = json.loads(_convert(video, traj, tmp_path / "out").read_text())
    assert manifest["recordings"]["video_walk"]["dropped_frames"] == 1  # frame 20 has no pose
    starts = []
    for name, entry in manifest["sequences"].items():
        frames = np.asarray(entry["source_frames"])
        starts.append(int(frames[0]))
        with np.load(tmp_path / "out" / name / "poses.npz") as p:
            T = np.tile(np.eye(4), (13, 1, 1))
            T[:, :3, :3], T[:, :3, 3] = p["R"], p["t"]
            np.testing.assert_allclose(T, relative(T_true, frames[0], frames), atol=1e-7)
            np.testing.assert_allclose(p["K"], [[40, 0, 31.5], [0, 41, 23.5], [0, 0, 1]])
        meta = json.loads((tmp_path / "out" / name / "meta.json").read_text())
        assert meta["metric_scale"] is False and meta["source"] == "video"
    assert starts == [0, 21]  # frames 0..19, then 21..39: no window spans the missing pose
    ds = SequenceFolderDataset(tmp_path / "out")
    assert ds.metric_scale is False
    assert frame_offset(ds[1]["frames"].numpy(), range(21, 34)) == 0


def test_trajectory_timestamps_as_frame_numbers_and_offsets(tmp_path):
    video, traj, T_true = write_video(tmp_path / "src", n=30)
    lines = traj.read_text().splitlines()
    frames_file = tmp_path / "frames_tum.txt"
    frames_file.write_text(
        "\n".join(f"{k} " + " ".join(l.split()[1:]) for k, l in enumerate(lines[1:])) + "\n"
    )
    manifest = json.loads(
        _convert(video, frames_file, tmp_path / "a", "--trajectory-time", "frames").read_text()
    )
    assert [e["source_frames"][0] for e in manifest["sequences"].values()] == [0, 13]
    with pytest.raises(SystemExit, match=r"walk_tum.txt: no pose lies within 0.05 of a frame of .*walk.mp4"):
        _convert(video, traj, tmp_path / "b", "--time-offset", "100")


@pytest.mark.parametrize(
    "edit, pattern",
    [
        (lambda p: p[:3] + ["nan"] + p[4:], r"walk_tum.txt: row 6: position is NaN or inf"),
        (lambda p: p[:4] + ["0.9", "0.9"] + p[6:], r"walk_tum.txt: row 6: quaternion .* not a finite unit"),
        (lambda p: p[:5], r"walk_tum.txt: line 7: expected 8 numbers"),
    ],
)
def test_malformed_trajectories_name_the_file(tmp_path, edit, pattern):
    video, traj, _ = write_video(tmp_path / "src", n=20)
    lines = traj.read_text().splitlines()
    lines[6] = " ".join(edit(lines[6].split()))  # line 7 of the file = pose row 6 (after the comment)
    traj.write_text("\n".join(lines) + "\n")
    with pytest.raises(SystemExit, match=pattern):
        _convert(video, traj, tmp_path / "out")


def test_unreadable_video(tmp_path):
    _, traj, _ = write_video(tmp_path / "src", n=20)
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"\x00" * 100)
    with pytest.raises(SystemExit, match=r"bad.mp4: OpenCV cannot open this video"):
        _convert(bad, traj, tmp_path / "out")


@pytest.mark.slow  # about 35 s on 2 shared cores (the evaluator and the tables)
def test_evaluate_aligns_the_scale_of_scale_free_data(tmp_path):
    """rlwg.evaluate on converted video: T after least-squares alignment, said in the report; the
    counterfactual regime has no PSNR (no recording of mirrored actions)."""
    from rlwg.evaluate import main as evaluate

    video, traj, _ = write_video(tmp_path / "src", n=40)
    _convert(video, traj, tmp_path / "walk", "--eval-fraction", "0.5", "--size", "32", "32")
    report = evaluate(["--data", str(tmp_path / "walk"), "--regimes", "seen", "counterfactual",
                       "--checkpoints", "copy-x0", "--num-sequences", "1", "--rollouts", "1",
                       "--out", str(tmp_path / "eval"), "--no-figures", "--no-progress"])  # fmt: skip
    text = report.read_text()
    assert "T after least-squares scale alignment (the data has no metric scale)" in text
    assert "PSNR and SSIM are not available for counterfactual" in text
