"""A converted folder is what it claims to be: a rerun with other options or inputs is refused in one line,
a damaged finished sequence is written again, damaged or impossible inputs are refused before any output."""

import json
import shutil

import cv2
import numpy as np
import pytest
from convert_fixtures import write_coda, write_video

from rlwg.convert import main
from rlwg.data.sequences import SequenceFolderDataset, sequence_damage

INTRINSICS = ("40", "41", "31.5", "23.5")


def _video(video, traj, out, *extra, intrinsics=INTRINSICS):
    return main(["video", str(video), str(traj), "--intrinsics", *intrinsics, "--out", str(out),
                 "--size", "24", "32", "--eval-fraction", "0.3", "--no-progress", *extra])  # fmt: skip


def _coda(root, out, *extra):
    return main(["coda", str(root), "--sequence", "3", "--out", str(out), "--size", "24", "32",
                 "--eval-fraction", "0.25", "--no-progress", *extra])  # fmt: skip


@pytest.fixture
def walk(tmp_path):
    video, traj, _ = write_video(tmp_path / "src", n=40)
    return video, traj


def _snapshot(folder):
    files = sorted(p for p in folder.rglob("*") if p.is_file())
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in files}


def _refused(call, *patterns):
    with pytest.raises(SystemExit) as err:
        call()
    message = str(err.value.code)
    assert "\n" not in message, message  # one line
    for pattern in patterns:
        assert pattern in message, message
    return message


@pytest.mark.parametrize(
    "extra, intrinsics, named",
    [
        ((), ("80", "80", "16", "12"), "--intrinsics: [40.0, 41.0, 31.5, 23.5] -> [80.0, 80.0, 16.0, 12.0]"),
        (("--time-offset", "0.02"), INTRINSICS, "--time-offset: 0.0 -> 0.02"),
        (("--eval-fraction", "0.5"), INTRINSICS, "--eval-fraction: 0.3 -> 0.5"),
    ],
)
def test_a_rerun_with_other_options_is_refused_and_changes_nothing(tmp_path, walk, extra, intrinsics, named):
    out = tmp_path / "out"
    _video(*walk, out)
    before = _snapshot(out)
    _refused(lambda: _video(*walk, out, *extra, intrinsics=intrinsics), "other options or inputs", named)
    assert _snapshot(out) == before  # the old K and splits stay; nothing is mixed in


def test_another_video_of_the_same_name_is_refused(tmp_path, walk):
    out = tmp_path / "out"
    _video(*walk, out)
    other, traj, _ = write_video(tmp_path / "other", n=40, fps=10.0)
    frames = cv2.VideoWriter(str(other), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (64, 48))
    for k in range(40):
        frames.write(np.full((48, 64, 3), 7 * k % 255, np.uint8))  # other pictures, the same file name
    frames.release()
    _refused(lambda: _video(other, traj, out), "input video walk.mp4: sha256")


def test_sequences_of_another_conversion_are_refused_without_their_plan(tmp_path, walk):
    out = tmp_path / "out"
    _video(*walk, out)
    shutil.rmtree(out / ".plans")  # the record of the earlier run is gone; each sequence keeps its own
    _refused(
        lambda: _video(*walk, out, intrinsics=("80", "80", "16", "12")),
        "made by another conversion than this one",
        "--intrinsics",
    )


@pytest.mark.parametrize("damage", ["delete_frame", "flip_byte", "delete_poses"])
def test_a_damaged_finished_sequence_is_written_again(tmp_path, walk, damage, capsys):
    reference = json.loads(_video(*walk, tmp_path / "ref").read_text())
    out = tmp_path / "out"
    _video(*walk, out)
    name = sorted(reference["sequences"])[0]
    folder = out / name
    if damage == "delete_frame":
        (folder / "frames" / "000004.png").unlink()
    elif damage == "flip_byte":
        png = folder / "frames" / "000004.png"
        data = bytearray(png.read_bytes())
        data[len(data) // 2] ^= 0xFF
        png.write_bytes(bytes(data))
    else:
        (folder / "poses.npz").unlink()
    assert sequence_damage(folder) is not None
    capsys.readouterr()
    manifest = json.loads(_video(*walk, out).read_text())
    assert f"{name} is damaged" in capsys.readouterr().err
    assert manifest == reference  # the rewritten sequence is the uninterrupted run's, byte for byte
    assert sequence_damage(folder) is None and list((out / ".partial").iterdir()) == []


def test_a_whole_folder_passes_its_own_check(tmp_path, walk):
    out = tmp_path / "out"
    manifest = json.loads(_video(*walk, out).read_text())
    for name, entry in manifest["sequences"].items():
        assert sequence_damage(out / name) is None
        meta = json.loads((out / name / "meta.json").read_text())
        recorded = {k: v for k, v in entry["sha256"].items() if k != "meta.json"}
        assert meta["sha256"] == recorded  # what the folder says of itself is what the manifest hashed
        assert meta["conversion"]["inputs"]["video"]["name"] == "walk.mp4"
        assert meta["conversion"]["source_options"]["intrinsics"] == [40.0, 41.0, 31.5, 23.5]


@pytest.mark.parametrize(
    "extra, intrinsics, pattern",
    [
        ((), ("500", "500", "320", "240"), "principal point (cx, cy) = (320, 240) lies outside the 64 x 48"),
        ((), ("-40", "41", "31.5", "23.5"), "focal lengths > 0"),
        (("--fps", "25"), INTRINSICS, "--fps 25 is above the source's frame rate (10 fps"),
    ],
)
def test_impossible_options_are_refused_before_any_output(tmp_path, walk, extra, intrinsics, pattern):
    out = tmp_path / "out"
    _refused(lambda: _video(*walk, out, *extra, intrinsics=intrinsics), pattern)
    assert not out.exists()


def test_a_bad_tum_timestamp_names_its_line(tmp_path, walk):
    video, traj = walk
    lines = traj.read_text().splitlines()  # line 1 is a comment, line k + 2 the pose of frame k
    parts = lines[5].split()
    parts[0] = lines[3].split()[0]  # line 6 goes back in time
    lines[5] = " ".join(parts)
    traj.write_text("\n".join(lines) + "\n")
    _refused(lambda: _video(video, traj, tmp_path / "out"), "walk_tum.txt: line 6: timestamps must be")


def test_an_out_that_is_a_file_is_refused_and_kept(tmp_path, walk):
    out = tmp_path / "out"
    out.write_text("notes")
    _refused(lambda: _video(*walk, out), f"--out {out} is a file")
    assert out.read_text() == "notes"


def test_an_out_that_cannot_be_created_is_named(tmp_path, walk):
    (tmp_path / "file").write_text("notes")
    _refused(lambda: _video(*walk, tmp_path / "file" / "out"), "video: Not a directory")


def test_a_foreign_folder_of_a_sequence_name_is_kept(tmp_path, walk):
    out = tmp_path / "out"
    manifest = json.loads(_video(*walk, out).read_text())
    folder = out / sorted(manifest["sequences"])[0]
    shutil.rmtree(folder)
    folder.mkdir()
    (folder / "notes.txt").write_text("keep me")
    _refused(lambda: _video(*walk, out), f"{folder} exists and is not a sequence folder")
    assert (folder / "notes.txt").read_text() == "keep me"


def test_a_folder_of_an_earlier_rlwg_is_refused(tmp_path, walk):
    out = tmp_path / "out"
    _video(*walk, out)
    plan = out / ".plans" / "video_walk.json"
    record = json.loads(plan.read_text())
    old = {k: record[k] for k in ("recording", "settings", "sequences", "stats")}  # what it used to record
    plan.write_text(json.dumps(old))
    _refused(lambda: _video(*walk, out), "converted by an earlier rlwg that recorded neither its inputs")


def test_a_damaged_plan_names_its_file(tmp_path, walk):
    out = tmp_path / "out"
    _video(*walk, out)
    plan = out / ".plans" / "video_walk.json"
    plan.write_text(plan.read_text()[:40])
    _refused(lambda: _video(*walk, out), f"{plan}: not valid JSON")
    plan.unlink()  # as the message says: the finished sequences are then checked against their own records
    _video(*walk, out)


def test_a_truncated_coda_jpeg_is_refused(tmp_path):
    root = tmp_path / "CODa"
    write_coda(root)
    jpg = root / "2d_rect" / "cam0" / "3" / "2d_rect_cam0_3_20.jpg"
    noise = np.random.default_rng(0).integers(0, 256, (51, 61, 3), dtype=np.uint8)  # data past the header
    cv2.imwrite(str(jpg), noise)
    data = jpg.read_bytes()
    jpg.write_bytes(data[: len(data) * 2 // 3])
    assert cv2.imread(str(jpg)) is not None  # OpenCV alone decodes it, its missing half grey
    _refused(lambda: _coda(root, tmp_path / "out"), "2d_rect_cam0_3_20.jpg: truncated JPEG")


def test_a_coda_frame_of_another_size_is_refused(tmp_path):
    root = tmp_path / "CODa"
    write_coda(root)
    jpg = root / "2d_rect" / "cam0" / "3" / "2d_rect_cam0_3_20.jpg"
    cv2.imwrite(str(jpg), np.zeros((40, 50, 3), np.uint8))
    _refused(lambda: _coda(root, tmp_path / "out"), "2d_rect_cam0_3_20.jpg: 50 x 40 pixels", "61 x 51")


def test_the_converted_splits_are_what_the_manifest_says(tmp_path, walk):
    out = tmp_path / "out"
    manifest = json.loads(_video(*walk, out).read_text())
    for split in ("train", "eval"):
        ds = SequenceFolderDataset(out, split=split)
        names = sorted(s.folder.name for s in ds.sequences)
        assert names == sorted(n for n, e in manifest["sequences"].items() if e["split"] == split)


def test_a_size_whose_crop_cuts_the_principal_point_away_is_refused_before_any_output(tmp_path, walk):
    out = tmp_path / "out"
    # cx = 5 lies in the 64 x 48 source, but a 48 x 48 centre crop starts at column 8
    _refused(
        lambda: main(
            [
                "video",
                str(walk[0]),
                str(walk[1]),
                "--intrinsics",
                "40",
                "41",
                "5",
                "23.5",
                "--out",
                str(out),
                "--size",
                "48",
                "48",
                "--no-progress",
            ]
        ),  # fmt: skip
        "intrinsics after --size 48 48",
        "principal point (cx, cy) = (-3, 23.5)",
    )
    assert not out.exists()
