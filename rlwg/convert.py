"""``python -m rlwg.convert {coda,scand,video} ... --out DIR``: a downloaded dataset -> sequence folders.

::

    python -m rlwg.convert coda ROOT --sequence N --out DIR
    python -m rlwg.convert scand BAG --out DIR [--intrinsics FX FY CX CY]
    python -m rlwg.convert video VIDEO TRAJECTORY --intrinsics FX FY CX CY --out DIR

each with ``--fps F``, ``--size H W``, ``--max-sequences N --seed S``. ``DIR`` then holds one sequence
folder per 13-frame window (``SequenceFolderDataset(DIR)`` reads them, ``split`` in each meta.json)
and ``manifest.json``. Several recordings may go into one ``DIR``; a stopped conversion rerun with
the same options and inputs continues where it stopped (and writes a damaged sequence again), a rerun
with other options or inputs is refused.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import fields
from pathlib import Path

from rlwg.data.convert.common import ConversionError, Options, convert_recording
from rlwg.files import read_json
from rlwg.models.pretrained import WEIGHTS_DIR
from rlwg.usage import ArgumentParser, UsageError, run_program


def frame_multiple() -> int:
    """What the sides of a frame must be a multiple of for the shipped world model (``sft_default``): its
    patch size times its autoencoder's spatial compression."""
    kwargs = read_json(WEIGHTS_DIR / "sft_default.json")["model_kwargs"]
    return int(kwargs["patch_size"]) * int(kwargs.get("spatial_compression", 1))


def check_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """The options every converter shares, refused by name before any file is read."""

    def refuse(message: str) -> None:
        raise UsageError(f"{message} (`{parser.prog} {args.source} --help` lists the arguments)")

    height, width = args.size
    multiple = frame_multiple()
    if height < 1 or width < 1 or height % multiple or width % multiple:
        refuse(
            f"argument --size: {height} {width} cannot be read by the world model, which cuts frames into "
            f"{multiple} x {multiple} patches: H and W must be positive multiples of {multiple} (the "
            "shipped models read --size 64 64)"
        )
    if args.fps is not None and not args.fps > 0:
        refuse(f"argument --fps: must be > 0, got {args.fps}")
    if args.num_frames < 2:
        refuse(
            f"argument --num-frames: must be >= 2 (a context frame and one to predict), got {args.num_frames}"
        )
    for flag, value in (
        ("--max-sequences", args.max_sequences),
        ("--max-eval-sequences", args.max_eval_sequences),
    ):
        if value is not None and value < 0:
            refuse(f"argument {flag}: must be >= 0, got {value}")
    if not 0 <= args.eval_fraction < 1:
        refuse(f"argument --eval-fraction: must lie in [0, 1), got {args.eval_fraction}")


def _common(p: argparse.ArgumentParser) -> None:
    """The flags of :class:`Options`, one per field (``dest`` the field's name), with its defaults."""
    o = Options()
    p.add_argument("--out", type=Path, required=True, help="folder of sequence folders (created)")
    p.add_argument("--fps", type=float, default=o.fps, help="target frame rate (default: the source's)")
    p.add_argument("--size", type=int, nargs=2, default=o.size, metavar=("H", "W"),
                   help="output resolution: scaled to cover, centre-cropped, K updated")  # fmt: skip
    p.add_argument("--num-frames", type=int, default=o.num_frames, help="frames per window")
    p.add_argument("--max-sequences", type=int, default=o.max_sequences,
                   help="cap on training windows (seeded draw)")  # fmt: skip
    p.add_argument("--max-eval-sequences", type=int, default=o.max_eval_sequences,
                   help="cap on evaluation windows")  # fmt: skip
    p.add_argument("--eval-fraction", type=float, default=o.eval_fraction,
                   help="the last fraction of the recording (in time) that is the eval split")  # fmt: skip
    p.add_argument("--seed", type=int, default=o.seed)
    p.add_argument("--frames", dest="frames_format", choices=("png", "npz", "mp4"), default=o.frames_format,
                   help="frame storage")  # fmt: skip
    p.add_argument("--no-progress", action="store_true")


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="python -m rlwg.convert", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="source", required=True)
    coda = sub.add_parser("coda", help="UT Campus Object Dataset: one sequence of a CODa download")
    coda.add_argument(
        "root", type=Path, help="the CODa folder (2d_rect/, poses/, calibrations/, timestamps/)"
    )
    coda.add_argument("--sequence", required=True, help="sequence number")
    coda.add_argument("--camera", choices=("cam0", "cam1"), default="cam0")
    coda.add_argument("--poses", choices=("auto", "dense", "dense_global"), default="auto")
    coda.add_argument("--tolerance", type=float, default=0.05, help="frame-pose time tolerance (s)")
    scand = sub.add_parser("scand", help="SCAND: one ROS1 bag (Jackal or Spot)")
    scand.add_argument("bag", type=Path)
    scand.add_argument("--intrinsics", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"), default=None,
                       help="pixels; overrides camera_info, needed without it")  # fmt: skip
    scand.add_argument("--image-topic", default=None)
    scand.add_argument("--odom-topic", default=None)
    scand.add_argument("--info-topic", default=None)
    scand.add_argument("--tolerance", type=float, default=0.05, help="image-odometry time tolerance (s)")
    video = sub.add_parser("video", help="any video with a TUM trajectory (ts tx ty tz qx qy qz qw)")
    video.add_argument("video", type=Path)
    video.add_argument("trajectory", type=Path)
    video.add_argument("--intrinsics", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"), required=True)
    video.add_argument("--video-fps", type=float, default=None, help="override the container's frame rate")
    video.add_argument("--time-offset", type=float, default=0.0, help="time of the video's first frame (s)")
    video.add_argument("--trajectory-time", choices=("seconds", "frames"), default="seconds",
                       help="what the TUM timestamps count")  # fmt: skip
    video.add_argument("--tolerance", type=float, default=None, help="default: half a frame period")
    for s in (coda, scand, video):
        _common(s)
    return p


def main(argv: Sequence[str] | None = None) -> Path:
    parser = build_parser()
    args = parser.parse_args(argv)
    check_arguments(parser, args)
    try:
        options = Options(**{f.name: getattr(args, f.name) for f in fields(Options)})
        if args.source == "coda":
            from rlwg.data.convert import coda

            rec = coda.load(
                args.root, args.sequence, camera=args.camera, poses=args.poses, tolerance=args.tolerance
            )
        elif args.source == "scand":
            from rlwg.data.convert import scand

            rec = scand.load(
                args.bag,
                intrinsics_px=args.intrinsics,
                image_topic=args.image_topic,
                odom_topic=args.odom_topic,
                info_topic=args.info_topic,
                tolerance=args.tolerance,
            )
        else:
            from rlwg.data.convert import video

            rec = video.load(
                args.video,
                args.trajectory,
                tuple(args.intrinsics),
                fps=args.video_fps,
                time_offset=args.time_offset,
                trajectory_time=args.trajectory_time,
                tolerance=args.tolerance,
            )
        manifest = convert_recording(
            rec, args.out, options, progress=not args.no_progress, log=lambda m: print(m, file=sys.stderr)
        )
    except (ConversionError, ValueError) as err:
        raise UsageError(f"{args.source}: {err}") from err
    except OSError as err:  # an --out that cannot be written (read-only, full, not a folder)
        raise UsageError(f"{args.source}: {err.strerror}: {err.filename}") from err
    print(f"[rlwg.convert] manifest: {manifest}", file=sys.stderr)
    return manifest


if __name__ == "__main__":
    run_program(main, "rlwg.convert")
