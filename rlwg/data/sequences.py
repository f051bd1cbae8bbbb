"""The on-disk sequence format for real datasets (CODa, SCAND, CityWalk, any video with a trajectory)
and a ``Dataset`` of 13-frame windows that yields the same dict as the synthetic world.

Layout, one folder per sequence::

    <sequence>/
      meta.json     {"format": "rlwg-sequence", "version": 1, "num_frames": N, "height": H, "width": W,
                     "frames": "png" | "mp4" | "npz", "pose_frame": "first" | "world",
                     "fps": float > 0 (optional), "split": lower-case str (optional),
                     "metric_scale": bool (optional), "sha256": {file: SHA-256} (written by
                     write_sequence), "source": str (optional), ...free-form keys}
      frames/       000000.png ... (N images, RGB)            if "frames" == "png"
      frames.mp4    N frames                                   if "frames" == "mp4" (lossy)
      frames.npz    key "frames": (N, H, W, 3) uint8           if "frames" == "npz"
      poses.npz     R (N, 3, 3), t (N, 3): camera -> frame 0 ("first") or camera -> world ("world",
                    re-expressed relative to each window's first frame on load);
                    K (3, 3) or (N, 3, 3) in pixels of the stored frames; timestamps (N,) seconds
      depth.npz     optional, key "depth": (N, H, W) float32 z-depth in metres (<= 0 / NaN / inf invalid)

Poses follow docs/conventions.md (OpenCV camera axes, ``X_ref = R X_cam + t``). Sequences without depth
yield NaN depth maps (invalid everywhere).

``write_sequence`` checks everything it is given before it writes a byte, and writes the folder
atomically (a temp folder beside it, renamed into place), so a failed or killed write leaves the
previous folder or none; meta.json records the SHA-256 of every other file it wrote, which
:func:`sequence_damage` checks. Reading checks the same rules and names the file and the field at fault.
"""

import json
import math
import zipfile
import zlib
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.data import Dataset

from rlwg.files import atomic_folder, sha256_file
from rlwg.geometry import compose, invert, poses_to_actions

FORMAT, VERSION = "rlwg-sequence", 1
FRAME_FORMATS = ("png", "mp4", "npz")
POSE_FRAMES = ("first", "world")


class SequenceFormatError(ValueError):
    """A sequence folder that does not follow the documented layout."""


def write_sequence(
    folder: str | Path,
    frames: Tensor | np.ndarray,
    R: Tensor | np.ndarray,
    t: Tensor | np.ndarray,
    K: Tensor | np.ndarray,
    *,
    timestamps: Tensor | np.ndarray | None = None,
    depth: Tensor | np.ndarray | None = None,
    fps: float | None = None,
    frames_format: str = "png",
    pose_frame: str = "first",
    meta: dict | None = None,
) -> Path:
    """Write one sequence folder. ``frames``: ``(N, 3, H, W)`` float in [0, 1] or ``(N, H, W, 3)`` uint8.

    Every argument is checked first (:func:`_check_write_arguments`); the folder is then written whole
    or not at all, replacing an earlier sequence folder of that name.
    """
    if frames_format not in FRAME_FORMATS:
        raise ValueError(f"frames_format must be one of {FRAME_FORMATS}, got {frames_format!r}")
    if pose_frame not in POSE_FRAMES:
        raise ValueError(f"pose_frame must be one of {POSE_FRAMES}, got {pose_frame!r}")
    images = _to_uint8_hwc(frames)  # (N, H, W, 3)
    N, H, W, _ = images.shape
    R, t, K = (_as_float64(x, name) for x, name in ((R, "R"), (t, "t"), (K, "K")))
    if fps is not None:
        _check_fps(fps)  # before it divides the default timestamps
    if timestamps is None:
        timestamps = np.arange(N) / (fps if fps else 1.0)
    timestamps = _as_float64(timestamps, "timestamps")
    if depth is not None:
        depth = _as_float64(depth, "depth").astype(np.float32)
    _check_poses(R, t, K, timestamps, N, "arguments", size=(H, W))
    info = _check_write_arguments(Path(folder), N, H, W, depth, fps, meta)
    info |= {"frames": frames_format, "pose_frame": pose_frame}
    with atomic_folder(folder) as tmp:
        _write_files(tmp, images, R, t, K, timestamps, depth, fps, frames_format, info)
    return Path(folder)


def _write_files(folder: Path, images, R, t, K, timestamps, depth, fps, frames_format: str, info) -> None:
    W, H = images.shape[2], images.shape[1]
    if frames_format == "png":
        (folder / "frames").mkdir(exist_ok=True)
        for k, img in enumerate(images):
            cv2.imwrite(str(folder / "frames" / f"{k:06d}.png"), img[..., ::-1])
    elif frames_format == "npz":
        np.savez_compressed(folder / "frames.npz", frames=images)
    else:
        writer = cv2.VideoWriter(
            str(folder / "frames.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), fps or 4.0, (W, H)
        )
        if not writer.isOpened():
            raise RuntimeError(
                "OpenCV could not open an MP4 writer (no FFmpeg backend?); use frames_format='png'"
            )
        for img in images:
            writer.write(np.ascontiguousarray(img[..., ::-1]))
        writer.release()
    np.savez(folder / "poses.npz", R=R, t=t, K=K, timestamps=timestamps)
    if depth is not None:
        np.savez_compressed(folder / "depth.npz", depth=depth)
    info = info | {"sha256": _file_hashes(folder)}
    (folder / "meta.json").write_text(json.dumps(info, indent=2))


def _file_hashes(folder: Path) -> dict[str, str]:
    """``{relative path: SHA-256}`` of every file in ``folder`` but meta.json."""
    files = sorted(p for p in folder.rglob("*") if p.is_file() and p.name != "meta.json")
    return {p.relative_to(folder).as_posix(): sha256_file(p) for p in files}


def sequence_damage(folder: str | Path) -> str | None:
    """What is wrong with a written sequence folder, or ``None`` when every file ``write_sequence``
    wrote is there with the SHA-256 that meta.json records (and nothing else is)."""
    folder = Path(folder)
    try:
        meta = _read_meta(folder / "meta.json")
    except SequenceFormatError as err:
        return str(err)
    recorded = meta.get("sha256")
    if not isinstance(recorded, dict) or not recorded:
        return f"{folder / 'meta.json'}: no 'sha256' record of the folder's files"
    found = _file_hashes(folder)
    for name, digest in sorted(recorded.items()):
        if name not in found:
            return f"{folder / name} is missing"
        if found[name] != digest:
            return f"{folder / name} differs from the SHA-256 recorded in meta.json"
    extra = sorted(set(found) - set(recorded))
    if extra:
        return f"{folder / extra[0]} was not written with the sequence"
    return None


def _to_uint8_hwc(frames) -> np.ndarray:
    x = frames.detach().cpu().numpy() if isinstance(frames, Tensor) else np.asarray(frames)
    if x.ndim == 4 and x.shape[1] == 3 and x.dtype != np.uint8:
        if not np.isfinite(x).all():
            raise ValueError("frames hold NaN or inf; frames are (N, 3, H, W) floats in [0, 1]")
        return (np.clip(x, 0.0, 1.0).transpose(0, 2, 3, 1) * 255 + 0.5).astype(np.uint8)
    if x.ndim == 4 and x.shape[-1] == 3 and x.dtype == np.uint8:
        return x
    raise ValueError(
        f"frames must be (N, 3, H, W) float in [0, 1] or (N, H, W, 3) uint8, got {x.shape} {x.dtype}"
    )


# ---------------------------------------------------------------------------------------- validation
# The rules a sequence obeys, shared by write_sequence (before anything is written) and the reader.

RESERVED_META = (
    "format",
    "version",
    "num_frames",
    "height",
    "width",
    "frames",
    "pose_frame",
    "fps",
    "sha256",
)


def _as_float64(x, name: str) -> np.ndarray:
    try:
        return np.asarray(x.detach().cpu() if isinstance(x, Tensor) else x, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be a numeric array or tensor, got {type(x).__name__} ({err})") from err


def _check_fps(fps) -> None:
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a finite number > 0 (frames per second), got {fps!r}")


def _first_bad(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask.reshape(len(mask), -1).any(axis=1))[0])


def _check_poses(R, t, K, timestamps, N: int, where, *, size: tuple[int, int]) -> None:
    """R proper rotations, t and K finite, K ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` with ``fx, fy > 0``
    and the principal point inside the ``size = (H, W)`` frame (``-0.5 <= cx <= W - 0.5``, the same for
    ``cy``), timestamps finite and strictly increasing; raises naming ``where`` and the first frame at
    fault."""
    if R.shape != (N, 3, 3) or t.shape != (N, 3):
        raise SequenceFormatError(
            f"{where}: R must be ({N}, 3, 3) and t ({N}, 3), got {R.shape} and {t.shape}"
        )
    if K.shape not in ((3, 3), (N, 3, 3)):
        raise SequenceFormatError(f"{where}: K must be (3, 3) or ({N}, 3, 3), got {K.shape}")
    orth = np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max() if N else 0.0
    if not np.isfinite(R).all() or orth > 1e-4 or (np.linalg.det(R) < 0).any():
        raise SequenceFormatError(f"{where}: R must hold proper rotation matrices (R R^T = I, det +1)")
    if not np.isfinite(t).all():
        raise SequenceFormatError(f"{where}: t holds NaN or inf (frame {_first_bad(~np.isfinite(t))})")
    Ks = K.reshape(-1, 3, 3)
    if not np.isfinite(Ks).all():
        raise SequenceFormatError(f"{where}: K holds NaN or inf")
    if not ((Ks[:, 0, 0] > 0) & (Ks[:, 1, 1] > 0)).all():
        raise SequenceFormatError(
            f"{where}: K's focal lengths fx = K[0, 0] and fy = K[1, 1] must be > 0 pixels, got "
            f"fx {Ks[:, 0, 0].min():g}, fy {Ks[:, 1, 1].min():g} (smallest)"
        )
    form = np.abs(Ks[:, [0, 1, 2, 2, 2], [1, 0, 0, 1, 2]] - np.array([0, 0, 0, 0, 1])).max()
    if form > 1e-6:
        raise SequenceFormatError(f"{where}: K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew)")
    H, W = size
    for axis, name, extent in ((0, "cx", W), (1, "cy", H)):
        c = Ks[:, axis, 2]
        outside = (c < -0.5) | (c > extent - 0.5)
        if outside.any():
            raise SequenceFormatError(
                f"{where}: K's principal point {name} = {c[outside][0]:g} lies outside the "
                f"{W} x {H} frames (-0.5 .. {extent - 0.5:g}): K is for other frames"
            )
    if timestamps.shape != (N,) or not np.isfinite(timestamps).all() or (np.diff(timestamps) <= 0).any():
        raise SequenceFormatError(f"{where}: timestamps must be ({N},), finite and strictly increasing")


def _check_write_arguments(folder: Path, N: int, H: int, W: int, depth, fps, meta) -> dict:
    """What ``write_sequence`` checks beyond the poses; returns meta.json's content without the frame keys."""
    if N < 1 or H < 1 or W < 1:
        raise ValueError(f"frames must hold at least one frame of at least 1 x 1 pixels, got {(N, H, W)}")
    if depth is not None and depth.shape != (N, H, W):
        raise ValueError(f"depth must have shape (N, H, W) = {(N, H, W)}, got {depth.shape}")
    meta = dict(meta or {})
    clash = sorted(set(meta) & set(RESERVED_META))
    if clash:
        raise ValueError(f"meta must not set {clash}: write_sequence derives them from its arguments")
    try:
        json.dumps(meta)
    except (TypeError, ValueError) as err:
        raise ValueError(f"meta must be JSON-serialisable ({err})") from err
    foreign = folder.is_dir() and any(folder.iterdir()) and not (folder / "meta.json").is_file()
    if foreign or (folder.exists() and not folder.is_dir()):
        raise ValueError(
            f"{folder} exists and is not a sequence folder (no meta.json): write_sequence replaces the whole "
            "folder, so give a new or sequence folder path"
        )
    info = {"format": FORMAT, "version": VERSION, "num_frames": N, "height": H, "width": W}
    return info | ({"fps": fps} if fps else {}) | meta


def _read_npz(path: Path, keys: tuple[str, ...], optional: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """The named arrays of ``path``; a truncated or corrupt archive or a missing key raise naming the file."""
    try:
        with np.load(path) as z:
            absent = sorted(set(keys) - set(z.files))
            if absent:
                raise SequenceFormatError(f"{path}: missing arrays {absent}")
            return {k: z[k] for k in (*keys, *optional) if k in z.files}
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError) as err:
        if isinstance(err, SequenceFormatError):
            raise
        raise SequenceFormatError(
            f"{path}: not a readable .npz ({type(err).__name__}: {err}); truncated or corrupt, write it again"
        ) from err


def _meta_size(meta: dict, key: str, meta_path: Path) -> int:
    value = meta[key]
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise SequenceFormatError(f"{meta_path}: {key!r} must be a positive integer, got {value!r}")
    return value


def _read_meta(meta_path: Path) -> dict:
    """meta.json as a dict with its typed fields checked; every error names the file and the field."""
    if not meta_path.is_file():
        raise SequenceFormatError(
            f"{meta_path.parent}: missing meta.json (see rlwg.data.sequences for the layout)"
        )
    try:
        meta = json.loads(meta_path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as err:
        raise SequenceFormatError(f"{meta_path}: not UTF-8 text ({err})") from err
    except json.JSONDecodeError as err:
        raise SequenceFormatError(f"{meta_path}: not valid JSON ({err})") from err
    if not isinstance(meta, dict):
        raise SequenceFormatError(f"{meta_path}: must hold a JSON object, got {type(meta).__name__}")
    missing = {"format", "num_frames", "height", "width", "frames", "pose_frame"} - set(meta)
    if missing:
        raise SequenceFormatError(f"{meta_path}: missing keys {sorted(missing)}")
    version = meta.get("version", VERSION)
    if isinstance(version, bool) or not isinstance(version, int):
        raise SequenceFormatError(f"{meta_path}: 'version' must be an integer, got {version!r}")
    if meta["format"] != FORMAT or version > VERSION:
        raise SequenceFormatError(f"{meta_path}: format must be {FORMAT!r} version <= {VERSION}")
    if meta["frames"] not in FRAME_FORMATS or meta["pose_frame"] not in POSE_FRAMES:
        raise SequenceFormatError(
            f"{meta_path}: 'frames' must be one of {FRAME_FORMATS} and 'pose_frame' one of {POSE_FRAMES}"
        )
    fps = meta.get("fps")
    if fps is not None and (
        isinstance(fps, bool) or not isinstance(fps, (int, float)) or not (math.isfinite(fps) and fps > 0)
    ):
        raise SequenceFormatError(f"{meta_path}: 'fps' must be a number > 0 (frames per second), got {fps!r}")
    split = meta.get("split")
    if split is not None and (not isinstance(split, str) or not split or split != split.strip().lower()):
        raise SequenceFormatError(
            f"{meta_path}: 'split' must be a lower-case name such as 'train' or 'eval', got {split!r}"
        )
    if "metric_scale" in meta and not isinstance(meta["metric_scale"], bool):
        raise SequenceFormatError(
            f"{meta_path}: 'metric_scale' must be true or false, got {meta['metric_scale']!r}"
        )
    return meta


class _SequenceFolder:
    """One validated sequence folder; frames are decoded on demand."""

    def __init__(self, folder: Path):
        self.folder = folder
        meta_path = folder / "meta.json"
        self.meta = _read_meta(meta_path)
        sizes = ("num_frames", "height", "width")
        self.N, self.H, self.W = (_meta_size(self.meta, k, meta_path) for k in sizes)
        poses_path = folder / "poses.npz"
        if not poses_path.is_file():
            raise SequenceFormatError(f"{folder}: missing poses.npz (R, t, K, timestamps)")
        poses = _read_npz(poses_path, ("R", "t", "K"), optional=("timestamps",))
        fps = self.meta.get("fps") or 1.0
        if "timestamps" not in poses:
            poses["timestamps"] = np.arange(self.N) / fps
        for key, value in poses.items():
            if value.dtype.kind not in "biuf":
                raise SequenceFormatError(
                    f"{poses_path}: {key!r} must be numbers, got an array of {value.dtype}"
                )
        self.R, self.t, self.K, self.timestamps = (
            poses[k].astype(np.float64) for k in ("R", "t", "K", "timestamps")
        )
        _check_poses(self.R, self.t, self.K, self.timestamps, self.N, poses_path, size=(self.H, self.W))
        self.frame_source = {
            "png": folder / "frames",
            "mp4": folder / "frames.mp4",
            "npz": folder / "frames.npz",
        }[self.meta["frames"]]
        if not self.frame_source.exists():
            raise SequenceFormatError(
                f"{folder}: meta.json frames={self.meta['frames']!r}, but {self.frame_source.name} is absent"
            )
        if self.meta["frames"] == "png":
            found = len(list(self.frame_source.glob("*.png")))
            if found != self.N:
                raise SequenceFormatError(
                    f"{self.frame_source}: {found} PNGs, meta.json says num_frames = {self.N}"
                )
        self.depth_path = folder / "depth.npz" if (folder / "depth.npz").is_file() else None
        self._video: np.ndarray | None = None

    def frames(self, idx: list[int]) -> np.ndarray:
        """``(len(idx), H, W, 3)`` uint8 RGB."""
        kind = self.meta["frames"]
        if kind == "png":
            out = []
            for k in idx:
                path = self.frame_source / f"{k:06d}.png"
                img = cv2.imread(str(path), cv2.IMREAD_COLOR)
                if img is None:
                    raise SequenceFormatError(f"{path}: missing or not a readable PNG")
                if img.shape[:2] != (self.H, self.W):
                    raise SequenceFormatError(
                        f"{path}: {img.shape[1]} x {img.shape[0]} pixels, meta.json says {self.W} x {self.H}"
                    )
                out.append(img[..., ::-1])
            video = np.stack(out)
        else:
            if self._video is None:
                self._video = self._decode_all()
            video = self._video[idx]
        if video.shape[1:] != (self.H, self.W, 3):
            raise SequenceFormatError(
                f"{self.folder}: frames are {video.shape[1:]}, meta.json says {(self.H, self.W, 3)}"
            )
        return video

    def _decode_all(self) -> np.ndarray:
        if self.meta["frames"] == "npz":
            video = _read_npz(self.frame_source, ("frames",))["frames"]
        else:
            cap = cv2.VideoCapture(str(self.frame_source))
            out = []
            while True:
                ok, img = cap.read()
                if not ok:
                    break
                out.append(img[..., ::-1])
            cap.release()
            video = np.stack(out) if out else np.zeros((0, self.H, self.W, 3), np.uint8)
        if len(video) != self.N or video.dtype != np.uint8:
            raise SequenceFormatError(
                f"{self.frame_source}: {len(video)} frames of {video.dtype}, meta.json says {self.N} of uint8"
            )
        return video

    def depth(self, idx: list[int]) -> np.ndarray:
        if self.depth_path is None:
            return np.full((len(idx), self.H, self.W), np.nan, np.float32)
        depth = _read_npz(self.depth_path, ("depth",))["depth"]
        if depth.shape != (self.N, self.H, self.W):
            raise SequenceFormatError(
                f"{self.depth_path}: 'depth' must be {(self.N, self.H, self.W)}, got {depth.shape}"
            )
        return depth[idx].astype(np.float32)


def _select_split(sequences: list[_SequenceFolder], split: str | None, root) -> list[_SequenceFolder]:
    if split is None:
        return sequences
    kept = [s for s in sequences if s.meta.get("split", split) == split]
    if not kept:
        found = sorted({str(s.meta.get("split")) for s in sequences})
        raise SequenceFormatError(f"{root}: no sequence folder of split {split!r} (their splits: {found})")
    return kept


class SequenceFolderDataset(Dataset):
    """Windows of ``num_frames`` frames (``frame_step`` apart, starting every ``window_step`` frames) over
    one or more sequence folders, as the sequence dict of ARCHITECTURE.md.

    Poses are re-expressed relative to each window's first frame and turned into actions with
    ``rlwg.geometry``; ``height`` / ``width`` resize frames (anti-aliased bilinear) and depth (nearest)
    and rescale ``K`` to match. ``root`` is a sequence folder, a folder of sequence folders, or a list.
    ``split`` keeps the folders whose meta.json names that ``"split"`` (the converters of
    ``rlwg.data.convert`` write ``"train"`` or ``"eval"``); a folder that names none is in every split.
    """

    def __init__(
        self,
        root: str | Path | list[str | Path],
        *,
        num_frames: int = 13,
        frame_step: int = 1,
        window_step: int | None = None,
        height: int | None = None,
        width: int | None = None,
        regime: str = "real",
        split: str | None = None,
    ):
        if num_frames < 2 or frame_step < 1:
            raise ValueError(f"need num_frames >= 2 and frame_step >= 1, got {num_frames}, {frame_step}")
        if (height is None) != (width is None):
            raise ValueError("give both height and width to resize, or neither")
        folders = [Path(p) for p in root] if isinstance(root, list) else self._discover(Path(root))
        self.sequences = _select_split([_SequenceFolder(f) for f in folders], split, root)
        sizes = {(s.H, s.W): s.folder for s in self.sequences}
        if height is None and len(sizes) > 1:
            (a, fa), (b, fb) = list(sizes.items())[:2]
            raise SequenceFormatError(
                f"{fa} has {a[1]} x {a[0]} frames but {fb} {b[1]} x {b[0]}: a batch needs one size; "
                "pass height and width to resize them all"
            )
        self.num_frames, self.frame_step = num_frames, frame_step
        self.window_step = window_step or (num_frames - 1) * frame_step
        self.size = (height, width) if height is not None else None
        self.regime = regime
        span = (num_frames - 1) * frame_step + 1
        self.windows = [
            (s, start)
            for s, seq in enumerate(self.sequences)
            for start in range(0, seq.N - span + 1, self.window_step)
        ]
        if not self.windows:
            raise ValueError(f"no sequence under {root} has the {span} frames a window of {num_frames} needs")

    @staticmethod
    def _discover(root: Path) -> list[Path]:
        if (root / "meta.json").is_file():
            return [root]
        found = sorted(p.parent for p in root.glob("*/meta.json"))
        if not found:
            raise SequenceFormatError(
                f"{root}: neither a sequence folder nor a folder of them (no meta.json found)"
            )
        return found

    @property
    def metric_scale(self) -> bool:
        """False when a sequence's meta.json says its translations have no metric scale (a monocular
        trajectory); pose errors against it need a scale alignment."""
        return all(s.meta.get("metric_scale", True) is not False for s in self.sequences)

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < len(self.windows):
            raise IndexError(f"index {index} out of range for {len(self.windows)} windows")
        s, start = self.windows[index]
        seq = self.sequences[s]
        idx = list(range(start, start + (self.num_frames - 1) * self.frame_step + 1, self.frame_step))
        frames = torch.from_numpy(seq.frames(idx)).permute(0, 3, 1, 2).float() / 255.0  # (T, 3, H, W)
        depth = torch.from_numpy(seq.depth(idx))  # (T, H, W)
        K = torch.from_numpy(seq.K if seq.K.ndim == 2 else seq.K[start]).float()  # (3, 3)
        R_abs, t_abs = torch.from_numpy(seq.R[idx]), torch.from_numpy(seq.t[idx])  # (T, 3, 3), (T, 3)
        # Relative to the window's first frame: T_0k = T_ref0^-1 T_refk (also right for pose_frame "first").
        R, t = compose(*invert(R_abs[:1], t_abs[:1]), R_abs, t_abs)  # (T, 3, 3), (T, 3)
        if self.size is not None and self.size != (seq.H, seq.W):
            H, W = self.size
            frames = F.interpolate(frames, size=(H, W), mode="bilinear", antialias=True, align_corners=False)
            depth = F.interpolate(depth[:, None], size=(H, W), mode="nearest-exact")[:, 0]
            sx, sy = W / seq.W, H / seq.H
            K = K.clone()
            # pixel centres: u' + 0.5 = sx (u + 0.5)
            K[0, 0], K[0, 2] = K[0, 0] * sx, (K[0, 2] + 0.5) * sx - 0.5
            K[1, 1], K[1, 2] = K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5
        return {
            "frames": frames.clamp(0.0, 1.0).contiguous(),  # (T, 3, H, W)
            "depth": depth,  # (T, H, W)
            "R": R.float(),  # (T, 3, 3)
            "t": t.float(),  # (T, 3)
            "K": K,  # (3, 3)
            "actions": poses_to_actions(R[1:], t[1:]).float(),  # (T-1, 6)
            "timestamps": torch.from_numpy(seq.timestamps[idx] - seq.timestamps[start]).float(),  # (T,)
            "index": index,
            "scene_seed": -1,
            "regime": self.regime,
        }
