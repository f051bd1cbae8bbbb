"""Navigation trajectories: forward motion with turns, speed changes, and small roll, pitch and height bob.

A trajectory is integrated as a unicycle on the ground (heading ``yaw``, positive = turning right,
towards +x) with periodic body motion on top, and is returned as poses relative to frame 0
(docs/conventions.md) and the ``T - 1`` absolute actions of frames ``1..T-1``.
"""

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from rlwg.data.synthetic.options import RenderOptions
from rlwg.data.synthetic.world_data import WORLD
from rlwg.geometry import actions_to_poses


@dataclass(frozen=True)
class MotionStyle:
    """Distribution of a motion. Ranges ``(lo, hi)`` are sampled uniformly per trajectory."""

    name: str
    speed: tuple[float, float]  # mean forward speed, m/s
    speed_change: float  # relative amplitude of the slow speed change
    turn_rate: tuple[float, float]  # magnitude of the mean yaw rate, rad/s
    p_left: float  # probability that the mean turn is to the left (negative yaw rate)
    weave: tuple[float, float]  # amplitude of a sinusoidal yaw rate (S-curves), rad/s
    weave_freq: tuple[float, float]  # Hz
    camera_height: tuple[float, float]  # metres above the ground
    bob: tuple[float, float]  # vertical bob amplitude, m
    step_freq: tuple[float, float]  # Hz of bob and pitch nod (roll sways at half of it)
    roll: tuple[float, float]  # roll sway amplitude, rad
    pitch: tuple[float, float]  # pitch nod amplitude, rad


def _motion_styles() -> dict[str, MotionStyle]:
    """The motion styles of world.json (each with a ``description``), ranges as tuples."""
    return {
        name: MotionStyle(
            name=name,
            **{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items() if k != "description"},
        )
        for name, fields in WORLD["motion_styles"].items()
    }


MOTION_STYLES = _motion_styles()
ROBOT = MOTION_STYLES["robot"]  # a wheeled robot with a low camera: the seen action distribution
WALK = MOTION_STYLES["walk"]  # a pedestrian with a head-height camera (unseen)


@dataclass(frozen=True)
class Trajectory:
    R: Tensor  # (T, 3, 3) pose of each frame relative to frame 0
    t: Tensor  # (T, 3)
    actions: Tensor  # (T-1, 6) absolute (x, y, z, roll, pitch, yaw) of frames 1..T-1
    camera_height: float  # metres above the ground at frame 0

    @property
    def ground_path(self) -> Tensor:
        """``(T, 2)`` world ``(x, z)`` positions, for keeping scenes clear of the camera."""
        return self.t[:, [0, 2]]


def sample_trajectory(
    style: MotionStyle | str,
    seed: int,
    num_frames: int = RenderOptions.num_frames,
    fps: float = RenderOptions.fps,
    substeps: int = 16,
    speed_scale: tuple[float, float] = (1.0, 1.0),
) -> Trajectory:
    """Draw a trajectory of ``num_frames`` frames at ``fps`` from ``style`` and ``seed``; its speed times a
    factor drawn from ``speed_scale`` (``RenderOptions.speed_scale``; from a stream of its own, so every
    other draw is the same at any ``speed_scale``)."""
    if isinstance(style, str):
        if style not in MOTION_STYLES:
            raise ValueError(f"unknown motion style {style!r}; choose one of {tuple(MOTION_STYLES)}")
        style = MOTION_STYLES[style]
    if num_frames < 2 or fps <= 0:
        raise ValueError(f"need num_frames >= 2 and fps > 0, got num_frames={num_frames}, fps={fps}")
    rng = np.random.default_rng([seed, 7])
    u = lambda r: float(rng.uniform(*r))
    phase = lambda: float(rng.uniform(0, 2 * math.pi))

    # Integrate heading and position finely between frames so turns bend the path, not just the view.
    tau = np.arange((num_frames - 1) * substeps + 1) / (fps * substeps)  # (F,) seconds
    speed = u(style.speed) * (1 + style.speed_change * np.sin(2 * math.pi * u((0.1, 0.4)) * tau + phase()))
    if tuple(speed_scale) != (1.0, 1.0):
        speed = speed * float(np.random.default_rng([seed, 13]).uniform(*speed_scale))
    turn_sign = -1.0 if rng.uniform() < style.p_left else 1.0
    yaw_rate = turn_sign * u(style.turn_rate) + u(style.weave) * np.sin(
        2 * math.pi * u(style.weave_freq) * tau + phase()
    )
    dt = 1.0 / (fps * substeps)
    yaw = np.concatenate([[0.0], np.cumsum(0.5 * (yaw_rate[1:] + yaw_rate[:-1]) * dt)])  # (F,) trapezoid rule
    vx, vz = speed * np.sin(yaw), speed * np.cos(yaw)
    x = np.concatenate([[0.0], np.cumsum(0.5 * (vx[1:] + vx[:-1]) * dt)])
    z = np.concatenate([[0.0], np.cumsum(0.5 * (vz[1:] + vz[:-1]) * dt)])

    # Periodic body motion, zero at frame 0 so that frame 0 is the identity pose.
    f_step = u(style.step_freq)
    osc = lambda amp, freq, ph: amp * (np.sin(2 * math.pi * freq * tau + ph) - math.sin(ph))
    y = -osc(u(style.bob), f_step, phase())  # y points down: a positive bob lifts the camera
    pitch = osc(u(style.pitch), f_step, phase())
    roll = osc(u(style.roll), f_step / 2, phase())

    frames = slice(0, None, substeps)
    actions = np.stack([x, y, z, roll, pitch, yaw], axis=-1)[frames]  # (T, 6), frame 0 all zeros
    actions = torch.tensor(actions, dtype=torch.float32)
    R, t = actions_to_poses(actions)  # (T, 3, 3), (T, 3)
    return Trajectory(R=R, t=t, actions=actions[1:], camera_height=u(style.camera_height))
