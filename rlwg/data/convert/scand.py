"""SCAND (Socially Compliant Navigation Dataset) ROS1 bags -> :class:`~rlwg.data.convert.common.Recording`,
read with the pure-Python ``rosbags`` package (no ROS install; ``pip install rlwg[datasets]``).

Topics (SCAND's Jackal and Spot bags name them differently; the names are the ones the public SCAND
loaders, e.g. GNM / visualnav-transformer's ``data_config.yaml``, read; override any with options):

- Jackal: ``/camera/rgb/image_raw/compressed`` (``sensor_msgs/CompressedImage``),
  ``/jackal_velocity_controller/odom`` (``nav_msgs/Odometry``).
- Spot: ``/image_raw/compressed``, ``/odom``.
- ``camera_info`` beside the image topic (``.../camera_info``) for ``K`` where present (its ``K``: the
  images are the raw, unrectified ones), else ``--intrinsics FX FY CX CY``, which also overrides it.
- ``/tf_static`` (``tf2_msgs/TFMessage``) for the camera's mounting: the chain of static transforms
  from the odometry's ``child_frame_id`` (the robot base) to the image's ``header.frame_id``. A frame
  whose name does not contain ``optical`` has ROS body axes (REP 103: x forward, y left, z up) and is
  turned into OpenCV's camera axes. Without a chain the camera is taken at the base, looking forward
  (``"extrinsic": "assumed"`` in meta.json).

Poses: odometry gives ``T_odom_base``; the camera pose is ``T_odom_base @ T_base_cam``. Each image
(``header.stamp``) takes the odometry message nearest in time within ``tolerance``; images without
one are dropped and counted.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rlwg.data.convert.common import (
    ConversionError,
    Recording,
    decode_image,
    intrinsics,
    nearest,
    rotations_from_quaternions,
)

ROBOTS = {
    "jackal": {"image": "/camera/rgb/image_raw/compressed", "odom": "/jackal_velocity_controller/odom"},
    "spot": {"image": "/image_raw/compressed", "odom": "/odom"},
}
IMAGE, ODOM = "sensor_msgs/msg/CompressedImage", "nav_msgs/msg/Odometry"
INFO, TF = "sensor_msgs/msg/CameraInfo", "tf2_msgs/msg/TFMessage"
# REP 103 body axes (x forward, y left, z up) -> OpenCV optical axes: columns are the optical x, y, z
BODY_TO_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _stamp(header) -> float:
    return header.stamp.sec + header.stamp.nanosec * 1e-9


def _transform(translation, rotation, where: str) -> np.ndarray:
    """A ``geometry_msgs`` translation + quaternion (x, y, z, w) as a 4 x 4 float64 transform."""
    q = np.array([[rotation.w, rotation.x, rotation.y, rotation.z]])
    T = np.eye(4)
    T[:3, :3] = rotations_from_quaternions(q, where)[0]
    T[:3, 3] = [translation.x, translation.y, translation.z]
    if not np.isfinite(T).all():
        raise ConversionError(f"{where}: translation is NaN or inf")
    return T


def static_chain(edges: dict[tuple[str, str], np.ndarray], source: str, target: str) -> np.ndarray | None:
    """``T_source_target`` (the pose of ``target`` in ``source``) through ``/tf_static`` edges
    ``{(parent, child): T_parent_child}``, walked in either direction; ``None`` without a path."""
    graph: dict[str, list[tuple[str, np.ndarray]]] = {}
    for (parent, child), T in edges.items():
        graph.setdefault(parent, []).append((child, T))
        graph.setdefault(child, []).append((parent, np.linalg.inv(T)))
    best = {source: np.eye(4)}
    frontier = [source]
    while frontier:
        frame = frontier.pop()
        for nxt, T in graph.get(frame, []):
            if nxt not in best:
                best[nxt] = best[frame] @ T
                frontier.append(nxt)
    return best.get(target.lstrip("/"))


def _messages(reader, connections: list):
    """The messages of ``connections``; none for an empty list (rosbags reads every topic then)."""
    return reader.messages(connections=connections) if connections else iter(())


def _pick_topics(topics: dict[str, str], bag: Path, image_topic, odom_topic) -> tuple[str, str, str | None]:
    robot = None
    if image_topic is None or odom_topic is None:
        robot = next((r for r, t in ROBOTS.items() if t["image"] in topics and t["odom"] in topics), None)
        if robot is None:
            listing = ", ".join(f"{n} ({t})" for n, t in sorted(topics.items()))
            pairs = "; ".join(f"{r}: {t['image']} + {t['odom']}" for r, t in ROBOTS.items())
            raise ConversionError(
                f"{bag}: none of the Jackal or Spot topic pairs ({pairs}) is in the bag; "
                f"pass --image-topic and --odom-topic. The bag has: {listing}"
            )
    image_topic = image_topic or ROBOTS[robot]["image"]
    odom_topic = odom_topic or ROBOTS[robot]["odom"]
    for topic, kind in ((image_topic, IMAGE), (odom_topic, ODOM)):
        if topic not in topics:
            raise ConversionError(f"{bag}: topic {topic} is missing (the bag has {sorted(topics)})")
        if topics[topic] != kind:
            raise ConversionError(f"{bag}: topic {topic} is {topics[topic]}, expected {kind}")
    return image_topic, odom_topic, robot


def load(
    bag: str | Path,
    *,
    intrinsics_px: tuple[float, float, float, float] | None = None,
    image_topic: str | None = None,
    odom_topic: str | None = None,
    info_topic: str | None = None,
    tolerance: float = 0.05,
) -> Recording:
    """The images of one SCAND bag with camera poses (see the module docstring for the topics)."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    bag = Path(bag)
    if not bag.is_file():
        raise ConversionError(f"{bag}: bag file is missing")
    typestore = get_typestore(Stores.ROS1_NOETIC)
    try:
        reader = AnyReader([bag], default_typestore=typestore)
        reader.open()
    except Exception as err:  # rosbags raises several unrelated types for a damaged file
        raise ConversionError(f"{bag}: not a readable ROS1 bag ({type(err).__name__}: {err})") from err
    try:
        topics = {c.topic: c.msgtype for c in reader.connections}
        image_topic, odom_topic, robot = _pick_topics(topics, bag, image_topic, odom_topic)
        info_topic = info_topic or image_topic.rsplit("/", 2)[0] + "/camera_info"
        conns = {
            t: [c for c in reader.connections if c.topic == t]
            for t in (image_topic, odom_topic, info_topic, "/tf_static")
        }

        odom_ts, odom_T, base = [], [], None
        for conn, _, raw in _messages(reader, conns[odom_topic]):
            msg = reader.deserialize(raw, conn.msgtype)
            p = msg.pose.pose
            odom_T.append(
                _transform(p.position, p.orientation, f"{bag}: {odom_topic} message {len(odom_ts) + 1}")
            )
            odom_ts.append(_stamp(msg.header))
            base = base or msg.child_frame_id.lstrip("/")
        if not odom_ts:
            raise ConversionError(f"{bag}: topic {odom_topic} has no messages")

        edges = {}
        for conn, _, raw in _messages(reader, conns["/tf_static"]):
            for tf in reader.deserialize(raw, conn.msgtype).transforms:
                tr = tf.transform
                key = (tf.header.frame_id.lstrip("/"), tf.child_frame_id.lstrip("/"))
                edges[key] = _transform(
                    tr.translation, tr.rotation, f"{bag}: /tf_static {key[0]} -> {key[1]}"
                )

        K_info, info_size = None, None
        for conn, _, raw in _messages(reader, [c for c in conns[info_topic] if c.msgtype == INFO]):
            info = reader.deserialize(raw, conn.msgtype)
            K_info, info_size = np.asarray(info.K, dtype=np.float64).reshape(3, 3), (info.height, info.width)
            break

        image_ts, image_order, camera_frame = [], [], None
        for k, (conn, t_bag, raw) in enumerate(_messages(reader, conns[image_topic])):
            msg = reader.deserialize(raw, conn.msgtype)
            stamp = _stamp(msg.header)
            image_ts.append(stamp if stamp > 0 else t_bag * 1e-9)
            image_order.append(k)
            camera_frame = camera_frame or msg.header.frame_id.lstrip("/")
        if not image_ts:
            raise ConversionError(f"{bag}: topic {image_topic} has no messages")
    finally:
        reader.close()

    K_size = None  # (height, width) the intrinsics are in pixels of, where camera_info says
    if intrinsics_px is not None:
        K = intrinsics(*intrinsics_px, "--intrinsics")
        K_source = "command line"
    elif K_info is not None:
        K_source, K_size = info_topic, (info_size if 0 not in info_size else None)
        K = intrinsics(K_info[0, 0], K_info[1, 1], K_info[0, 2], K_info[1, 2], f"{bag}: {info_topic}", K_size)
    else:
        raise ConversionError(
            f"{bag}: no camera_info on {info_topic}; pass --intrinsics FX FY CX CY (pixels)"
        )

    T_base_cam = static_chain(edges, base or "", camera_frame or "") if base and camera_frame else None
    extrinsic = "tf_static"
    if T_base_cam is None:
        T_base_cam, extrinsic = np.eye(4), "assumed"
    if "optical" not in (camera_frame or ""):
        T_base_cam = T_base_cam.copy()
        T_base_cam[:3, :3] = T_base_cam[:3, :3] @ BODY_TO_OPTICAL

    odom_ts = np.asarray(odom_ts)
    order = np.argsort(odom_ts, kind="stable")
    odom_ts, odom_T = odom_ts[order], np.stack(odom_T)[order]
    image_ts, image_order = np.asarray(image_ts), np.asarray(image_order)
    sort = np.argsort(image_ts, kind="stable")
    image_ts, image_order = image_ts[sort], image_order[sort]
    unique = np.concatenate([[True], np.diff(image_ts) > 0])  # a repeated stamp keeps its first image
    pick, ok = nearest(odom_ts, image_ts, tolerance)
    keep = ok & unique
    if not keep.any():
        raise ConversionError(
            f"{bag}: no image of {image_topic} ({image_ts[0]:.3f}..{image_ts[-1]:.3f} s) has an odometry "
            f"message of {odom_topic} ({odom_ts[0]:.3f}..{odom_ts[-1]:.3f} s) within {tolerance} s"
        )
    T_cam = odom_T[pick[keep]] @ T_base_cam  # (N, 4, 4) camera -> odom
    frame_msgs = image_order[keep]
    slot = {int(m): i for i, m in enumerate(frame_msgs)}

    def read(indices):
        wanted = {int(frame_msgs[i]) for i in indices}
        with AnyReader([bag], default_typestore=typestore) as r:
            conn = [c for c in r.connections if c.topic == image_topic]
            for k, (c, _, raw) in enumerate(_messages(r, conn)):
                if k not in wanted:
                    continue
                data = np.asarray(r.deserialize(raw, c.msgtype).data, np.uint8).tobytes()
                img = decode_image(data, f"{bag}: {image_topic} message {k + 1}")
                if K_size is not None and img.shape[:2] != tuple(K_size):
                    raise ConversionError(
                        f"{bag}: {image_topic} message {k + 1} is {img.shape[1]} x {img.shape[0]} pixels, "
                        f"{info_topic} is for {K_size[1]} x {K_size[0]}; pass --intrinsics for these images"
                    )
                yield slot[k], img

    return Recording(
        name=f"scand_{bag.stem}",
        timestamps=image_ts[keep],
        R=T_cam[:, :3, :3],
        t=T_cam[:, :3, 3],
        K=K,
        frames=read,
        meta={
            "source": "scand",
            "metric_scale": True,
            "robot": robot,
            "bag": bag.name,
            "image_topic": image_topic,
            "odom_topic": odom_topic,
            "intrinsics": K_source,
            "extrinsic": extrinsic,
        },
        dropped=int((~keep).sum()),
        frame_ids=frame_msgs,
        options={
            "intrinsics": None if intrinsics_px is None else [float(x) for x in intrinsics_px],
            "image_topic": image_topic,
            "odom_topic": odom_topic,
            "info_topic": info_topic,
            "tolerance": tolerance,
        },
        inputs={"bag": bag},
        size=K_size,
        frame_label=lambda i: f"{bag}: {image_topic} message {int(frame_msgs[i]) + 1}",
    )
