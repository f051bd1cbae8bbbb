"""Any video with a camera trajectory (CityWalk's, a phone's) -> :class:`~rlwg.data.convert.common.Recording`.

The trajectory is a TUM file (``ts tx ty tz qx qy qz qw`` per line, ``#`` comments; the TUM RGB-D
benchmark's format, as DPVO, DROID-SLAM and ORB-SLAM write it): the camera -> world pose, camera axes
OpenCV's (x right, y down, z forward, as those tools use). Frame ``i`` of the video is at
``time_offset + i / fps`` seconds (``fps`` the container's unless given), or, with
``trajectory_time="frames"``, the TUM timestamps are frame numbers. Each frame takes the pose nearest
in time within ``tolerance``; frames without one are dropped and counted. A monocular trajectory has
no metric scale, so the sequences say ``"metric_scale": false``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from rlwg.data.convert.common import (
    ConversionError,
    Recording,
    check_increasing,
    check_positions,
    intrinsics,
    nearest,
    read_table,
    rotations_from_quaternions,
)


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``timestamps (N,)``, camera -> world ``R (N, 3, 3)``, ``t (N, 3)`` of a TUM trajectory file."""
    table, lines = read_table(path, 8, "TUM pose (ts tx ty tz qx qy qz qw)")
    check_increasing(table[:, 0], path, lines)
    q_wxyz = table[:, [7, 4, 5, 6]]
    return (
        table[:, 0],
        rotations_from_quaternions(q_wxyz, str(path)),
        check_positions(table[:, 1:4], str(path)),
    )


def load(
    video: str | Path,
    trajectory: str | Path,
    intrinsics_px: tuple[float, float, float, float],
    *,
    fps: float | None = None,
    time_offset: float = 0.0,
    trajectory_time: str = "seconds",
    tolerance: float | None = None,
) -> Recording:
    """The frames of ``video`` with the poses of the TUM file ``trajectory``; ``intrinsics_px`` =
    ``(fx, fy, cx, cy)`` in pixels of the video. ``tolerance`` defaults to half a frame period."""
    video, trajectory = Path(video), Path(trajectory)
    intrinsics(*intrinsics_px, "--intrinsics")  # the focal lengths, before any file is read
    if trajectory_time not in ("seconds", "frames"):
        raise ValueError(f"trajectory_time must be 'seconds' or 'frames', got {trajectory_time!r}")
    if not video.is_file():
        raise ConversionError(f"{video}: video file is missing")
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise ConversionError(f"{video}: OpenCV cannot open this video (unknown container or codec)")
    video_fps = fps or cap.get(cv2.CAP_PROP_FPS)
    count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    size = (int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)), int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)))
    cap.release()
    if not video_fps or not np.isfinite(video_fps) or video_fps <= 0:
        raise ConversionError(f"{video}: the container gives no frame rate; pass --video-fps")
    if count <= 0:
        raise ConversionError(f"{video}: the container gives no frame count (empty or unreadable video)")
    traj_ts, R_all, t_all = read_tum(trajectory)
    index = np.arange(count, dtype=np.float64)
    frame_ts = time_offset + index / video_fps
    query = index if trajectory_time == "frames" else frame_ts
    tol = tolerance if tolerance is not None else (0.5 if trajectory_time == "frames" else 0.5 / video_fps)
    pick, ok = nearest(traj_ts, query, tol)
    if not ok.any():
        raise ConversionError(
            f"{trajectory}: no pose lies within {tol} of a frame of {video} (frames at {query[0]:.3f}.."
            f"{query[-1]:.3f}, poses at {traj_ts[0]:.3f}..{traj_ts[-1]:.3f} {trajectory_time}); "
            "check --time-offset / --trajectory-time"
        )
    frames = np.flatnonzero(ok)
    K = intrinsics(*intrinsics_px, "--intrinsics", size if min(size) > 0 else None)

    def read(indices):
        wanted = [int(frames[i]) for i in indices]
        cap = cv2.VideoCapture(str(video))
        try:
            position, k = 0, 0
            while k < len(wanted):
                if not cap.grab():
                    raise ConversionError(
                        f"{video}: the video ends at frame {position}, frame {wanted[k]} is needed"
                    )
                if position == wanted[k]:
                    ok_, img = cap.retrieve()
                    if not ok_ or img is None:
                        raise ConversionError(f"{video}: frame {position} cannot be decoded")
                    yield indices[k], img[..., ::-1]
                    k += 1
                position += 1
        finally:
            cap.release()

    return Recording(
        name=f"video_{video.stem}",
        timestamps=frame_ts[frames],
        R=R_all[pick[frames]],
        t=t_all[pick[frames]],
        K=K,
        frames=read,
        meta={"source": "video", "metric_scale": False, "video": video.name, "trajectory": trajectory.name},
        dropped=int((~ok).sum()),
        frame_ids=frames,
        options={
            "intrinsics": [float(x) for x in intrinsics_px],
            "video_fps": fps,
            "time_offset": time_offset,
            "trajectory_time": trajectory_time,
            "tolerance": tolerance,
        },
        inputs={"video": video, "trajectory": trajectory},
        size=size if min(size) > 0 else None,
        frame_label=lambda i: f"{video}: frame {int(frames[i])}",
    )
