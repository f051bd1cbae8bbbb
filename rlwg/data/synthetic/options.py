"""How the synthetic world is filmed: frame size, clip length and frame rate, field of view, supersampling,
and how fast the camera moves relative to its motion style."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch

from rlwg.geometry import default_intrinsics
from rlwg.options import Options, check_number


@dataclass(frozen=True)
class RenderOptions(Options):
    """The camera and clip of every synthetic sequence: ``height x width`` frames, ``num_frames`` of them
    at ``fps``, a pinhole camera of horizontal field of view ``hfov_deg`` (``intrinsics()``), each pixel
    the mean of ``ssaa x ssaa`` rays. ``speed_scale (lo, hi)``: every clip's forward speed is its motion
    style's times a factor drawn uniformly from ``[lo, hi]`` per clip (from the clip's seed), its turns
    unchanged, so translation varies independently of rotation; ``(1, 1)``, the default, films each style
    as it is (and draws nothing: every clip is the same as without the option).

    Every bad value raises one ``OptionsError`` naming each bad option. The datasets, data modules and
    clip renderers of ``rlwg.data.synthetic`` take their flat keyword arguments through :meth:`of`.
    """

    height: int = 64
    width: int = 64
    num_frames: int = 13  # frame 0 is the context, one action per later frame
    fps: float = 4.0
    hfov_deg: float = 70.0
    ssaa: int = 1
    speed_scale: tuple[float, float] = (1.0, 1.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "speed_scale", _pair(self.speed_scale))  # a config gives a list
        super().__post_init__()

    def problems(self) -> dict[str, str | None]:
        n = check_number
        lo_hi = self.speed_scale
        pair = isinstance(lo_hi, tuple) and len(lo_hi) == 2 and all(n(v) is None for v in lo_hi)
        return {
            **super().problems(),
            "height": n(self.height, low=1, integer=True),
            "width": n(self.width, low=1, integer=True),
            "num_frames": n(self.num_frames, low=2, integer=True),
            "fps": n(self.fps, low=0, low_open=True),
            "hfov_deg": n(self.hfov_deg, low=0, high=180, low_open=True, high_open=True),
            "ssaa": n(self.ssaa, low=1, integer=True),
            "speed_scale": None
            if pair and 0 <= lo_hi[0] <= lo_hi[1]
            else f"must be two finite numbers 0 <= lo <= hi, got {lo_hi!r}",
        }

    @property
    def scales_speed(self) -> bool:
        """Whether ``speed_scale`` changes any clip (anything but ``(1, 1)``)."""
        return tuple(self.speed_scale) != (1.0, 1.0)

    @classmethod
    def of(cls, base: RenderOptions | None = None, **changes) -> RenderOptions:
        """``base`` (default: the defaults) with the fields named in ``changes`` replaced."""
        names = [f.name for f in fields(cls)]
        unknown = sorted(set(changes) - set(names))
        if unknown:
            raise ValueError(f"unknown render options {unknown}; RenderOptions has {names}")
        if base is not None and not isinstance(base, cls):
            raise ValueError(f"render must be a RenderOptions, got {type(base).__name__}")
        return replace(base or cls(), **changes)

    def intrinsics(self) -> torch.Tensor:
        """``(3, 3)`` intrinsics of the camera (``rlwg.geometry.default_intrinsics``)."""
        return default_intrinsics(self.height, self.width, self.hfov_deg)


def _pair(value):
    """A list or tuple of two (as a config gives it) as a tuple; anything else unchanged, for the check."""
    return tuple(value) if isinstance(value, (list, tuple)) else value
