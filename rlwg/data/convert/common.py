"""What every converter shares: a recording's camera poses in docs/conventions.md's frame, frame-rate
subsampling, non-overlapping windows, train / eval splits, resizing with the intrinsics that go with
it, and the resumable writer of sequence folders with their manifest.

A converter turns its dataset into a :class:`Recording` (camera-to-world poses in OpenCV axes, one
per frame, and a way to read the frames in order); :func:`convert_recording` does the rest. Each
window becomes one sequence folder of ``rlwg.data.sequences`` (``pose_frame = "first"``: poses relative
to the window's first frame), written into ``DIR/.partial/`` and renamed into ``DIR`` once complete,
so ``DIR`` never holds a half-written sequence and a rerun skips the finished ones.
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

from rlwg.data.sequences import write_sequence
from rlwg.geometry import quaternion_to_matrix

PARTIAL = ".partial"  # temp folders of sequences being written; one level down, so no dataset sees them
PLANS = ".plans"  # each recording's settings, so a rerun with other settings is refused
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
    (``metric_scale`` says whether ``t`` is in metres).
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

    def ids(self) -> np.ndarray:
        return np.arange(len(self.timestamps)) if self.frame_ids is None else np.asarray(self.frame_ids)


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
        if self.fps is not None and not self.fps > 0:
            raise ValueError(f"--fps must be positive, got {self.fps}")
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


def intrinsics(fx: float, fy: float, cx: float, cy: float, where: str) -> np.ndarray:
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    if not np.isfinite(K).all() or min(abs(fx), abs(fy)) < 1e-9:
        raise ConversionError(
            f"{where}: intrinsics fx={fx} fy={fy} cx={cx} cy={cy} need finite, non-zero focals"
        )
    return K


def read_table(path: Path, columns: int, what: str) -> np.ndarray:
    """A whitespace-separated numeric text file as ``(rows, columns)`` float64."""
    if not path.is_file():
        raise ConversionError(f"{path}: {what} file is missing")
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = line.split()
        if len(parts) != columns:
            raise ConversionError(f"{path}: line {n}: expected {columns} numbers ({what}), got {len(parts)}")
        try:
            rows.append([float(p) for p in parts])
        except ValueError as err:
            raise ConversionError(f"{path}: line {n}: {err}") from err
    if not rows:
        raise ConversionError(f"{path}: no {what} rows")
    return np.asarray(rows, dtype=np.float64)


def check_increasing(ts: np.ndarray, path: Path) -> None:
    bad = ~np.isfinite(ts)
    if bad.any():
        raise ConversionError(f"{path}: line {int(np.flatnonzero(bad)[0]) + 1}: timestamp is NaN or inf")
    back = np.flatnonzero(np.diff(ts) <= 0)
    if len(back):
        raise ConversionError(f"{path}: line {int(back[0]) + 2}: timestamps must be strictly increasing")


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
    s = max(H / h, W / w)
    rh, rw = max(H, round(h * s)), max(W, round(w * s))
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    resized = cv2.resize(image, (rw, rh), interpolation=interp)
    y0, x0 = (rh - H) // 2, (rw - W) // 2
    sx, sy = rw / w, rh / h
    K2 = K.astype(np.float64).copy()
    K2[0, 0], K2[0, 2] = K[0, 0] * sx, (K[0, 2] + 0.5) * sx - 0.5 - x0
    K2[1, 1], K2[1, 2] = K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5 - y0
    return np.ascontiguousarray(resized[y0 : y0 + H, x0 : x0 + W]), K2


def read_image(path: Path) -> np.ndarray:
    """An image file as RGB uint8, or a :class:`ConversionError` naming it."""
    if not path.is_file():
        raise ConversionError(f"{path}: image file is missing")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ConversionError(f"{path}: unreadable image (not a valid JPEG/PNG, or truncated)")
    return img[..., ::-1]


# ------------------------------------------------------------------------------------------ writing


def _hash(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _plan(rec: Recording, options: Options, wins: list[np.ndarray], parts: dict[str, list[int]]) -> dict:
    settings = {
        "fps": options.fps,
        "size": list(options.size),
        "num_frames": options.num_frames,
        "max_sequences": options.max_sequences,
        "max_eval_sequences": options.max_eval_sequences,
        "eval_fraction": options.eval_fraction,
        "seed": options.seed,
        "frames_format": options.frames_format,
    }
    ids = rec.ids()
    sequences = {f"{rec.name}_{int(ids[wins[w][0]]):07d}": split for split in SPLITS for w in parts[split]}
    return {"recording": rec.name, "settings": settings, "sequences": dict(sorted(sequences.items()))}


def _check_plan(path: Path, plan: dict) -> None:
    if not path.is_file():
        return
    before = json.loads(path.read_text())
    if before["settings"] != plan["settings"]:
        diff = {
            k: (before["settings"].get(k), v)
            for k, v in plan["settings"].items()
            if before["settings"].get(k) != v
        }
        raise SystemExit(
            f"{path.parent.parent}: recording {plan['recording']!r} was converted with other settings "
            f"(before, now): {diff}; use the same options or another --out"
        )


def write_manifest(out: Path) -> Path:
    """``DIR/manifest.json``: every finished sequence of every recording in ``DIR``, its split, source
    frames and the SHA-256 of each of its files (written atomically)."""
    sequences = {}
    recordings = {}
    for plan_file in sorted((out / PLANS).glob("*.json")):
        plan = json.loads(plan_file.read_text())
        recordings[plan["recording"]] = {"settings": plan["settings"], **plan.get("stats", {})}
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
                "sha256": {p.relative_to(folder).as_posix(): _hash(p) for p in files},
            }
    counts = {s: sum(v["split"] == s for v in sequences.values()) for s in SPLITS}
    manifest = {"format": "rlwg-manifest", "version": 1, "counts": counts, "recordings": recordings}
    manifest["sequences"] = dict(sorted(sequences.items()))
    tmp = out / f".{MANIFEST}.tmp"
    tmp.write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    tmp.replace(out / MANIFEST)
    return out / MANIFEST


def convert_recording(
    rec: Recording, out: str | Path, options: Options, *, progress: bool = True, log=print
) -> Path:
    """Cut ``rec`` into windows, write the planned sequence folders ``out`` lacks, update the manifest."""
    from tqdm.auto import tqdm

    out = Path(out)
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
    plans = out / PLANS
    plans.mkdir(parents=True, exist_ok=True)
    _check_plan(plans / f"{rec.name}.json", plan)
    (plans / f"{rec.name}.json").write_text(json.dumps(plan, indent=1, sort_keys=True) + "\n")
    partial = out / PARTIAL
    for stale in partial.glob(f"{rec.name}_*"):  # left by an interrupted run
        shutil.rmtree(stale)
    ids = rec.ids()
    by_start = {f"{rec.name}_{int(ids[w[0]]):07d}": w for w in wins}
    todo = [(name, by_start[name], split) for name, split in plan["sequences"].items()]
    todo = [x for x in todo if not (out / x[0] / "meta.json").is_file()]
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
            small, K_out = resize_to(image, rec.K, options.size)
            k = owner[index]
            pending.setdefault(k, {})[index] = small
            name, w, split = todo[k]
            if len(pending[k]) == len(w):
                images = pending.pop(k)
                _write_window(out, partial, name, rec, w, [images[int(i)] for i in w], K_out, split, options)
                bar.update(1)
        bar.close()
        if pending:
            missing = sorted(i for k in pending for i in set(map(int, todo[k][1])) - set(pending[k]))
            raise ConversionError(f"{rec.name}: the frame reader gave no image for frames {missing[:10]}")
    return write_manifest(out)


def _write_window(
    out: Path, partial: Path, name: str, rec: Recording, w: np.ndarray, images, K, split, options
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
    tmp.rename(out / name)  # atomic: the folder appears in DIR only once complete
