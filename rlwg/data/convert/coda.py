"""UT Campus Object Dataset (CODa) -> :class:`~rlwg.data.convert.common.Recording`.

The layout follows the dataset's own data report (``ut-amrl/coda-devkit``, ``docs/DATA_REPORT.md``)::

    ROOT/2d_rect/{cam}/{seq}/2d_rect_{cam}_{seq}_{frame}.jpg   rectified images; frame = line number
    ROOT/timestamps/{seq}.txt                                  one timestamp (s) per synchronised frame
    ROOT/poses/dense/{seq}.txt    (dense_global/ in later releases)
                                  "ts x y z qw qx qy qz": the os1 LiDAR -> trajectory origin, one per frame
    ROOT/calibrations/{seq}/calib_os1_to_{cam}.yaml            extrinsic_matrix {rows: 4, cols: 4, data}:
                                                               X_cam = T X_os1
    ROOT/calibrations/{seq}/calib_{cam}_intrinsics.yaml        ROS camera_info YAML: rectification_matrix,
                                                               projection_matrix (of the rectified images)

The camera of a rectified image is the raw camera turned by the rectification matrix (ROS's
``camera_info`` convention: ``X_rect = R_rect X_cam``), so its camera -> world pose is
``T_world_os1 @ inv(T_cam_os1) @ [R_rect^T | 0]``; the intrinsics are the projection matrix's
``fx, fy, cx, cy``. Frames and poses are paired by nearest timestamp (the dense pose file may start a
few frames after the images); frames without a pose within ``tolerance`` are dropped and counted.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from rlwg.data.convert.common import (
    ConversionError,
    Recording,
    check_increasing,
    check_positions,
    check_rigid,
    compose_rigid,
    intrinsics,
    nearest,
    read_image,
    read_table,
    rotations_from_quaternions,
)

POSE_FOLDERS = ("dense_global", "dense")


def read_yaml(path: Path) -> dict:
    if not path.is_file():
        raise ConversionError(f"{path}: calibration file is missing")
    text = path.read_text()
    # OpenCV's FileStorage writes a "%YAML:1.0" directive that PyYAML does not parse
    text = "\n".join(line for line in text.splitlines() if not line.startswith("%YAML"))
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise ConversionError(f"{path}: not valid YAML ({err})") from err
    if not isinstance(data, dict):
        raise ConversionError(f"{path}: expected a YAML mapping, got {type(data).__name__}")
    return data


def _matrix(data: dict, key: str, shape: tuple[int, int], path: Path) -> np.ndarray:
    block = data.get(key)
    if not isinstance(block, dict) or "data" not in block:
        raise ConversionError(f"{path}: missing '{key}' with 'data' (rows x cols numbers)")
    values = np.asarray(block["data"], dtype=np.float64)
    if values.size != shape[0] * shape[1]:
        raise ConversionError(f"{path}: '{key}' has {values.size} numbers, expected {shape[0]} x {shape[1]}")
    return values.reshape(shape)


def load(
    root: str | Path,
    sequence: int | str,
    *,
    camera: str = "cam0",
    poses: str = "auto",
    tolerance: float = 0.05,
) -> Recording:
    """The frames of ``camera`` in ``sequence`` of the CODa download at ``root``, with camera poses.

    ``poses``: ``"dense"``, ``"dense_global"`` or ``"auto"`` (``dense_global`` where present).
    """
    root, seq = Path(root), str(sequence)
    if not root.is_dir():
        raise ConversionError(
            f"{root}: not a folder (the CODa root, holding 2d_rect/, poses/, calibrations/)"
        )
    folders = POSE_FOLDERS if poses == "auto" else (poses,)
    pose_path = next(
        (root / "poses" / f / f"{seq}.txt" for f in folders if (root / "poses" / f / f"{seq}.txt").is_file()),
        None,
    )
    if pose_path is None:
        tried = ", ".join(str(root / "poses" / f / f"{seq}.txt") for f in folders)
        raise ConversionError(f"no pose file for sequence {seq}: tried {tried}")
    table, lines = read_table(pose_path, 8, "pose (ts x y z qw qx qy qz)")
    pose_ts = table[:, 0]
    check_increasing(pose_ts, pose_path, lines)
    R_lidar = rotations_from_quaternions(table[:, 4:8], str(pose_path))  # (P, 3, 3) os1 -> world
    t_lidar = check_positions(table[:, 1:4], str(pose_path))  # (P, 3)

    calib = root / "calibrations" / seq
    ext_path = calib / f"calib_os1_to_{camera}.yaml"
    T_cam_os1 = check_rigid(_matrix(read_yaml(ext_path), "extrinsic_matrix", (4, 4), ext_path), str(ext_path))
    int_path = calib / f"calib_{camera}_intrinsics.yaml"
    info = read_yaml(int_path)
    P = _matrix(info, "projection_matrix", (3, 4), int_path)
    R_rect = (
        _matrix(info, "rectification_matrix", (3, 3), int_path)
        if "rectification_matrix" in info
        else np.eye(3)
    )
    rect = np.eye(4)
    rect[:3, :3] = R_rect.T  # rectified camera -> raw camera
    check_rigid(rect, f"{int_path} (rectification_matrix)")
    size = None  # (h, w) of the rectified images, where the calibration says
    if isinstance(info.get("image_height"), int) and isinstance(info.get("image_width"), int):
        size = (info["image_height"], info["image_width"])
    K = intrinsics(P[0, 0], P[1, 1], P[0, 2], P[1, 2], str(int_path), size)

    ts_path = root / "timestamps" / f"{seq}.txt"
    frame_table, lines = read_table(ts_path, 1, "frame timestamp")
    frame_ts = frame_table[:, 0]
    check_increasing(frame_ts, ts_path, lines)
    pick, ok = nearest(pose_ts, frame_ts, tolerance)
    if not ok.any():
        raise ConversionError(
            f"{ts_path}: no frame timestamp lies within {tolerance} s of a pose of {pose_path} "
            f"(frames {frame_ts[0]:.3f}..{frame_ts[-1]:.3f} s, poses {pose_ts[0]:.3f}..{pose_ts[-1]:.3f} s)"
        )
    frames = np.flatnonzero(ok)  # frame numbers that keep a pose
    R, t = compose_rigid(R_lidar[pick[frames]], t_lidar[pick[frames]], np.linalg.inv(T_cam_os1) @ rect)
    image_dir = root / "2d_rect" / camera / seq
    if not image_dir.is_dir():
        raise ConversionError(f"{image_dir}: image folder is missing")

    def image_path(i: int) -> Path:
        return image_dir / f"2d_rect_{camera}_{seq}_{frames[i]}.jpg"

    def read(indices):
        for i in indices:
            yield i, read_image(image_path(i))

    return Recording(
        name=f"coda_{seq}_{camera}",
        timestamps=frame_ts[frames],
        R=R,
        t=t,
        K=K,
        frames=read,
        meta={"source": "coda", "metric_scale": True, "poses": pose_path.relative_to(root).as_posix()},
        dropped=int((~ok).sum()),
        frame_ids=frames,
        options={"sequence": seq, "camera": camera, "poses": poses, "tolerance": tolerance},
        inputs={
            "poses": pose_path,
            "timestamps": ts_path,
            "extrinsics": ext_path,
            "intrinsics": int_path,
            "images": image_dir,
        },  # fmt: skip
        size=size,
        frame_label=lambda i: str(image_path(i)),
    )
