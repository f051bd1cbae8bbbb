"""EvaluatorModule: supervised training of TinyGeometryNet on the synthetic world's exact geometry.

Each step takes a batch of rendered sequences (frames, exact z-depth, poses relative to frame 0),
mirrors half of the clips (horizontal flip with the reflected poses, so the net is not biased to the
training regime's left turns), degrades the frames as generated video is degraded (colour jitter,
blur, JPEG, noise), and regresses log-depth, each frame's pose relative to frame 0 and the
consecutive relative poses (rotation geodesic, translation L1).

The depth loss is split (``depth_loss="split"``, :func:`depth_loss_terms`) into the clip-wide scale
(mean log error of the clip), the per-frame scale's deviation from it, and the scale-free rest (L1 of
the log error around the clip mean, plus gradient matching), so that the one number a monocular
net finds hardest (the metric scale) no longer competes with the frame-to-frame consistency that
DTRI measures; :func:`temporal_depth_loss` asks the log error itself to stay constant along the true
correspondences of consecutive frames.

Data: fresh clips from the CPU render workers of the data loader, plus (``gpu_render_threads > 0``)
clips rendered on the training device by background threads (:class:`DeviceClipSource`), plus a
device-side replay buffer that reuses every rendered clip a few times under fresh augmentations, so
that the GPU does not wait for the renderers. Training is time-bounded (``trainer.max_time``); the
learning rate follows a cosine over ``schedule_seconds`` of wall-clock time. At the end of fit the
frozen net is exported with ``rlwg.evaluators.tiny_geometry.save_pretrained``.

Continuing a run (``init_weights``, :func:`load_init_weights`): a GPU call lasts at most ten minutes,
so training accumulates across calls by starting each from the previous export (fp16 in the file,
fp32 in training; the optimizer state starts afresh, and the warm-up + cosine schedule runs again,
usually with a lower ``lr`` and a short ``warmup_steps``). The export's json then records the weights
it started from (``init_weights``) and the totals over the whole chain of runs (``cumulative``).
"""

from __future__ import annotations

import collections
import contextlib
import hashlib
import multiprocessing
import queue
import random
import threading
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import lightning as L
import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.data import ConcatDataset, DataLoader

from rlwg.data.synthetic import Scene, SyntheticDataModule, build_sequence, default_intrinsics, render
from rlwg.data.synthetic.regimes import SEED_BLOCK
from rlwg.evaluators.accuracy import geometry_errors
from rlwg.evaluators.corruptions import colour_jitter, gaussian_blur, gaussian_noise, jpeg
from rlwg.evaluators.tiny_geometry import WEIGHTS_DIR, TinyGeometryConfig, TinyGeometryNet, save_pretrained
from rlwg.geometry import backproject, consecutive_relative_poses, project
from rlwg.training.common import check_choice, check_number, raise_bad_options, warmup_cosine

CLIP_KEYS = ("frames", "depth", "R", "t")


@dataclass(frozen=True)
class Augment:
    """Strength ranges of the training corruptions (each drawn uniformly per clip)."""

    p: float = 0.8  # probability that a clip is corrupted at all
    blur_sigma: float = 1.5
    noise_sigma: float = 0.08
    brightness: float = 0.1
    contrast: float = 0.25
    saturation: float = 0.4
    gamma: float = 0.25
    jpeg_p: float = 0.3
    jpeg_quality: tuple[int, int] = (30, 90)


def geodesic_loss(R_pred: Tensor, R_true: Tensor, eps: float = 1e-7) -> Tensor:
    """Rotation angle of ``R_pred R_true^T`` in radians, smoothed at 0 so its gradient stays finite."""
    M = R_pred @ R_true.transpose(-1, -2)  # (..., 3, 3)
    w = torch.stack(
        [M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1
    )
    s = 0.5 * (w.pow(2).sum(-1) + eps).sqrt()  # (...) sin(angle)
    c = 0.5 * (M.diagonal(dim1=-2, dim2=-1).sum(-1) - 1)  # (...) cos(angle)
    return torch.atan2(s, c)


def log_depth_loss(log_pred: Tensor, depth: Tensor) -> Tensor:
    """L1 on log-depth plus L1 on its spatial gradients (sharp, consistent edges) over valid pixels."""
    ok = depth.isfinite() & (depth > 0)  # (B, T, H, W)
    log_true = torch.where(ok, depth.clamp_min(1e-6).log(), torch.zeros_like(depth))  # (B, T, H, W)
    err = torch.where(ok, log_pred - log_true, torch.zeros_like(log_pred))  # (B, T, H, W)
    l1 = err.abs().sum() / ok.sum().clamp_min(1)
    okx, oky = ok[..., 1:] & ok[..., :-1], ok[..., 1:, :] & ok[..., :-1, :]
    gx = (err[..., 1:] - err[..., :-1]).abs() * okx  # (B, T, H, W-1)
    gy = (err[..., 1:, :] - err[..., :-1, :]).abs() * oky  # (B, T, H-1, W)
    grad = (gx.sum() + gy.sum()) / (okx.sum() + oky.sum()).clamp_min(1)
    return l1 + grad


def _masked_mean(x: Tensor, ok: Tensor, dims: tuple[int, ...]) -> Tensor:
    """Mean of ``x`` over ``dims`` where ``ok`` (0 where nothing is valid)."""
    return (x * ok).sum(dims) / ok.sum(dims).clamp_min(1)


def depth_loss_terms(log_pred: Tensor, depth: Tensor) -> dict[str, Tensor]:
    """The log-depth error ``e = log_pred - log depth`` of ``(B, T, H, W)`` maps split into scalars:

    - ``clip_scale``: mean over clips of ``|m_c|``, ``m_c`` the mean of ``e`` over the clip's valid
      pixels (the clip-wide metric scale, ``exp(m_c)``);
    - ``frame_scale``: mean over clips and frames of ``|m_ct - m_c|``, ``m_ct`` the frame's mean error
      (the per-frame scale's drift within a clip);
    - ``shape``: mean over valid pixels of ``|e - m_c|`` (scale-free relative depth);
    - ``grad``: L1 of the spatial gradients of ``e`` (as in :func:`log_depth_loss`).

    Pixels with a non-finite or non-positive true depth (sky) are ignored; a clip or frame without a
    valid pixel contributes zero.
    """
    if log_pred.shape != depth.shape or log_pred.dim() != 4:
        raise ValueError(
            f"need log_pred and depth of one shape (B, T, H, W), got {log_pred.shape}, {depth.shape}"
        )
    ok = depth.isfinite() & (depth > 0)  # (B, T, H, W)
    okf = ok.to(log_pred.dtype)
    log_true = torch.where(ok, depth.clamp_min(1e-6).log(), torch.zeros_like(depth))  # (B, T, H, W)
    err = torch.where(ok, log_pred - log_true, torch.zeros_like(log_pred))  # (B, T, H, W)
    m_clip = _masked_mean(err, okf, (1, 2, 3))  # (B,)
    m_frame = _masked_mean(err, okf, (2, 3))  # (B, T)
    has_clip, has_frame = ok.flatten(1).any(1), ok.flatten(2).any(2)  # (B,), (B, T)
    clip_scale = (m_clip.abs() * has_clip).sum() / has_clip.sum().clamp_min(1)
    frame_scale = ((m_frame - m_clip[:, None]).abs() * has_frame).sum() / has_frame.sum().clamp_min(1)
    shape = ((err - m_clip.view(-1, 1, 1, 1)).abs() * okf).sum() / okf.sum().clamp_min(1)
    okx, oky = ok[..., 1:] & ok[..., :-1], ok[..., 1:, :] & ok[..., :-1, :]
    gx = (err[..., 1:] - err[..., :-1]).abs() * okx  # (B, T, H, W-1)
    gy = (err[..., 1:, :] - err[..., :-1, :]).abs() * oky  # (B, T, H-1, W)
    grad = (gx.sum() + gy.sum()) / (okx.sum() + oky.sum()).clamp_min(1)
    return {"clip_scale": clip_scale, "frame_scale": frame_scale, "shape": shape, "grad": grad}


def temporal_depth_loss(
    log_pred: Tensor, depth: Tensor, R: Tensor, t: Tensor, K: Tensor, occlusion_tol: float = 0.02
) -> Tensor:
    """Frame-to-frame consistency of the predicted depth along the TRUE geometry.

    For each consecutive pair ``(t, t+1)`` every pixel ``p`` of frame ``t`` with a true depth is carried
    into frame ``t+1`` with the true depth and relative pose (``X' = R_rel X + t_rel``, ``p' = pi(X')``);
    where frame ``t+1`` truly sees that point (inside the image, all four bilinear neighbours valid, and
    the true depth there within ``occlusion_tol`` (relative) of ``z'``: not occluded), the loss is the
    mean of ``|e_{t+1}(p') - e_t(p)|`` with ``e = log_pred - log depth`` (``e_{t+1}`` bilinear at
    ``p'``). Zero when the prediction is the truth times any per-clip constant; what DTRI asks of a
    depth map (the next frame's depth agrees with the carried one) up to the pose.

    ``log_pred, depth (B, T, H, W)``, poses relative to frame 0 ``R (B, T, 3, 3), t (B, T, 3)``,
    intrinsics ``K (3, 3)`` -> scalar.
    """
    B, T, H, W = depth.shape
    if log_pred.shape != depth.shape or R.shape != (B, T, 3, 3) or t.shape != (B, T, 3) or T < 2:
        raise ValueError(
            "need log_pred, depth (B, T>=2, H, W), R (B, T, 3, 3), t (B, T, 3); got "
            f"{tuple(log_pred.shape)}, {tuple(depth.shape)}, {tuple(R.shape)}, {tuple(t.shape)}"
        )
    K = K.to(depth.device, torch.float32)
    ok = depth.isfinite() & (depth > 0)  # (B, T, H, W)
    log_true = torch.where(ok, depth.clamp_min(1e-6).log(), torch.zeros_like(depth))  # (B, T, H, W)
    err = torch.where(ok, log_pred.float() - log_true, torch.zeros_like(depth))  # (B, T, H, W)
    R_rel, t_rel = consecutive_relative_poses(R.float(), t.float())  # (B, T-1, 3, 3), (B, T-1, 3)
    d0 = torch.where(ok[:, :-1], depth[:, :-1], torch.ones_like(depth[:, :-1]))  # (B, T-1, H, W)
    X = backproject(d0, K)  # (B, T-1, H, W, 3)
    X = torch.einsum("btij,bthwj->bthwi", R_rel, X) + t_rel[:, :, None, None]  # (B, T-1, H, W, 3)
    uv, z = project(X, K)  # (B, T-1, H, W, 2), (B, T-1, H, W)
    grid = torch.stack([2 * uv[..., 0] / (W - 1) - 1, 2 * uv[..., 1] / (H - 1) - 1], -1)  # (B, T-1, H, W, 2)
    inside = ok[:, :-1] & (z > 1e-3) & (grid.abs() <= 1).all(-1)  # (B, T-1, H, W)
    grid = torch.where(inside[..., None], grid, torch.zeros_like(grid)).flatten(0, 1)  # (B(T-1), H, W, 2)
    nxt = torch.stack(
        [err[:, 1:], ok[:, 1:].float(), torch.where(ok[:, 1:], depth[:, 1:], torch.zeros_like(depth[:, 1:]))],
        2,
    ).flatten(0, 1)  # (B(T-1), 3, H, W): error, validity, true depth of frame t+1
    s = F.grid_sample(nxt, grid, mode="bilinear", align_corners=True).view(B, T - 1, 3, H, W)
    seen = inside & (s[:, :, 1] > 1 - 1e-4) & ((s[:, :, 2] - z).abs() <= occlusion_tol * z)  # (B, T-1, H, W)
    diff = (s[:, :, 0] - err[:, :-1]).abs()  # (B, T-1, H, W)
    return (diff * seen).sum() / seen.sum().clamp_min(1)


def _build_packed(regime: str, split: str, index: int, num_frames: int, fps: float) -> dict:
    """``build_sequence`` in a builder process, returned as NumPy arrays (cheap to pickle)."""
    seq = build_sequence(regime, split, index, num_frames=num_frames, fps=fps)
    scene = {f.name: getattr(seq.scene, f.name) for f in fields(seq.scene)}
    scene = {k: v.numpy() if isinstance(v, Tensor) else v for k, v in scene.items()}
    return {"scene": scene, "R": seq.R.numpy(), "t": seq.t.numpy()}


def _unpack(packed: dict) -> tuple[Scene, Tensor, Tensor]:
    scene = {
        k: v if isinstance(v, (int, float, str)) else torch.from_numpy(v) for k, v in packed["scene"].items()
    }
    return Scene(**scene), torch.from_numpy(packed["R"]), torch.from_numpy(packed["t"])


def _builder_init() -> None:
    torch.set_num_threads(1)


class DeviceClipSource:
    """Background threads rendering training clips on ``device`` (CUDA: each on its own high-priority
    stream; CUDA cannot be used in forked data-loader workers, threads share the trainer's context).

    Each thread draws a random regime of ``regimes`` and a random index in ``index_range`` of the
    ``split``, builds its scene on the CPU (``build_sequence``; with ``builders > 0`` in that many
    forked processes, so that the NumPy-heavy scene building does not hold the trainer's GIL) and
    renders it with the exact renderer, then queues
    ``{"frames" (T, 3, H, W), "depth" (T, H, W), "R" (T, 3, 3), "t" (T, 3)}`` on ``device``. The
    queue holds at most ``queue_size`` clips, so the threads idle when the trainer consumes fewer.
    :meth:`take` never blocks. A failing thread stores its exception in ``error`` and stops (the
    trainer goes on with the loader's clips).
    """

    def __init__(
        self,
        regimes: tuple[str, ...],
        device: torch.device | str,
        *,
        threads: int = 1,
        builders: int = 0,
        queue_size: int = 256,
        split: str = "train",
        index_range: tuple[int, int] = (SEED_BLOCK // 2, SEED_BLOCK),
        options: dict | None = None,
        seed: int = 0,
    ):
        opts = {"height": 64, "width": 64, "num_frames": 13, "fps": 4.0, "hfov_deg": 70.0, "ssaa": 1}
        opts.update({k: v for k, v in (options or {}).items() if k in opts})
        lo, hi = index_range
        if not 0 <= lo < hi <= SEED_BLOCK or threads < 1 or queue_size < 1:
            raise ValueError(f"need 0 <= lo < hi <= {SEED_BLOCK}, threads >= 1, queue_size >= 1; got "
                             f"{index_range}, {threads}, {queue_size}")  # fmt: skip
        self.regimes, self.split, self.index_range, self.options = tuple(regimes), split, (lo, hi), opts
        self.device = torch.device(device)
        self.queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self.error: BaseException | None = None
        self.rendered = 0
        self._stop = threading.Event()
        # fork the builders before any of our threads exists (forking a threaded process is unsafe)
        self._pool = (
            multiprocessing.get_context("fork").Pool(builders, initializer=_builder_init)
            if builders > 0
            else None
        )
        self._threads = [
            threading.Thread(target=self._run, args=(seed + i,), name=f"clip-render-{i}", daemon=True)
            for i in range(threads)
        ]
        for th in self._threads:
            th.start()

    def _draw(self, rng: random.Random) -> tuple:
        """Arguments of :func:`_build_packed` for one random clip."""
        regime, index = rng.choice(self.regimes), rng.randrange(*self.index_range)
        return regime, self.split, index, self.options["num_frames"], self.options["fps"]

    def _run(self, seed: int) -> None:
        o, dev, rng = self.options, self.device, random.Random(seed)
        try:
            if dev.type == "cuda":
                torch.cuda.set_device(dev)
                context = torch.cuda.stream(torch.cuda.Stream(dev, priority=-1))
            else:
                context = contextlib.nullcontext()
            K = default_intrinsics(o["height"], o["width"], o["hfov_deg"]).to(dev)
            pending: collections.deque = collections.deque()
            with context, torch.no_grad():
                while not self._stop.is_set():
                    if self._pool is None:
                        scene, R, t = _unpack(_build_packed(*self._draw(rng)))
                    else:  # keep 4 scenes in flight per thread
                        while len(pending) < 4:
                            pending.append(self._pool.apply_async(_build_packed, self._draw(rng)))
                        job = pending.popleft()
                        while not job.ready() and not self._stop.is_set():
                            job.wait(0.1)
                        if self._stop.is_set():
                            break
                        scene, R, t = _unpack(job.get())
                    R, t = R.to(dev), t.to(dev)
                    frames, depth = render(scene, R, t, K, o["height"], o["width"], ssaa=o["ssaa"])
                    if dev.type == "cuda":
                        torch.cuda.current_stream(dev).synchronize()  # ready before the trainer reads it
                    clip = {"frames": frames, "depth": depth, "R": R, "t": t}
                    while not self._stop.is_set():
                        try:
                            self.queue.put(clip, timeout=0.1)
                            self.rendered += 1
                            break
                        except queue.Full:
                            continue
        except BaseException as e:  # noqa: BLE001 -- reported by the trainer, which goes on without
            self.error = e

    def take(self, n: int) -> dict[str, Tensor] | None:
        """Up to ``n`` queued clips stacked ``(m, ...)`` on ``device`` (``None`` if none is ready)."""
        clips = []
        while len(clips) < n:
            try:
                clips.append(self.queue.get_nowait())
            except queue.Empty:
                break
        if not clips:
            return None
        if self.device.type == "cuda":  # rendered on another stream: keep its memory until ours is done
            stream = torch.cuda.current_stream(self.device)
            for c in clips:
                for v in c.values():
                    v.record_stream(stream)
        return {k: torch.stack([c[k] for c in clips]) for k in CLIP_KEYS}

    def close(self, timeout: float = 5.0) -> None:
        self._stop.set()
        for th in self._threads:
            th.join(timeout)
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()
            self._pool = None


def mirror(frames: Tensor, depth: Tensor, R: Tensor, t: Tensor, flip: Tensor) -> tuple[Tensor, ...]:
    """Horizontally flip the clips where ``flip (B,)``: the reflected world seen along ``R -> S R S``,
    ``t -> S t`` with ``S = diag(-1, 1, 1)`` (CONVENTIONS.md, exact when ``cx = (W - 1) / 2``)."""
    S = torch.tensor([-1.0, 1.0, 1.0], device=R.device, dtype=R.dtype)
    f5, f4 = flip.view(-1, 1, 1, 1, 1), flip.view(-1, 1, 1, 1)
    frames = torch.where(f5, frames.flip(-1), frames)  # (B, T, 3, H, W)
    depth = torch.where(f4, depth.flip(-1), depth)  # (B, T, H, W)
    R = torch.where(f4, S.view(3, 1) * R * S.view(1, 3), R)  # (B, T, 3, 3)
    t = torch.where(flip.view(-1, 1, 1), t * S, t)  # (B, T, 3)
    return frames, depth, R, t


class EvaluatorDataModule(SyntheticDataModule):
    """The synthetic world's ``train`` splits of several ``regimes`` at once (default: seen and unseen
    scene families and motion styles, so the evaluator, like MapAnything, has seen the whole world it
    scores), with one validation loader per regime. Their ``eval`` splits stay untouched for the
    acceptance figures (``python -m rlwg.evaluator_report``).
    """

    def __init__(self, regimes: tuple[str, ...] = ("seen", "unseen"), **kwargs):
        super().__init__(regime=regimes[0], **kwargs)
        self.regimes = tuple(regimes)

    def train_dataloader(self) -> DataLoader:
        data = ConcatDataset([self.dataset(r, "train") for r in self.regimes])
        return self._loader(data, shuffle=True)

    def val_dataloader(self) -> list[DataLoader]:
        return [self._loader(self.dataset(r, "val"), shuffle=False) for r in self.regimes]


TOTAL_KEYS = ("trained_steps", "train_seconds", "clips_seen")


def resolve_init_weights(init_weights: str | Path) -> tuple[Path, Path]:
    """``(weights.safetensors, weights.json)`` of ``init_weights``: a bare name (no ``/``, no
    ``.safetensors``, e.g. ``"tiny_geometry"``) names weights shipped in ``rlwg/weights/``; anything
    else is a path to an exported ``.safetensors`` (or to its stem, ``DIR/tiny_geometry``), its json
    beside it. Raises ``FileNotFoundError`` naming the missing file."""
    text = str(init_weights)
    if not text:
        raise ValueError("init_weights is empty: give a shipped name or a path to a .safetensors export")
    if "/" not in text and not text.endswith(".safetensors"):
        weights = WEIGHTS_DIR / f"{text}.safetensors"
    else:
        weights = Path(text) if text.endswith(".safetensors") else Path(f"{text}.safetensors")
    meta = weights.with_suffix(".json")
    for path in (weights, meta):
        if not path.is_file():
            raise FileNotFoundError(
                f"init_weights {text!r}: {path} is missing (an export is NAME.safetensors + NAME.json, "
                "written by EvaluatorModule's export_dir or rlwg.evaluators.tiny_geometry.save_pretrained)"
            )
    return weights, meta


def _config_dict(config: TinyGeometryConfig | dict) -> dict:
    """A TinyGeometryConfig (or its json) as a plain dict with tuples as lists, comparable to the json."""
    d = asdict(TinyGeometryConfig(**config)) if isinstance(config, dict) else asdict(config)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


def load_init_weights(init_weights: str | Path, net: dict | None = None) -> tuple[TinyGeometryNet, dict]:
    """The trainable (fp32, train mode) :class:`TinyGeometryNet` of an export, and its provenance.

    ``net`` (the module's ``net`` argument): ``None`` takes the architecture from the export's json;
    otherwise the config it builds (defaults filled in) must equal the export's, else ``ValueError``
    naming every differing key with both values. Returns ``(net, info)`` with
    ``info = {"source", "path", "sha256", "previous": {trained_steps, train_seconds, clips_seen,
    runs}}``, ``previous`` the totals of the chain up to this export (its ``cumulative`` if it has
    one, else its own run's figures, else zeros).
    """
    from rlwg.files import load_safetensors, read_json

    weights, meta_path = resolve_init_weights(init_weights)
    meta = read_json(meta_path)
    if "config" not in meta:
        raise ValueError(f"{meta_path} has no 'config': not a TinyGeometryNet export")
    exported = _config_dict(meta["config"])
    if net is not None:
        wanted = _config_dict({k: tuple(v) if k == "widths" else v for k, v in net.items()})
        diff = {k: (wanted[k], exported.get(k)) for k in wanted if wanted[k] != exported.get(k)}
        if diff:
            raise ValueError(
                f"net config differs from the export {meta_path} in "
                + ", ".join(f"{k} (net {a!r}, export {b!r})" for k, (a, b) in diff.items())
                + ": leave `net` unset to take the export's architecture"
            )
    model = TinyGeometryNet(**meta["config"])
    state = {k: v.float() for k, v in load_safetensors(weights).items()}
    try:
        model.load_state_dict(state)
    except RuntimeError as err:
        raise ValueError(f"{weights} does not match the architecture in {meta_path}: {err}") from err
    cumulative = meta.get("cumulative") or {}
    previous = {k: cumulative.get(k, meta.get(k, 0)) for k in TOTAL_KEYS}
    previous["runs"] = cumulative.get("runs", 1 if "trained_steps" in meta else 0)
    info = {
        "source": str(init_weights),
        "path": str(weights.resolve()),
        "sha256": hashlib.sha256(weights.read_bytes()).hexdigest(),
        "previous": previous,
    }
    return model.train().requires_grad_(True), info


DEPTH_LOSSES = ("l1", "split")


def _check_options(args: dict) -> None:
    """Every option of EvaluatorModule checked at construction, one line per bad one."""
    count = lambda name, low=0: check_number(args[name], low=low, integer=True)  # noqa: E731
    weight = lambda name: check_number(args[name], low=0)  # noqa: E731
    problems = {
        "lr": check_number(args["lr"], low=0, low_open=True),
        "weight_decay": weight("weight_decay"),
        "warmup_steps": count("warmup_steps"),
        "schedule_seconds": check_number(args["schedule_seconds"], low=0, low_open=True, allow_none=True),
        **{name: weight(name) for name in ("w_depth", "w_rot", "w_trans", "w_rel")},
        "depth_loss": check_choice(args["depth_loss"], DEPTH_LOSSES),
        **{name: weight(name) for name in ("w_clip_scale", "w_frame_scale", "w_temporal")},
        "mirror_p": check_number(args["mirror_p"], low=0, high=1),
        **{name: count(name) for name in ("replay_size", "replay_batch", "batch_total", "render_threads")},
        "render_builders": count("render_builders"),
        "render_per_step": count("render_per_step", 1),
        "render_queue": count("render_queue", 1),
        "print_every": count("print_every"),
        "export_name": None
        if isinstance(args["export_name"], str) and args["export_name"]
        else (f"must be a non-empty file name, got {args['export_name']!r}"),
    }
    augment = args["augment"] or {}
    unknown = sorted(set(augment) - {f.name for f in fields(Augment)}) if isinstance(augment, dict) else None
    if unknown is None or unknown:
        problems["augment"] = f"takes the keys {[f.name for f in fields(Augment)]}, got {augment!r}"
    if (args["replay_batch"] or args["batch_total"]) and not args["replay_size"]:
        problems["replay_size"] = "must be > 0 when replay_batch or batch_total asks for replayed clips"
    raise_bad_options("EvaluatorModule", problems)


class EvaluatorModule(L.LightningModule):
    """Trains :class:`TinyGeometryNet` with exact supervision; see the module docstring."""

    def __init__(
        self,
        net: dict | None = None,
        lr: float = 1e-3,
        weight_decay: float = 0.05,
        warmup_steps: int = 300,
        schedule_seconds: float | None = None,
        w_depth: float = 1.0,
        w_rot: float = 20.0,
        w_trans: float = 2.0,
        w_rel: float = 1.0,
        depth_loss: str = "l1",
        w_clip_scale: float = 1.0,
        w_frame_scale: float = 1.0,
        w_temporal: float = 0.0,
        mirror_p: float = 0.5,
        augment: dict | None = None,
        replay_size: int = 0,
        replay_batch: int = 0,
        batch_total: int = 0,
        render_threads: int = 0,
        render_builders: int = 0,
        render_per_step: int = 16,
        render_queue: int = 256,
        export_dir: str | None = None,
        export_name: str = "tiny_geometry",
        print_every: int = 0,
        init_weights: str | None = None,
    ):
        """``depth_loss``: ``"l1"`` (:func:`log_depth_loss`) or ``"split"`` (:func:`depth_loss_terms`:
        ``shape + grad + w_clip_scale * clip_scale + w_frame_scale * frame_scale``); ``w_temporal``
        weighs :func:`temporal_depth_loss`. ``batch_total > 0``: every step trains on exactly that many
        clips, the fresh ones topped up from the replay buffer (else ``replay_batch`` replays are
        added). ``render_threads > 0``: that many :class:`DeviceClipSource` threads render clips on
        the training device (their scenes built by ``render_builders`` forked processes, 0: in the
        threads), at most ``render_per_step`` of them joining each step's fresh clips.

        ``init_weights``: start from exported weights instead of a fresh net, either a shipped name
        (``"tiny_geometry"``: ``rlwg/weights/tiny_geometry.safetensors``) or a path to an exported
        ``.safetensors`` (:func:`load_init_weights`; with ``net`` left at ``None`` the architecture is
        the export's, else it must match it). The export then records ``init_weights`` (source, path,
        sha256, the totals it started from) and ``cumulative`` (``trained_steps``, ``train_seconds``,
        ``clips_seen``, ``runs``: the previous totals plus this run's).
        """
        super().__init__()
        _check_options(locals())
        self.save_hyperparameters()
        self._init_info: dict | None = None
        if init_weights:
            self.net, self._init_info = load_init_weights(init_weights, net)
        else:
            self.net = TinyGeometryNet(
                TinyGeometryConfig(**{k: tuple(v) if k == "widths" else v for k, v in (net or {}).items()})
            )
        self.augment = Augment(**(augment or {}))
        self._replay: dict[str, Tensor] | None = None
        self._replay_fill = 0
        self._start: float | None = None
        self._clips_seen = 0
        self._fresh = {"loader": 0, "device": 0}
        self._source: DeviceClipSource | None = None
        self._history: list[dict] = []

    # ----------------------------------------------------------------- data
    def _remember(self, batch: dict[str, Tensor]) -> None:
        """Write the batch into the device-side ring buffer of ``replay_size`` clips (frames in fp16)."""
        size, B = self.hparams.replay_size, batch["frames"].shape[0]
        if self._replay is None:
            dtypes = {"frames": torch.float16}
            self._replay = {
                k: v.new_empty((size, *v.shape[1:]), dtype=dtypes.get(k, v.dtype)) for k, v in batch.items()
            }
            self._replay_next = 0
        idx = (torch.arange(B, device=self.device) + self._replay_next) % size
        for k, v in batch.items():
            self._replay[k][idx] = v.to(self._replay[k].dtype)
        self._replay_next = (self._replay_next + B) % size
        self._replay_fill = min(self._replay_fill + B, size)

    def _recall(self, B: int) -> dict[str, Tensor]:
        idx = torch.randint(0, self._replay_fill, (B,), device=self.device)
        return {k: v[idx].float() for k, v in self._replay.items()}

    def _jpeg_some(self, frames: Tensor) -> Tensor:
        """JPEG a ``jpeg_p`` fraction of the fresh clips, once, on the CPU (replays reuse the result)."""
        a = self.augment
        pick = (torch.rand(frames.shape[0]) < a.jpeg_p).nonzero().flatten()
        if len(pick) == 0:
            return frames
        q = torch.randint(a.jpeg_quality[0], a.jpeg_quality[1] + 1, (len(pick),))
        pick = pick.to(frames.device)
        return frames.index_copy(0, pick, jpeg(frames[pick], q))

    def corrupt(self, frames: Tensor) -> Tensor:
        """Per-clip random colour jitter, blur and noise (strengths from :class:`Augment`)."""
        a, B, dev = self.augment, frames.shape[0], frames.device
        u = lambda: torch.rand(B, device=dev)
        on = (u() < a.p).float()  # (B,) clips left clean get zero strengths
        frames = colour_jitter(
            frames,
            brightness=on * a.brightness * (2 * u() - 1),
            contrast=1 + on * a.contrast * (2 * u() - 1),
            saturation=1 + on * a.saturation * (2 * u() - 1),
            gamma=1 + on * a.gamma * (2 * u() - 1),
        )
        blur = on * a.blur_sigma * u() * (u() < 0.5)  # (B,) half of the corrupted clips are blurred
        frames = torch.where((blur > 0.05).view(-1, 1, 1, 1, 1), gaussian_blur(frames, blur), frames)
        return gaussian_noise(frames, on * a.noise_sigma * u() * (u() < 0.5))

    # ------------------------------------------------------------- training
    def losses(self, frames: Tensor, depth: Tensor, R: Tensor, t: Tensor) -> dict[str, Tensor]:
        R_hat, t_hat, log_depth, valid_logit = self.net.forward(frames)  # (B,T,3,3), (B,T,3), 2x (B,T,H,W)
        with torch.autocast(frames.device.type, enabled=False):  # pose algebra in fp32, not bf16
            return self._losses(R_hat, t_hat, log_depth, valid_logit, depth, R, t)

    def _losses(self, R_hat, t_hat, log_depth, valid_logit, depth, R, t) -> dict[str, Tensor]:
        Rr_hat, tr_hat = consecutive_relative_poses(R_hat, t_hat)  # (B, T-1, 3, 3), (B, T-1, 3)
        Rr, tr = consecutive_relative_poses(R, t)  # (B, T-1, 3, 3), (B, T-1, 3)
        h = self.hparams
        log_depth = log_depth.float()
        if h.depth_loss == "split":
            terms = depth_loss_terms(log_depth, depth)
            depth_term = (
                terms["shape"] + terms["grad"] + h.w_clip_scale * terms["clip_scale"]
                + h.w_frame_scale * terms["frame_scale"]
            )  # fmt: skip
        else:
            terms, depth_term = {}, log_depth_loss(log_depth, depth)
        out = {
            "depth": depth_term,
            **{f"depth_{k}": v for k, v in terms.items()},
            "sky": F.binary_cross_entropy_with_logits(valid_logit, (depth.isfinite() & (depth > 0)).float()),
            "rot": geodesic_loss(R_hat[:, 1:], R[:, 1:]).mean(),
            "trans": (t_hat[:, 1:] - t[:, 1:]).abs().mean(),
            "rot_rel": geodesic_loss(Rr_hat, Rr).mean(),
            "trans_rel": (tr_hat - tr).abs().mean(),
        }
        out["loss"] = (
            h.w_depth * (out["depth"] + 0.1 * out["sky"])
            + h.w_rot * (out["rot"] + h.w_rel * out["rot_rel"])
            + h.w_trans * (out["trans"] + h.w_rel * out["trans_rel"])
        )
        if h.w_temporal > 0:
            out["temporal"] = temporal_depth_loss(log_depth, depth, R, t, self.net.K_net)
            out["loss"] = out["loss"] + h.w_temporal * out["temporal"]
        return out

    def _source_for(self) -> DeviceClipSource:
        """Start the device renderers on the first step, i.e. after the loader's workers were forked
        (forking a process while other threads run is unsafe)."""
        dm = getattr(self._trainer, "datamodule", None) if self._trainer is not None else None
        regimes = tuple(getattr(dm, "regimes", ("seen", "unseen")))
        num_train = getattr(dm, "num", {}).get("train", SEED_BLOCK // 2)
        # the loader's clips are indices [0, num_train) of each regime; the renderers take the rest
        lo = min(num_train, SEED_BLOCK - 1)
        return DeviceClipSource(
            regimes,
            self.device,
            threads=self.hparams.render_threads,
            builders=self.hparams.render_builders,
            queue_size=self.hparams.render_queue,
            index_range=(lo, SEED_BLOCK),
            options=getattr(dm, "options", None),
            seed=int(torch.initial_seed()) % (1 << 30),
        )

    def _fresh_clips(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """The loader's clips plus whatever the device renderers have ready (never waits for them)."""
        fresh = {k: batch[k].to(self.device).float() for k in CLIP_KEYS}
        self._fresh["loader"] += fresh["frames"].shape[0]
        if self.hparams.render_threads > 0:
            if self._source is None:
                self._source = self._source_for()
            if self._source.error is not None and not getattr(self, "_warned", False):
                self._warned = True
                self.print(
                    f"device clip renderer failed, going on with the loader's clips: {self._source.error!r}"
                )
            extra = self._source.take(self.hparams.render_per_step)
            if extra is not None:
                if extra["frames"].shape[1:] != fresh["frames"].shape[1:]:
                    raise ValueError(
                        f"rendered clips {tuple(extra['frames'].shape[1:])} differ from the loader's "
                        f"{tuple(fresh['frames'].shape[1:])}: give the renderers the data module's options"
                    )
                fresh = {k: torch.cat([fresh[k], extra[k].float()]) for k in CLIP_KEYS}
                self._fresh["device"] += extra["frames"].shape[0]
        return fresh

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        self._schedule()
        fresh = self._fresh_clips(batch)
        with torch.no_grad():
            fresh["frames"] = self._jpeg_some(fresh["frames"])
        parts = [fresh]
        if self.hparams.replay_size > 0:
            self._remember(fresh)
            n_fresh, h = fresh["frames"].shape[0], self.hparams
            n_replay = max(0, h.batch_total - n_fresh) if h.batch_total > 0 else h.replay_batch
            if n_replay > 0:
                parts.append(self._recall(n_replay))
        data = {k: torch.cat([p[k] for p in parts]) for k in fresh}
        flip = torch.rand(data["frames"].shape[0], device=self.device) < self.hparams.mirror_p
        frames, depth, R, t = mirror(data["frames"], data["depth"], data["R"], data["t"], flip)
        with torch.no_grad():
            frames = self.corrupt(frames)
        out = self.losses(frames, depth, R, t)
        self.log_dict({f"train/{k}": v.detach() for k, v in out.items()}, prog_bar=True)
        self._clips_seen += frames.shape[0]
        if self.hparams.print_every and self.global_step % self.hparams.print_every == 0:
            elapsed = time.monotonic() - self._start
            row = {k: round(v.item(), 5) for k, v in out.items()}
            rate = self.global_step / max(elapsed, 1e-6)
            src = self._source
            queued = src.queue.qsize() if src is not None else 0
            self._history.append(
                {"step": int(self.global_step), "seconds": round(elapsed, 1), **row,
                 "fresh_loader": self._fresh["loader"], "fresh_device": self._fresh["device"]}
            )  # fmt: skip
            parts = " ".join(f"{k}={v:.4f}" for k, v in row.items())
            self.print(
                f"step {self.global_step} {elapsed:.0f}s {rate:.2f} it/s fresh "
                f"loader={self._fresh['loader']} device={self._fresh['device']} (queued {queued}) {parts}"
            )
        return out["loss"]

    def validation_step(self, batch: dict[str, Tensor], batch_idx: int, dataloader_idx: int = 0) -> None:
        errors = geometry_errors(self.net(batch["frames"].float()), batch)
        regime = batch["regime"][0] if "regime" in batch else str(dataloader_idx)
        for k, v in errors.items():
            self.log(f"val_{regime}/{k}", v.median() if k.startswith(("rot", "trans")) else v.mean(),
                     add_dataloader_idx=False, batch_size=len(v))  # fmt: skip

    # ------------------------------------------------------- optimisation
    def configure_optimizers(self):
        decay = [p for n, p in self.net.named_parameters() if p.ndim >= 2 and "pos" not in n]
        rest = [p for n, p in self.net.named_parameters() if not (p.ndim >= 2 and "pos" not in n)]
        groups = [
            {"params": decay, "weight_decay": self.hparams.weight_decay},
            {"params": rest, "weight_decay": 0},
        ]
        return torch.optim.AdamW(groups, lr=self.hparams.lr, betas=(0.9, 0.99))

    def _schedule(self) -> None:
        """Linear warm-up, then a cosine to 2% of ``lr`` over wall-clock seconds or over max_steps."""
        h, step = self.hparams, self.global_step
        if self._start is None:
            self._start = time.monotonic()
        if h.schedule_seconds:
            progress = (time.monotonic() - self._start) / h.schedule_seconds
        else:
            progress = step / max(1, self.trainer.estimated_stepping_batches)
        scale = warmup_cosine(step, h.warmup_steps, progress, floor=0.02)
        for group in self.trainer.optimizers[0].param_groups:
            group["lr"] = h.lr * scale
        self.log("train/lr", h.lr * scale)

    def on_fit_start(self) -> None:
        # TF32 for the fp32 parts (pose head, pose algebra), except while clips are rendered on this
        # device: the switch is process-wide, and the renderer's ray algebra must stay exact fp32
        torch.set_float32_matmul_precision("highest" if self.hparams.render_threads > 0 else "high")

    def _close_source(self) -> None:
        if self._source is not None:
            self._source.close()

    def on_train_end(self) -> None:
        self._close_source()

    def teardown(self, stage: str) -> None:
        self._close_source()

    def on_fit_end(self) -> None:
        self._close_source()
        if self.hparams.export_dir and self.trainer.is_global_zero:
            src = self._source
            run = {
                "trained_steps": int(self.global_step),
                "train_seconds": time.monotonic() - (self._start or time.monotonic()),
                "clips_seen": self._clips_seen,
            }
            info = self._init_info
            prev = info["previous"] if info else {**dict.fromkeys(TOTAL_KEYS, 0), "runs": 0}
            extra = {
                **run,
                "init_weights": info,
                "cumulative": {**{k: prev[k] + run[k] for k in TOTAL_KEYS}, "runs": prev["runs"] + 1},
                "fresh_clips": dict(self._fresh),
                "device_render_error": repr(src.error) if src is not None and src.error else None,
                "command": "python -m rlwg.fit --config configs/evaluator.yaml",
                "hparams": {k: v for k, v in self.hparams.items() if k != "net"},
                "history": self._history,
            }
            path = save_pretrained(self.net, self.hparams.export_name, Path(self.hparams.export_dir), extra)
            print(f"exported {path} ({path.stat().st_size / 1e6:.2f} MB)")
