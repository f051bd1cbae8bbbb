"""``python -m rlwg.convert scand`` on ROS1 bags written with rosbags' own writer, known poses."""

import json
import re

import numpy as np
import pytest
from convert_fixtures import SCAND_K, frame_colour, red_of, write_scand_bag

from rlwg.convert import main
from rlwg.data.convert.scand import BODY_TO_OPTICAL
from rlwg.data.sequences import SequenceFolderDataset

pytest.importorskip("rosbags")


def _convert(bag, out, *extra):
    return main(["scand", str(bag), "--out", str(out), "--size", "24", "32", "--eval-fraction", "0",
                 "--no-progress", *extra])  # fmt: skip


def _poses(folder):
    with np.load(folder / "poses.npz") as p:
        T = np.tile(np.eye(4), (len(p["R"]), 1, 1))
        T[:, :3, :3], T[:, :3, 3] = p["R"], p["t"]
        return T, p["K"], p["timestamps"]


def test_jackal_bag_poses_tf_static_and_camera_info(tmp_path):
    bag = tmp_path / "A_Jackal_Speedway_Sun_Jun_13_111.bag"
    truth = write_scand_bag(bag, "jackal", odom_gap=(1.25, 1.45))
    # every third odometry message has an image's stamp; a tight tolerance pairs exactly those
    manifest = json.loads(_convert(bag, tmp_path / "out", "--tolerance", "0.01").read_text())
    rec = manifest["recordings"]["scand_" + bag.stem]
    # the images at 1.2667, 1.3333 and 1.4 s have no odometry within 0.01 s
    assert rec["dropped_frames"] == 3
    T_cam = truth["base"] @ truth["T_base_cam"]  # (N, 4, 4) camera -> odom
    seen = 0
    for name, entry in manifest["sequences"].items():
        folder = tmp_path / "out" / name
        frames = np.asarray(entry["source_frames"])  # message numbers = image indices
        T, K, ts = _poses(folder)
        np.testing.assert_allclose(T, np.linalg.inv(T_cam[frames[0]]) @ T_cam[frames], atol=1e-7)
        np.testing.assert_allclose(ts, truth["times"][frames] - truth["times"][frames[0]], atol=1e-6)
        fx, fy, cx, cy = SCAND_K  # 48 x 64 -> 24 x 32: a factor 1/2, no crop
        np.testing.assert_allclose(
            K, [[fx / 2, 0, (cx + 0.5) / 2 - 0.5], [0, fy / 2, (cy + 0.5) / 2 - 0.5], [0, 0, 1]]
        )
        meta = json.loads((folder / "meta.json").read_text())
        assert meta["robot"] == "jackal" and meta["extrinsic"] == "tf_static"
        assert meta["intrinsics"] == "/camera/rgb/camera_info"
        seen += 1
    # 42 images in two runs (0..18 and 22..44): one window in the first, one in the second
    assert seen == 2
    ds = SequenceFolderDataset(tmp_path / "out")
    frames = manifest["sequences"][sorted(manifest["sequences"])[1]]["source_frames"]
    np.testing.assert_allclose(red_of(ds[1]["frames"].numpy()), [frame_colour(k)[0] for k in frames], atol=3)


def test_spot_bag_without_camera_info_needs_intrinsics(tmp_path):
    bag = tmp_path / "spot.bag"
    truth = write_scand_bag(bag, "spot", camera_info=False, tf_static=False)
    with pytest.raises(SystemExit, match=r"spot.bag: no camera_info on /camera_info; pass --intrinsics"):
        _convert(bag, tmp_path / "out")
    manifest = json.loads(
        _convert(bag, tmp_path / "out", "--intrinsics", "30", "30", "31.5", "23.5").read_text()
    )
    name = sorted(manifest["sequences"])[0]
    T, K, _ = _poses(tmp_path / "out" / name)
    # no tf_static: the camera sits at the base looking forward (body axes turned into OpenCV's)
    T_base_cam = np.eye(4)
    T_base_cam[:3, :3] = BODY_TO_OPTICAL
    T_cam = truth["base"] @ T_base_cam
    frames = manifest["sequences"][name]["source_frames"]
    np.testing.assert_allclose(T, np.linalg.inv(T_cam[frames[0]]) @ T_cam[frames], atol=1e-7)
    assert T[1, 2, 3] > 0.05 and abs(T[1, 0, 3]) < T[1, 2, 3]  # driving forward = +z of the camera
    meta = json.loads((tmp_path / "out" / name / "meta.json").read_text())
    assert meta["robot"] == "spot" and meta["extrinsic"] == "assumed" and meta["intrinsics"] == "command line"


@pytest.mark.parametrize(
    "kw, pattern",
    [
        (dict(drop_topic="/jackal_velocity_controller/odom"), r"none of the Jackal or Spot topic pairs"),
        (dict(odom_offset=30.0), r"no image of /camera/rgb/image_raw/compressed .* within 0.05 s"),
        (
            dict(info_size=(480, 640)),
            r"message 1 is 64 x 48 pixels, /camera/rgb/camera_info is for 640 x 480",
        ),
        (
            dict(broken_image=5),
            r"/camera/rgb/image_raw/compressed message 6: the image cannot be decoded",
        ),
    ],
)
def test_malformed_bags_name_the_file_and_the_problem(tmp_path, kw, pattern):
    bag = tmp_path / "broken.bag"
    write_scand_bag(bag, "jackal", **kw)
    with pytest.raises(SystemExit) as err:
        _convert(bag, tmp_path / "out")
    message = str(err.value.code)
    assert "broken.bag" in message and re.search(pattern, message), message


def test_missing_named_topic_and_unreadable_bag(tmp_path):
    bag = tmp_path / "a.bag"
    write_scand_bag(bag, "jackal")
    with pytest.raises(SystemExit, match=r"a.bag: topic /spot/odometry is missing"):
        _convert(bag, tmp_path / "out", "--odom-topic", "/spot/odometry")
    bad = tmp_path / "bad.bag"
    bad.write_bytes(b"#ROSBAG V2.0\n garbage")
    with pytest.raises(SystemExit, match=r"bad.bag: not a readable ROS1 bag"):
        _convert(bad, tmp_path / "out")
