"""What every converter shares: a recording's camera poses in docs/conventions.md's frame, frame-rate
subsampling, non-overlapping windows, train / eval splits, resizing with the intrinsics that go with
it, and the resumable writer of sequence folders with their manifest.

A converter turns its dataset into a :class:`Recording` (camera-to-world poses in OpenCV axes, one
per frame, and a way to read the frames in order); :func:`convert_recording` does the rest. Each
window becomes one sequence folder of ``rlwg.data.sequences`` (``pose_frame = "first"``: poses relative
to the window's first frame), written into ``DIR/.partial/`` and renamed into ``DIR`` once complete,
so ``DIR`` never holds a half-written sequence and a rerun skips the finished ones.

What made a recording's sequences is recorded in ``DIR/.plans/<recording>.json`` and in each sequence's
meta.json (``"conversion"``): every option (the common ones and the converter's own) and the SHA-256 of
every input file. A rerun into ``DIR`` with other options or other inputs is refused; a finished sequence
whose files no longer have the SHA-256s its meta.json records is written again.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from rlwg.data.sequences import sequence_damage, write_sequence
from rlwg.files import atomic_write_text, sha256_file
from rlwg.geometry import quaternion_to_matrix

PARTIAL = ".partial"  # temp folders of sequences being written; one level down, so no dataset sees them
PLANS = ".plans"  # each recording's options and inputs, so a rerun with others is refused
PLAN_FORMAT, PLAN_VERSION = "rlwg-conversion-plan", 2
MANIFEST = "manifest.json"
SPLITS = ("train", "eval")


class ConversionError(ValueError):
    """An input file that cannot be converted; the message names the file and the problem."""


@dataclass
class Recording:
    """One recording of a dataset, ready to cut into windows.

    ``R (N, 3, 3)``, ``t (N, 3)``: camera -> world of each frame, OpenCV camera axes (x right, y down,
    z forward), float64. ``K (3, 3)`` in pixels of the source images; ``timestamps (N,)`` seconds,
    strictly increasing. ``frames(indices)`` yields ``(index, RGB uint8 (h, w, 3))`` for the given
    indices, in any order (the writer completes a window when its last frame arrives), and raises
    :class:`ConversionError` naming an unreadable image. ``meta`` goes to every sequence's meta.json
    (``metric_scale`` says whether ``t`` is in metres). ``options``: the converter's own options (JSON
    values) and ``inputs``: ``{role: path}`` of the files (or folders) the recording is read from, both
    recorded so a rerun with others is refused. ``size``: ``(h, w)`` of the frames ``K`` is for, where
    the converter knows it before reading a frame; ``frame_label(index)`` names a frame in messages.
    """

    name: str
    timestamps: np.ndarray
    R: np.ndarray
    t: np.ndarray
    K: np.ndarray
    frames: Callable[[list[int]], Iterator[tuple[int, np.ndarray]]]
    meta: dict = field(default_factory=dict)
    dropped: int = 0  # source frames left out because no pose matched them
    frame_ids: np.ndarray | None = None  # the dataset's own frame numbers (default 0..N-1)
    options: dict = field(default_factory=dict)
    inputs: dict[str, Path] = field(default_factory=dict)
    size: tuple[int, int] | None = None
    frame_label: Callable[[int], str] | None = None

    def ids(self) -> np.ndarray:
        return np.arange(len(self.timestamps)) if self.frame_ids is None else np.asarray(self.frame_ids)

    def label(self, index: int) -> str:
        if self.frame_label is not None:
            return self.frame_label(index)
        return f"{self.name}: frame {int(self.ids()[index])}"


@dataclass(frozen=True)
class Options:
    """The settings of a conversion (the command line's common options)."""

    fps: float | None = None
    size: tuple[int, int] = (64, 64)
    num_frames: int = 13
    max_sequences: int | None = None
    max_eval_sequences: int | None = 200
    eval_fraction: float = 0.1
    seed: int = 0
    frames_format: str = "png"

    def __post_init__(self):
        object.__setattr__(self, "size", tuple(self.size))  # a command line gives a list
        if self.fps is not None and not (np.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"--fps must be a finite number > 0, got {self.fps}")
        if len(self.size) != 2 or min(self.size) < 1:
            raise ValueError(f"--size must be two positive integers H W, got {self.size}")
        if self.num_frames < 2:
            raise ValueError(f"--num-frames must be at least 2, got {self.num_frames}")
        if not 0.0 <= self.eval_fraction < 1.0:
            raise ValueError(f"--eval-fraction must be in [0, 1), got {self.eval_fraction}")
        for name in ("max_sequences", "max_eval_sequences"):
            if getattr(self, name) is not None and getattr(self, name) < 0:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(self, name)}")


# ---------------------------------------------------------------------------------------------- poses


def rotations_from_quaternions(q: np.ndarray, where: str, *, tol: float = 1e-3) -> np.ndarray:
    """``(N, 4)`` ``(w, x, y, z)`` quaternions of a pose file -> ``(N, 3, 3)`` float64 rotations.

    Rejects non-finite and non-unit quaternions (``| |q| - 1 | > tol``), naming the 1-based row.
    """
    q = np.asarray(q, dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1)  # (N,)
    bad = ~np.isfinite(q).all(-1) | ~(np.abs(norm - 1.0) <= tol)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ConversionError(
            f"{where}: row {i + 1}: quaternion {q[i].tolist()} is not a finite unit quaternion "
            f"(norm {norm[i]:.6g}); {int(bad.sum())} such rows"
        )
    return quaternion_to_matrix(torch.from_numpy(q)).numpy()  # (N, 3, 3)


def check_rigid(T: np.ndarray, where: str, *, tol: float = 1e-4) -> np.ndarray:
    """A ``4 x 4`` rigid transform (finite, orthonormal rotation with det +1, last row 0 0 0 1), float64."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ConversionError(f"{where}: expected a 4 x 4 transform, got shape {T.shape}")
    if not np.isfinite(T).all():
        raise ConversionError(f"{where}: the transform holds NaN or inf")
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > tol or np.linalg.det(R) < 0:
        raise ConversionError(f"{where}: the rotation part is not orthonormal with det +1:\n{R}")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > tol:
        raise ConversionError(f"{where}: the last row must be 0 0 0 1, got {T[3].tolist()}")
    return T


def check_positions(t: np.ndarray, where: str) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    bad = ~np.isfinite(t).all(-1)
    if bad.any():
        raise ConversionError(f"{where}: row {int(np.flatnonzero(bad)[0]) + 1}: position is NaN or inf")
    return t


def compose_rigid(R: np.ndarray, t: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(R, t) @ T`` for poses ``(N, 3, 3)``, ``(N, 3)`` and one ``4 x 4`` transform ``T``."""
    return R @ T[:3, :3], np.einsum("nij,j->ni", R, T[:3, 3]) + t


def relative_to_first(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Poses relative to the first: ``T_0k = T_w0^-1 T_wk`` (docs/conventions.md), float64."""
    R0T = R[0].T
    return R0T @ R, (t - t[0]) @ R0T.T


def nearest(source: np.ndarray, query: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """For each query time the index of the nearest ``source`` time (sorted) and whether it lies
    within ``tolerance`` seconds."""
    j = np.clip(np.searchsorted(source, query), 1, max(len(source) - 1, 1))
    left = np.clip(j - 1, 0, len(source) - 1)
    right = np.clip(j, 0, len(source) - 1)
    pick = np.where(np.abs(source[left] - query) <= np.abs(source[right] - query), left, right)
    return pick, np.abs(source[pick] - query) <= tolerance


def intrinsics(
    fx: float, fy: float, cx: float, cy: float, where: str, size: tuple[int, int] | None = None
) -> np.ndarray:
    """``K`` of pixel intrinsics, checked: finite, ``fx, fy > 0``, and (``size = (h, w)`` of the frames they
    are for, where known) the principal point inside the frame (:func:`check_intrinsics_fit`)."""
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    if not np.isfinite(K).all() or not min(fx, fy) > 0:
        raise ConversionError(
            f"{where}: intrinsics fx={fx} fy={fy} cx={cx} cy={cy} need finite values and focal lengths > 0 "
            "pixels"
        )
    if size is not None:
        check_intrinsics_fit(K, size, where)
    return K


def check_intrinsics_fit(K: np.ndarray, size: tuple[int, int], where: str) -> None:
    """Raise unless the principal point of ``K`` lies inside frames of ``size = (h, w)`` pixels
    (``-0.5 <= cx <= w - 0.5``, the same for ``cy``): intrinsics of other frames otherwise."""
    h, w = size
    cx, cy = K[0, 2], K[1, 2]
    if not (-0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5):
        raise ConversionError(
            f"{where}: the principal point (cx, cy) = ({cx:g}, {cy:g}) lies outside the {w} x {h} pixel "
            "frames: these intrinsics are for frames of another size; give the intrinsics of these frames"
        )


def read_table(path: Path, columns: int, what: str) -> tuple[np.ndarray, np.ndarray]:
    """A whitespace-separated numeric text file as ``(rows, columns)`` float64 and the file's 1-based line
    number of each row (blank and ``#`` lines are skipped)."""
    if not path.is_file():
        raise ConversionError(f"{path}: {what} file is missing")
    rows, lines = [], []
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise ConversionError(f"{path}: not a text file ({err})") from err
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = line.split()
        if len(parts) != columns:
            raise ConversionError(f"{path}: line {n}: expected {columns} numbers ({what}), got {len(parts)}")
        try:
            rows.append([float(p) for p in parts])
        except ValueError as err:
            raise ConversionError(f"{path}: line {n}: {err}") from err
        lines.append(n)
    if not rows:
        raise ConversionError(f"{path}: no {what} rows")
    return np.asarray(rows, dtype=np.float64), np.asarray(lines)


def check_increasing(ts: np.ndarray, path: Path, lines: np.ndarray) -> None:
    """Raise, naming the file's line, unless the timestamps ``ts`` (read from ``lines``) are finite and
    strictly increasing."""
    bad = ~np.isfinite(ts)
    if bad.any():
        raise ConversionError(f"{path}: line {int(lines[np.flatnonzero(bad)[0]])}: timestamp is NaN or inf")
    back = np.flatnonzero(np.diff(ts) <= 0)
    if len(back):
        raise ConversionError(
            f"{path}: line {int(lines[back[0] + 1])}: timestamps must be strictly increasing"
        )


# ------------------------------------------------------------------------------- frames and windows


def subsample(timestamps: np.ndarray, fps: float | None) -> np.ndarray:
    """Indices of the frames nearest to a ``fps`` grid from the first frame (all frames for ``None``)."""
    if fps is None or len(timestamps) == 0:
        return np.arange(len(timestamps))
    grid = np.arange(timestamps[0], timestamps[-1] + 0.5 / fps, 1.0 / fps)
    pick, ok = nearest(timestamps, grid, 0.5 / fps)
    return np.unique(pick[ok])


def windows(timestamps: np.ndarray, kept: np.ndarray, num_frames: int) -> list[np.ndarray]:
    """Non-overlapping windows of ``num_frames`` consecutive kept frames that span no gap (a step longer
    than 1.5 times the median step: dropped frames or a pause in the recording)."""
    if len(kept) < num_frames:
        return []
    dt = np.diff(timestamps[kept])
    breaks = np.flatnonzero(dt > 1.5 * np.median(dt)) + 1
    out = []
    for run in np.split(kept, breaks):
        out += [run[s : s + num_frames] for s in range(0, len(run) - num_frames + 1, num_frames)]
    return out


def split_windows(n: int, options: Options) -> dict[str, list[int]]:
    """Window numbers of each split: the last ``eval_fraction`` of the recording (in time) is ``eval``,
    one window between the splits is left out, so their frames are neither shared nor adjacent; each
    split is then capped at its maximum by a seeded draw."""
    n_eval = 0 if options.eval_fraction == 0 or n < 3 else max(1, round(options.eval_fraction * n))
    parts = {"train": list(range(n - n_eval - (1 if n_eval else 0))), "eval": list(range(n - n_eval, n))}
    rng = np.random.default_rng(options.seed)
    caps = {"train": options.max_sequences, "eval": options.max_eval_sequences}
    for name in SPLITS:
        cap = caps[name]
        if cap is not None and len(parts[name]) > cap:
            parts[name] = sorted(rng.choice(parts[name], size=cap, replace=False).tolist())
    return parts


def resize_to(image: np.ndarray, K: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Scale ``image (h, w, 3)`` to cover ``size = (H, W)`` keeping its aspect, centre-crop the rest,
    and the ``K`` of the result (pixel centres: ``u' + 0.5 = s (u + 0.5) - crop``)."""
    h, w = image.shape[:2]
    H, W = size
    (rh, rw), (y0, x0) = _cover(image.shape[:2], size)
    interp = cv2.INTER_AREA if max(H / h, W / w) < 1 else cv2.INTER_LINEAR
    resized = cv2.resize(image, (rw, rh), interpolation=interp)
    return np.ascontiguousarray(resized[y0 : y0 + H, x0 : x0 + W]), resized_intrinsics(K, (h, w), size)


def _cover(source: tuple[int, int], size: tuple[int, int]) -> tuple[tuple[int, int], tuple[int, int]]:
    """The scaled size ``(rh, rw)`` of a ``source = (h, w)`` frame that covers ``size`` keeping its aspect,
    and the top-left ``(y0, x0)`` of the centre crop."""
    (h, w), (H, W) = source, size
    s = max(H / h, W / w)
    rh, rw = max(H, round(h * s)), max(W, round(w * s))
    return (rh, rw), ((rh - H) // 2, (rw - W) // 2)


def resized_intrinsics(K: np.ndarray, source: tuple[int, int], size: tuple[int, int]) -> np.ndarray:
    """``K`` of :func:`resize_to`'s output for frames of ``source = (h, w)``."""
    (rh, rw), (y0, x0) = _cover(source, size)
    sx, sy = rw / source[1], rh / source[0]
    K2 = K.astype(np.float64).copy()
    K2[0, 0], K2[0, 2] = K[0, 0] * sx, (K[0, 2] + 0.5) * sx - 0.5 - x0
    K2[1, 1], K2[1, 2] = K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5 - y0
    return K2


def decode_image(data: bytes, where: str) -> np.ndarray:
    """JPEG or PNG bytes as RGB uint8, or a :class:`ConversionError` naming ``where``. A JPEG without its
    end marker or a PNG without its end chunk is refused: OpenCV decodes a cut file into a frame whose
    missing part is grey."""
    body = data.rstrip(b"\x00")
    if data[:2] == b"\xff\xd8" and not body.endswith(b"\xff\xd9"):
        raise ConversionError(f"{where}: truncated JPEG (no end-of-image marker); the file is cut short")
    if data[:8] == b"\x89PNG\r\n\x1a\n" and b"IEND" not in body[-12:]:
        raise ConversionError(f"{where}: truncated PNG (no IEND chunk); the file is cut short")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    if img is None:
        raise ConversionError(f"{where}: the image cannot be decoded (not a valid JPEG or PNG)")
    return img[..., ::-1]


def read_image(path: Path) -> np.ndarray:
    """An image file as RGB uint8, or a :class:`ConversionError` naming it."""
    if not path.is_file():
        raise ConversionError(f"{path}: image file is missing")
    return decode_image(path.read_bytes(), str(path))


# ------------------------------------------------------------------------------------------ writing


def source_rate(timestamps: np.ndarray) -> float:
    """The frame rate of a recording: one over its median frame step."""
    return 1.0 / float(np.median(np.diff(timestamps))) if len(timestamps) > 1 else float("inf")


def input_identity(inputs: dict[str, Path]) -> dict[str, dict]:
    """``{role: {"name", "sha256"}}`` of each input file; a folder's ``sha256`` covers the names and
    bytes of all its files (``"files"``: how many)."""
    identity = {}
    for role, path in sorted(inputs.items()):
        path = Path(path)
        if path.is_dir():
            h = hashlib.sha256()
            files = sorted(p for p in path.rglob("*") if p.is_file())
            for f in files:
                h.update(f"{f.relative_to(path).as_posix()}\0{sha256_file(f)}\n".encode())
            identity[role] = {"name": path.name, "files": len(files), "sha256": h.hexdigest()}
        else:
            identity[role] = {"name": path.name, "sha256": sha256_file(path)}
    return identity


def _settings(options: Options) -> dict:
    return {
        "fps": options.fps,
        "size": list(options.size),
        "num_frames": options.num_frames,
        "max_sequences": options.max_sequences,
        "max_eval_sequences": options.max_eval_sequences,
        "eval_fraction": options.eval_fraction,
        "seed": options.seed,
        "frames_format": options.frames_format,
    }


def _plan(rec: Recording, options: Options, wins: list[np.ndarray], parts: dict[str, list[int]]) -> dict:
    ids = rec.ids()
    sequences = {f"{rec.name}_{int(ids[wins[w][0]]):07d}": split for split in SPLITS for w in parts[split]}
    conversion = {
        "settings": _settings(options),
        "source_options": json.loads(json.dumps(rec.options)),  # lists, as read back from JSON
        "inputs": input_identity(rec.inputs),
    }
    return {
        "format": PLAN_FORMAT,
        "version": PLAN_VERSION,
        "recording": rec.name,
        **conversion,
        "sequences": dict(sorted(sequences.items())),
    }


def _conversion(plan: dict) -> dict:
    """What made a recording's sequences: its settings, the converter's options, the inputs' hashes."""
    return {k: plan.get(k) for k in ("settings", "source_options", "inputs")}


def _read_plan(path: Path) -> dict:
    try:
        plan = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ConversionError(
            f"{path}: not valid JSON ({err}): the record of an earlier conversion is damaged; delete it "
            "(the finished sequences are checked against their own records) or use another --out"
        ) from err
    if not isinstance(plan, dict) or not isinstance(plan.get("settings"), dict):
        raise ConversionError(f"{path}: not a conversion record; delete it or use another --out")
    return plan


def _differences(before: dict, now: dict) -> list[str]:
    """``"what: before -> now"`` for each option or input that differs between two conversions."""
    out = []
    for group, label in (("settings", "--"), ("source_options", "--"), ("inputs", "input ")):
        a, b = before.get(group) or {}, now.get(group) or {}
        for key in sorted(set(a) | set(b)):
            if a.get(key) == b.get(key):
                continue
            if group == "inputs":
                old, new = (
                    x.get("sha256", "?")[:12] if isinstance(x, dict) else x for x in (a.get(key), b.get(key))
                )
                name = (b.get(key) or a.get(key) or {}).get("name", key)
                out.append(f"{label}{key} {name}: sha256 {old}.. -> {new}..")
            else:
                option = {"frames_format": "frames"}.get(key, key).replace("_", "-")
                out.append(f"{label}{option}: {a.get(key)!r} -> {b.get(key)!r}")
    return out


def _check_plan(path: Path, plan: dict, out: Path) -> None:
    """Refuse, in one line, a conversion into ``out`` whose options or inputs differ from those the
    recording's earlier conversion there recorded."""
    if not path.is_file():
        return
    before = _read_plan(path)
    if before.get("format") != PLAN_FORMAT or before.get("version") != PLAN_VERSION:
        raise ConversionError(
            f"{out}: recording {plan['recording']!r} was converted by an earlier rlwg that recorded neither "
            "its inputs nor all its options, so a rerun cannot tell whether they match; use another --out"
        )
    diff = _differences(_conversion(before), _conversion(plan))
    if diff:
        raise ConversionError(
            f"{out}: recording {plan['recording']!r} was converted with other options or inputs "
            f"(before -> now: {'; '.join(diff)}); use the same ones, or another --out"
        )


def write_manifest(out: Path) -> Path:
    """``DIR/manifest.json``: every finished sequence of every recording in ``DIR``, its split, source
    frames and the SHA-256 of each of its files (written atomically)."""
    sequences = {}
    recordings = {}
    for plan_file in sorted((out / PLANS).glob("*.json")):
        plan = _read_plan(plan_file)
        recordings[plan["recording"]] = {
            "settings": plan["settings"],
            "source_options": plan.get("source_options"),
            "inputs": plan.get("inputs"),
            **plan.get("stats", {}),
        }
        for name, split in plan["sequences"].items():
            folder = out / name
            if not (folder / "meta.json").is_file():
                continue
            meta = json.loads((folder / "meta.json").read_text())
            files = sorted(p for p in folder.rglob("*") if p.is_file())
            sequences[name] = {
                "split": split,
                "recording": plan["recording"],
                "num_frames": meta["num_frames"],
                "source_frames": meta.get("source_frames"),
                "sha256": {p.relative_to(folder).as_posix(): sha256_file(p) for p in files},
            }
    counts = {s: sum(v["split"] == s for v in sequences.values()) for s in SPLITS}
    manifest = {"format": "rlwg-manifest", "version": 1, "counts": counts, "recordings": recordings}
    manifest["sequences"] = dict(sorted(sequences.items()))
    return atomic_write_text(out / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True) + "\n")


def _first_frame_size(rec: Recording, index: int) -> tuple[int, int]:
    for _, image in rec.frames([index]):
        return tuple(image.shape[:2])
    raise ConversionError(f"{rec.label(index)}: the frame reader gave no image")


def _finished(out: Path, name: str, conversion: dict, log) -> bool:
    """Whether ``out/name`` is a whole sequence of this conversion; a folder of another one is refused, a
    damaged one is reported (and written again by the caller)."""
    folder = out / name
    if not folder.exists():
        return False
    sequence_files = ("meta.json", "poses.npz", "frames", "frames.npz", "frames.mp4")
    if not any((folder / f).exists() for f in sequence_files):
        raise ConversionError(
            f"{folder} exists and is not a sequence folder, but a sequence of this name is to be written "
            "there; move it away or use another --out"
        )
    problem = sequence_damage(folder)
    if problem is None:
        made_by = json.loads((folder / "meta.json").read_text()).get("conversion")
        if made_by != conversion:
            raise ConversionError(
                f"{folder}: made by another conversion than this one (before -> now: "
                f"{'; '.join(_differences(made_by or {}, conversion)) or 'no record'}); use another --out"
            )
        return True
    log(f"[rlwg.data.convert] {name} is damaged ({problem}); writing it again")
    return False


def convert_recording(
    rec: Recording, out: str | Path, options: Options, *, progress: bool = True, log=print
) -> Path:
    """Cut ``rec`` into windows, write the planned sequence folders ``out`` lacks (or holds damaged),
    update the manifest. Everything is checked before the first file is written."""
    from tqdm.auto import tqdm

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConversionError(f"--out {out} is a file; give a folder (it is created)")
    rate = source_rate(rec.timestamps)
    if options.fps is not None and options.fps > rate * (1 + 1e-3):
        raise ConversionError(
            f"{rec.name}: --fps {options.fps:g} is above the source's frame rate ({rate:.4g} fps, the median "
            f"step of its timestamps); give --fps {rate:.4g} or less, or leave it out"
        )
    kept = subsample(rec.timestamps, options.fps)
    wins = windows(rec.timestamps, kept, options.num_frames)
    if not wins:
        raise ConversionError(
            f"{rec.name}: {len(rec.timestamps)} frames with poses, {len(kept)} at "
            f"{options.fps or 'the source'} fps: too few (or too gappy) for a window of {options.num_frames}"
        )
    parts = split_windows(len(wins), options)
    plan = _plan(rec, options, wins, parts)
    plan["stats"] = {"frames": len(rec.timestamps), "dropped_frames": rec.dropped, "windows": len(wins)}
    conversion = _conversion(plan)
    ids = rec.ids()
    by_start = {f"{rec.name}_{int(ids[w[0]]):07d}": w for w in wins}
    size = rec.size or _first_frame_size(rec, int(by_start[next(iter(plan["sequences"]))][0]))
    check_intrinsics_fit(rec.K, size, f"{rec.name}: intrinsics")
    check_intrinsics_fit(
        resized_intrinsics(rec.K, size, options.size),
        options.size,
        f"{rec.name}: intrinsics after --size {options.size[0]} {options.size[1]} (the centre crop cuts "
        "the principal point away; give a --size of the source's aspect)",
    )
    plans = out / PLANS
    _check_plan(plans / f"{rec.name}.json", plan, out)
    todo = [(name, by_start[name], split) for name, split in plan["sequences"].items()]
    todo = [x for x in todo if not _finished(out, x[0], conversion, log)]
    atomic_write_text(plans / f"{rec.name}.json", json.dumps(plan, indent=1, sort_keys=True) + "\n")
    partial = out / PARTIAL
    for stale in partial.glob(f"{rec.name}_*"):  # left by an interrupted run
        shutil.rmtree(stale)
    done = len(plan["sequences"]) - len(todo)
    log(
        f"[rlwg.data.convert] {rec.name}: {len(rec.timestamps)} frames "
        f"({rec.dropped} dropped without a pose), "
        f"{len(wins)} windows of {options.num_frames} "
        f"(train {len(parts['train'])}, eval {len(parts['eval'])}); "
        f"writing {len(todo)} sequences "
        f"({done} already done) to {out}"
    )
    if todo:
        needed = sorted({int(i) for _, w, _ in todo for i in w})
        owner = {int(i): k for k, (_, w, _) in enumerate(todo) for i in w}
        pending: dict[int, dict[int, np.ndarray]] = {}
        K_out = None
        bar = tqdm(total=len(todo), desc=rec.name, unit="seq", disable=not progress)
        for index, image in rec.frames(needed):
            if image.shape[:2] != size:
                raise ConversionError(
                    f"{rec.label(index)}: {image.shape[1]} x {image.shape[0]} pixels, the recording's "
                    f"frames (and its intrinsics) are {size[1]} x {size[0]}; a frame of another camera or a "
                    "damaged file"
                )
            small, K_out = resize_to(image, rec.K, options.size)
            k = owner[index]
            pending.setdefault(k, {})[index] = small
            name, w, split = todo[k]
            if len(pending[k]) == len(w):
                images = pending.pop(k)
                _write_window(
                    out, partial, name, rec, w, [images[int(i)] for i in w], K_out, split, options, conversion
                )
                bar.update(1)
        bar.close()
        if pending:
            missing = sorted(i for k in pending for i in set(map(int, todo[k][1])) - set(pending[k]))
            raise ConversionError(f"{rec.name}: the frame reader gave no image for frames {missing[:10]}")
    return write_manifest(out)


def _write_window(
    out: Path, partial: Path, name: str, rec: Recording, w: np.ndarray, images, K, split, options, conversion
) -> None:
    R, t = relative_to_first(rec.R[w], rec.t[w])  # (T, 3, 3), (T, 3)
    tmp = partial / name
    if tmp.exists():
        shutil.rmtree(tmp)
    meta = {
        **rec.meta,
        "recording": rec.name,
        "split": split,
        "source_frames": [int(i) for i in rec.ids()[w]],
        "source_start_time": float(rec.timestamps[w[0]]),
        "conversion": conversion,
    }
    write_sequence(
        tmp,
        np.stack(images),
        R,
        t,
        K,
        timestamps=rec.timestamps[w] - rec.timestamps[w[0]],
        fps=options.fps,
        frames_format=options.frames_format,
        pose_frame="first",
        meta=meta,
    )
    final = out / name
    if final.exists():  # a damaged finished sequence: moved out of DIR first, deleted once replaced
        aside = partial / f"{name}.damaged"
        shutil.rmtree(aside, ignore_errors=True)
        final.rename(aside)
        tmp.rename(final)
        shutil.rmtree(aside)
    else:
        tmp.rename(final)  # atomic: the folder appears in DIR only once complete
