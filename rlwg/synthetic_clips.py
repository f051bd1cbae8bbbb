"""Look at the synthetic world: ``python -m rlwg.synthetic_clips --regime seen --out clip.gif``.

Writes, for a few sequences of a regime: an animated GIF of the frames beside their depth maps
(``--out``, if it ends in ``.gif``), PNG strips of all frames and depths (``<stem>_strip.png``) and a
top-down plot of each scene's footprints with the camera trajectory (``<stem>_topdown.png``).
"""

import argparse
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import imageio.v2 as imageio  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from rlwg.data.synthetic.options import RenderOptions  # noqa: E402
from rlwg.data.synthetic.regimes import REGIMES, SPLITS, build_sequence, sample_sequence, scene_seed  # noqa: E402
from rlwg.data.synthetic.scene import Scene  # noqa: E402


def depth_to_rgb(depth: torch.Tensor, max_depth: float = 30.0) -> np.ndarray:
    """``(..., H, W)`` z-depth -> ``(..., H, W, 3)`` uint8 (turbo on inverse depth; sky and invalid black)."""
    d = depth.numpy()
    valid = np.isfinite(d) & (d > 0)
    inv = np.where(valid, 1.0 / np.clip(d, 0.3, max_depth), 0.0)
    x = (inv - 1.0 / max_depth) / (1.0 / 0.3 - 1.0 / max_depth)
    rgb = plt.get_cmap("turbo")(np.clip(x, 0, 1) ** 0.5)[..., :3]
    return (np.where(valid[..., None], rgb, 0.0) * 255).astype(np.uint8)


def frames_to_uint8(frames: torch.Tensor) -> np.ndarray:
    """``(T, 3, H, W)`` in [0, 1] -> ``(T, H, W, 3)`` uint8."""
    return (frames.permute(0, 2, 3, 1).clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)


def plot_topdown(ax, scene: Scene, sample: dict) -> None:
    """Footprints of the scene (world x right, z forward) and the camera path with headings."""
    c, s = math.cos(scene.layout_yaw), math.sin(scene.layout_yaw)
    to_world = lambda x, z: (c * x + s * z, -s * x + c * z)  # layout -> world, R_y(yaw) in the ground plane
    for (cx, _, cz), (hx, _, hz) in zip(scene.box_center.tolist(), scene.box_half.tolist()):
        corners = [(cx - hx, cz - hz), (cx + hx, cz - hz), (cx + hx, cz + hz), (cx - hx, cz + hz)]
        ax.fill(*zip(*[to_world(*p) for p in corners]), color="tab:brown", alpha=0.5, lw=0)
    for (cx, _, cz), r in zip(scene.cyl_center.tolist(), scene.cyl_radius.tolist()):
        ax.add_patch(plt.Circle(to_world(cx, cz), r, color="k", alpha=0.7))
    for (cx, _, cz), r in zip(scene.sph_center.tolist(), scene.sph_radius.tolist()):
        ax.add_patch(plt.Circle(to_world(cx, cz), r, color="tab:green", alpha=0.35))
    t, R = sample["t"].numpy(), sample["R"].numpy()
    ax.plot(t[:, 0], t[:, 2], "-o", color="tab:red", ms=2.5, lw=1.2)
    fwd = R[:, :, 2]  # camera z axis in frame-0 coordinates
    ax.quiver(t[:, 0], t[:, 2], fwd[:, 0], fwd[:, 2], color="tab:red", scale=12, width=0.006)
    ax.set_xlim(-12, 12)
    ax.set_ylim(-3, 21)
    ax.set_aspect("equal")
    ax.set_title(f"{sample['regime']} #{sample['index']} ({scene.family})", fontsize=8)
    ax.set_xlabel("x (m, right)", fontsize=7)
    ax.set_ylabel("z (m, forward)", fontsize=7)
    ax.tick_params(labelsize=6)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m rlwg.synthetic_clips", description=__doc__.splitlines()[0])
    p.add_argument("--regime", default="seen", choices=tuple(REGIMES))
    p.add_argument("--split", default="eval", choices=SPLITS)
    p.add_argument("--out", default="clip.gif", help="a .gif (animation + PNGs) or a .png (strips + plot)")
    p.add_argument("--num", type=int, default=3, help="how many sequences")
    p.add_argument("--start", type=int, default=0, help="index of the first sequence")
    d = RenderOptions()
    p.add_argument("--height", type=int, default=d.height)
    p.add_argument("--width", type=int, default=d.width)
    p.add_argument("--num-frames", type=int, default=d.num_frames)
    p.add_argument("--fps", type=float, default=d.fps)
    p.add_argument("--ssaa", type=int, default=d.ssaa)
    p.add_argument("--scale", type=int, default=3, help="nearest-neighbour upscaling of the pictures")
    args = p.parse_args(argv)
    out = Path(args.out)
    if out.suffix.lower() not in (".gif", ".png"):
        p.error(f"--out must end in .gif or .png, got {out}")
    out.parent.mkdir(parents=True, exist_ok=True)

    try:
        options = RenderOptions(
            height=args.height, width=args.width, num_frames=args.num_frames, fps=args.fps, ssaa=args.ssaa
        )
    except ValueError as err:
        p.error(str(err))
    samples = [
        sample_sequence(args.regime, args.split, i, options) for i in range(args.start, args.start + args.num)
    ]
    up = lambda img: img.repeat(args.scale, axis=-3).repeat(args.scale, axis=-2)
    rgb = [up(frames_to_uint8(s["frames"])) for s in samples]  # (T, H', W', 3) each
    dep = [up(depth_to_rgb(s["depth"])) for s in samples]
    gap = lambda a: np.full_like(a[..., :2, :], 255)

    rows = []
    for r, d in zip(rgb, dep):
        rows.append(np.concatenate([np.concatenate([f, gap(f)], 1) for f in r], 1))
        rows.append(np.concatenate([np.concatenate([f, gap(f)], 1) for f in d], 1))
        rows.append(np.full_like(rows[-1][:4], 255))
    strip_path = out.with_name(out.stem + "_strip.png")
    imageio.imwrite(strip_path, np.concatenate(rows, 0))

    if out.suffix.lower() == ".gif":
        movie = [
            np.concatenate([np.concatenate([r[k], gap(r[k]), d[k]], 1) for r, d in zip(rgb, dep)], 0)
            for k in range(args.num_frames)
        ]
        imageio.mimsave(out, movie, duration=1000.0 / args.fps, loop=0)

    fig, axes = plt.subplots(1, args.num, figsize=(3.2 * args.num, 3.4), squeeze=False)
    for ax, sample in zip(axes[0], samples):
        scene = build_sequence(args.regime, args.split, sample["index"], options).scene
        plot_topdown(ax, scene, sample)
    fig.tight_layout()
    top_path = out.with_name(out.stem + "_topdown.png")
    fig.savefig(top_path, dpi=110)
    plt.close(fig)
    seeds = [scene_seed(args.regime, args.split, i) for i in range(args.start, args.start + args.num)]
    print(
        f"wrote {strip_path}, {top_path}"
        + (f", {out}" if out.suffix.lower() == ".gif" else "")
        + f" (scene seeds {seeds})"
    )


if __name__ == "__main__":
    main()
