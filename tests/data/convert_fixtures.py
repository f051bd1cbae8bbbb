"""Small recordings in the real layouts of CODa, SCAND (ROS1 bags) and video + TUM, with known poses.

Every fixture's camera poses are generated here first (camera -> world, OpenCV axes) and the files are
written from them through each dataset's own conventions, so a converter that recovers them has
undone those conventions exactly. Frame ``k`` of a fixture is a flat colour (:func:`frame_colour`), so
the frames of a converted window tell which source frames they came from.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def rot(axis: str, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return {
        "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


def rigid(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(w, x, y, z) of a rotation matrix (Shepperd's method, largest pivot), w >= 0."""
    m = R
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    return q if q[0] >= 0 else -q


def camera_trajectory(n: int, seed: int = 0) -> np.ndarray:
    """``(n, 4, 4)`` camera -> world poses (OpenCV axes) of a camera walking forward and turning,
    with a little pitch and roll, in a world frame rotated arbitrarily."""
    rng = np.random.default_rng(seed)
    A, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    A *= np.sign(np.linalg.det(A))
    out, pos, yaw = [], np.array([2.0, -1.0, 5.0]), 0.3
    for k in range(n):
        yaw += 0.04 + 0.02 * np.sin(0.3 * k)
        R_cam = rot("y", yaw) @ rot("x", 0.05 * np.sin(0.2 * k)) @ rot("z", 0.03 * np.cos(0.25 * k))
        pos = pos + R_cam @ np.array([0.02, 0.01 * np.sin(k), 0.12])
        out.append(rigid(A @ R_cam, A @ pos))
    return np.stack(out)


def relative(T: np.ndarray, s: int, k: np.ndarray) -> np.ndarray:
    """``T_s^-1 T_k`` for the frames ``k``, float64."""
    return np.linalg.inv(T[s]) @ T[k]


def frame_colour(k: int) -> tuple[int, int, int]:
    """RGB of fixture frame ``k``: the red channel jumps by 37 levels (mod 211) from frame to frame, so
    no two of 211 consecutive frames share it and a shifted window does not fit an affine colour change."""
    return 20 + (k * 37) % 211, 120, 200 - (k * 3) % 150


def flat_frame(k: int, h: int, w: int) -> np.ndarray:
    """RGB uint8 ``(h, w, 3)`` in frame ``k``'s colour."""
    return np.broadcast_to(np.array(frame_colour(k), np.uint8), (h, w, 3)).copy()


def red_of(frames: np.ndarray) -> np.ndarray:
    """Mean red channel of ``(N, 3, H, W)`` float frames in [0, 1] or ``(N, H, W, 3)`` uint8, 0..255."""
    if frames.dtype == np.uint8:
        return frames[..., 0].reshape(len(frames), -1).mean(1)
    return np.asarray(frames)[:, 0].reshape(len(frames), -1).mean(1) * 255


# ------------------------------------------------------------------------------------------------ CODa

CODA_SIZE = (51, 61)  # rectified image height, width
CODA_P = (36.5, 36.5, 30.3, 26.6)  # fx, fy, cx, cy of the rectified projection matrix


def coda_calibration():
    """``T_cam_os1`` (os1 -> cam0, the data report's kind: LiDAR x forward -> camera z forward) and the
    rectification rotation."""
    lidar_to_optical = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    T_cam_os1 = rigid(rot("x", -0.156) @ lidar_to_optical @ rot("z", 0.005), [0.03, -0.05, 0.0])
    R_rect = rot("z", 0.012) @ rot("y", -0.015) @ rot("x", 0.01)
    return T_cam_os1, R_rect


def _yaml_matrix(name: str, M: np.ndarray) -> str:
    data = ", ".join(f"{v:.12g}" for v in M.reshape(-1))
    return f"{name}:\n  rows: {M.shape[0]}\n  cols: {M.shape[1]}\n  data: [{data}]\n"


def write_coda(root: Path, seq: str = "3", n: int = 60, late: int = 2, seed: int = 0) -> np.ndarray:
    """A CODa download of one sequence with ``n`` frames at 10 Hz; the dense pose file starts ``late``
    frames after the images. Returns the true rectified-camera -> world poses ``(n, 4, 4)``."""
    T_cam = camera_trajectory(n, seed)  # rectified cam0 -> world
    T_cam_os1, R_rect = coda_calibration()
    to_raw = rigid(R_rect.T, [0, 0, 0])  # rectified camera -> raw camera
    T_os1 = T_cam @ np.linalg.inv(to_raw) @ T_cam_os1  # os1 -> world
    ts = 1673884185.589118 + 0.1 * np.arange(n)
    (root / "timestamps").mkdir(parents=True)
    (root / "timestamps" / f"{seq}.txt").write_text("".join(f"{t:.6f}\n" for t in ts))
    (root / "poses" / "dense").mkdir(parents=True)
    lines = []
    for k in range(late, n):
        q = matrix_to_quaternion(T_os1[k, :3, :3])
        x, y, z = T_os1[k, :3, 3]
        lines.append(
            f"{ts[k] + 0.003:.6f} {x:.10f} {y:.10f} {z:.10f} "
            f"{q[0]:.10f} {q[1]:.10f} {q[2]:.10f} {q[3]:.10f}\n"
        )
    (root / "poses" / "dense" / f"{seq}.txt").write_text("".join(lines))
    calib = root / "calibrations" / seq
    calib.mkdir(parents=True)
    (calib / "calib_os1_to_cam0.yaml").write_text(
        "extrinsic_matrix:\n  rows: 4\n  cols: 4\n  data: ["
        + ", ".join(f"{v:.15g}" for v in T_cam_os1.reshape(-1))
        + "]\n"
    )
    fx, fy, cx, cy = CODA_P
    h, w = CODA_SIZE
    K_raw = np.array([[fx * 0.99, 0, cx + 1], [0, fy * 0.99, cy - 1], [0, 0, 1]])
    P = np.array([[fx, 0, cx, 0], [0, fy, cy, 0], [0, 0, 1, 0]])
    (calib / "calib_cam0_intrinsics.yaml").write_text(
        f"image_width: {w}\nimage_height: {h}\ncamera_name: narrow_stereo/left\n"
        + _yaml_matrix("camera_matrix", K_raw)
        + "distortion_model: plumb_bob\n"
        + _yaml_matrix("distortion_coefficients", np.array([[-0.05, 0.12, 0.001, -0.003, -0.06]]))
        + _yaml_matrix("rectification_matrix", R_rect)
        + _yaml_matrix("projection_matrix", P)
    )
    images = root / "2d_rect" / "cam0" / seq
    images.mkdir(parents=True)
    for k in range(n):
        cv2.imwrite(str(images / f"2d_rect_cam0_{seq}_{k}.jpg"), flat_frame(k, h, w)[..., ::-1])
    return T_cam


# ----------------------------------------------------------------------------------------------- SCAND

SCAND_K = (30.0, 31.0, 31.5, 23.5)
# base_link -> camera_link -> camera_rgb_optical_frame, as a Jackal's URDF publishes them
T_BASE_LINK = rigid(rot("y", 0.1), [0.12, 0.0, 0.42])
T_LINK_OPTICAL = rigid(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]), [0.0, -0.02, 0.0])


def base_trajectory(times: np.ndarray) -> np.ndarray:
    """``(N, 4, 4)`` base -> odom poses of a robot driving forward at 1 m/s while turning left."""
    out = []
    for t in times:
        yaw = 0.3 * t
        out.append(rigid(rot("z", yaw), [np.sin(yaw) / 0.3, (1 - np.cos(yaw)) / 0.3, 0.0]))
    return np.stack(out)


def write_scand_bag(
    path: Path,
    robot: str = "jackal",
    *,
    n_images: int = 45,
    camera_info: bool = True,
    tf_static: bool = True,
    odom_gap: tuple[float, float] | None = None,
    odom_offset: float = 0.0,
    broken_image: int | None = None,
    drop_topic: str | None = None,
    info_size: tuple[int, int] = (48, 64),
) -> dict:
    """A SCAND-like ROS1 bag: images at 15 Hz, odometry at 45 Hz (an image every third message, same
    stamps), ``/tf_static`` and ``camera_info`` where asked. Returns the truth: image times, the
    base poses at them and ``T_base_cam`` (None without ``tf_static``)."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    # the Noetic store has no tf2_msgs; the bag embeds the definition, as a recorded bag does
    store.register(
        get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage")
    )
    T = store.types
    image_topic = "/camera/rgb/image_raw/compressed" if robot == "jackal" else "/image_raw/compressed"
    odom_topic = "/jackal_velocity_controller/odom" if robot == "jackal" else "/odom"
    info_topic = "/camera/rgb/camera_info" if robot == "jackal" else "/camera_info"
    camera_frame = "camera_rgb_optical_frame" if robot == "jackal" else "camera"
    t0 = 1600000000.0
    img_times = t0 + np.arange(n_images) / 15.0
    odom_times = t0 + np.arange(3 * n_images) / 45.0 + odom_offset
    if odom_gap is not None:
        odom_times = odom_times[(odom_times < t0 + odom_gap[0]) | (odom_times > t0 + odom_gap[1])]

    def header(t, frame, seq=0):
        sec = int(np.floor(t))
        return T["std_msgs/msg/Header"](
            seq=seq,
            stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((t - sec) * 1e9))),
            frame_id=frame,
        )

    def vec(x, y, z):
        return T["geometry_msgs/msg/Vector3"](x=x, y=y, z=z)

    def quat(R):
        w, x, y, z = matrix_to_quaternion(R)
        return T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w)

    messages = []
    if drop_topic != odom_topic:
        base = base_trajectory(odom_times - t0)
        for k, (t, Tb) in enumerate(zip(odom_times, base)):
            pose = T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=Tb[0, 3], y=Tb[1, 3], z=Tb[2, 3]),
                orientation=quat(Tb[:3, :3]),
            )
            msg = T["nav_msgs/msg/Odometry"](
                header=header(t, "odom", k),
                child_frame_id="base_link",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](linear=vec(1, 0, 0), angular=vec(0, 0, 0.3)),
                    covariance=np.zeros(36),
                ),
            )
            messages.append((odom_topic, "nav_msgs/msg/Odometry", t, msg))
    if drop_topic != image_topic:
        for k, t in enumerate(img_times):
            ok, jpg = cv2.imencode(".jpg", flat_frame(k, 48, 64)[..., ::-1])
            data = (
                np.frombuffer(jpg.tobytes(), np.uint8)
                if k != broken_image
                else np.frombuffer(b"not a jpeg", np.uint8)
            )
            msg = T["sensor_msgs/msg/CompressedImage"](
                header=header(t, camera_frame, k), format="jpeg", data=data
            )
            messages.append((image_topic, "sensor_msgs/msg/CompressedImage", t, msg))
    if camera_info:
        fx, fy, cx, cy = SCAND_K
        msg = T["sensor_msgs/msg/CameraInfo"](
            header=header(t0, camera_frame), height=info_size[0], width=info_size[1],
            distortion_model="plumb_bob",
            D=np.zeros(5), K=np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1.0]), R=np.eye(3).reshape(-1),
            P=np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1.0, 0]), binning_x=0, binning_y=0,
            roi=T["sensor_msgs/msg/RegionOfInterest"](
                x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
            ),
        )  # fmt: skip
        messages.append((info_topic, "sensor_msgs/msg/CameraInfo", t0, msg))
    if tf_static:
        tfs = []
        for parent, child, Tm in (
            ("base_link", "camera_link", T_BASE_LINK),
            ("camera_link", camera_frame, T_LINK_OPTICAL),
        ):
            tr = T["geometry_msgs/msg/Transform"](translation=vec(*Tm[:3, 3]), rotation=quat(Tm[:3, :3]))
            tfs.append(
                T["geometry_msgs/msg/TransformStamped"](
                    header=header(t0, parent), child_frame_id=child, transform=tr
                )
            )
        messages.append(
            ("/tf_static", "tf2_msgs/msg/TFMessage", t0, T["tf2_msgs/msg/TFMessage"](transforms=tfs))
        )
    with Writer(path) as writer:
        conns = {}
        for topic, kind, t, msg in sorted(messages, key=lambda m: m[2]):
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, kind, typestore=store)
            writer.write(conns[topic], int(t * 1e9), store.serialize_ros1(msg, kind))
    T_base_cam = T_BASE_LINK @ T_LINK_OPTICAL if tf_static else None
    return {"times": img_times, "base": base_trajectory(img_times - t0), "T_base_cam": T_base_cam}


# ----------------------------------------------------------------------------------------------- video

VIDEO_SIZE = (48, 64)


def write_video(
    folder: Path, n: int = 40, fps: float = 10.0, skip: tuple[int, ...] = ()
) -> tuple[Path, Path, np.ndarray]:
    """An MP4 of ``n`` flat-colour frames and a TUM trajectory of its camera (a line per frame at
    ``k / fps`` s, frames ``skip`` left out). Returns both paths and the true poses ``(n, 4, 4)``."""
    folder.mkdir(parents=True, exist_ok=True)
    h, w = VIDEO_SIZE
    video = folder / "walk.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for k in range(n):
        writer.write(np.ascontiguousarray(flat_frame(k, h, w)[..., ::-1]))
    writer.release()
    T_cam = camera_trajectory(n, seed=3)
    lines = ["# timestamp tx ty tz qx qy qz qw\n"]
    for k in range(n):
        if k in skip:
            continue
        q = matrix_to_quaternion(T_cam[k, :3, :3])
        x, y, z = T_cam[k, :3, 3]
        lines.append(
            f"{k / fps:.6f} {x:.10f} {y:.10f} {z:.10f} {q[1]:.10f} {q[2]:.10f} {q[3]:.10f} {q[0]:.10f}\n"
        )
    traj = folder / "walk_tum.txt"
    traj.write_text("".join(lines))
    return video, traj, T_cam


def frame_offset(frames: np.ndarray, source) -> int:
    """The shift ``d`` in -3..3 for which the red levels of ``frames`` best fit those of source frames
    ``k + d`` up to gain and offset (a lossy video's colour conversion); 0 when the window holds
    exactly the frames ``source``."""
    red = red_of(frames)
    errs = {}
    for d in range(-3, 4):
        ref = np.array([frame_colour(k + d)[0] for k in source], float)
        A = np.stack([ref, np.ones_like(ref)], 1)
        errs[d] = np.linalg.lstsq(A, red, rcond=None)[1].sum()
    return min(errs, key=errs.get)
