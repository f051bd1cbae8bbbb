"""Training clips of the synthetic world rendered on a device by background threads, beside the loader's."""

from __future__ import annotations

import collections
import contextlib
import multiprocessing
import queue
import random
import threading
from dataclasses import fields

import torch
from torch import Tensor

from rlwg.data.synthetic.options import RenderOptions
from rlwg.data.synthetic.regimes import SEED_BLOCK, build_sequence
from rlwg.data.synthetic.render import render
from rlwg.data.synthetic.scene import Scene

CLIP_KEYS = ("frames", "depth", "R", "t")


def _build_packed(regime: str, split: str, index: int, options: RenderOptions) -> dict:
    """``build_sequence`` in a builder process, returned as NumPy arrays (cheap to pickle)."""
    seq = build_sequence(regime, split, index, options)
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
    renders it with the exact renderer as ``options`` says (default: :class:`RenderOptions`), then queues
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
        options: RenderOptions | None = None,
        seed: int = 0,
    ):
        lo, hi = index_range
        if not 0 <= lo < hi <= SEED_BLOCK or threads < 1 or queue_size < 1:
            raise ValueError(f"need 0 <= lo < hi <= {SEED_BLOCK}, threads >= 1, queue_size >= 1; got "
                             f"{index_range}, {threads}, {queue_size}")  # fmt: skip
        self.regimes, self.split, self.index_range = tuple(regimes), split, (lo, hi)
        self.options = options if options is not None else RenderOptions()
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
        return regime, self.split, index, self.options

    def _run(self, seed: int) -> None:
        o, dev, rng = self.options, self.device, random.Random(seed)
        try:
            if dev.type == "cuda":
                torch.cuda.set_device(dev)
                context = torch.cuda.stream(torch.cuda.Stream(dev, priority=-1))
            else:
                context = contextlib.nullcontext()
            K = o.intrinsics().to(dev)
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
                    frames, depth = render(scene, R, t, K, o.height, o.width, ssaa=o.ssaa)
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
