"""Procedural navigation scenes: a ground plane, boxes (buildings, walls, crates), vertical cylinders
(poles, trunks), spheres (canopies, bushes) and a sky, drawn from a seed and a scene family.

Coordinates. The world frame is camera 0's (OpenCV: x right, y down, z forward); the ground is the
plane ``y = ground_y`` (the camera height). Primitives live in a *layout frame*, the world turned by
``layout_yaw`` about y, so a street grid need not line up with the first camera. ``reflected()``
mirrors the scene across the world plane ``x = 0``: in the layout frame that negates every x and the
yaw, and ``mirror = -1`` tells the textures to read their texels at the mirrored point, so the
reflected scene is the exact mirror image (geometry, textures and light).
"""

import math
from dataclasses import dataclass, fields, replace

import numpy as np
import torch
from torch import Tensor

from rlwg.data.synthetic.textures import NUM_FIELDS, material
from rlwg.data.synthetic.world_data import WORLD

SEEN_FAMILIES = ("campus", "park")
UNSEEN_FAMILIES = ("industrial", "old_town")
FAMILIES = SEEN_FAMILIES + UNSEEN_FAMILIES


@dataclass(frozen=True)
class Scene:
    """A scene as plain tensors (float32 unless noted); see the module docstring for the frames."""

    family: str
    seed: int
    ground_y: float  # ground plane y (metres below camera 0)
    layout_yaw: float  # radians, layout frame = world turned by this about y
    mirror: float  # +1, or -1 for a reflected scene
    box_center: Tensor  # (M, 3) layout frame
    box_half: Tensor  # (M, 3) half extents
    box_mat: Tensor  # (M,) int64 material index
    cyl_center: Tensor  # (C, 3) layout frame (y ignored: cylinders stand on the ground)
    cyl_radius: Tensor  # (C,)
    cyl_top: Tensor  # (C,) y of the top (smaller y = higher)
    cyl_mat: Tensor  # (C,) int64
    sph_center: Tensor  # (S, 3)
    sph_radius: Tensor  # (S,)
    sph_mat: Tensor  # (S,) int64
    ground_mat: int
    materials: Tensor  # (NM, NUM_FIELDS), see textures.MATERIAL_FIELDS
    light: Tensor  # (3,) unit vector towards the sun, layout frame
    sun: Tensor  # (3,) sun colour
    ambient: Tensor  # (3,) sky light colour
    sky_zenith: Tensor  # (3,)
    sky_horizon: Tensor  # (3,) also the fog colour
    clouds: float  # cloud cover in [0, 1]
    fog_density: float  # 1 / metres

    @property
    def num_primitives(self) -> int:
        return 1 + len(self.box_mat) + len(self.cyl_mat) + len(self.sph_mat)

    def reflected(self) -> "Scene":
        """The mirror image across the world plane ``x = 0`` (the camera-0 plane)."""
        sx = torch.tensor([-1.0, 1.0, 1.0])
        return replace(
            self,
            layout_yaw=-self.layout_yaw,
            mirror=-self.mirror,
            box_center=self.box_center * sx.to(self.box_center),
            cyl_center=self.cyl_center * sx.to(self.cyl_center),
            sph_center=self.sph_center * sx.to(self.sph_center),
            light=self.light * sx.to(self.light),
        )

    def to(self, device) -> "Scene":
        return replace(
            self,
            **{
                f.name: getattr(self, f.name).to(device)
                for f in fields(self)
                if isinstance(getattr(self, f.name), Tensor)
            },
        )

    @staticmethod
    def sample(
        seed: int,
        family: str = "campus",
        *,
        camera_height: float = 1.0,
        keep_clear: Tensor | None = None,
        clearance: float = 0.9,
    ) -> "Scene":
        """Draw a scene of ``family`` from ``seed``.

        ``keep_clear (P, 2)``: world ``(x, z)`` points the camera passes (a trajectory); primitives whose
        footprint comes within ``clearance`` metres of one are dropped, so no camera flies through a wall.
        """
        if family not in FAMILIES:
            raise ValueError(f"unknown scene family {family!r}; choose one of {FAMILIES}")
        if camera_height <= 0.05:
            raise ValueError(f"camera_height must be > 0.05 m above the ground, got {camera_height}")
        rng = np.random.default_rng([seed, FAMILIES.index(family)])
        builder = _Builder(rng, camera_height)
        _build_family(builder, family)
        return builder.finish(family, seed, keep_clear, clearance)


class _Builder:
    """Accumulates primitives and materials in the layout frame while a family recipe runs."""

    def __init__(self, rng: np.random.Generator, camera_height: float):
        self.rng, self.h = rng, camera_height
        self.materials: list[list[float]] = []
        self.boxes: list[tuple] = []
        self.cyls: list[tuple] = []
        self.sphs: list[tuple] = []
        self.layout_yaw = float(rng.uniform(-0.6, 0.6))
        self.env: dict = {}

    def jitter(self, colour, amount=0.06):
        return tuple(float(np.clip(c + self.rng.uniform(-amount, amount), 0.0, 1.0)) for c in colour)

    def add_material(self, *args, **kwargs) -> int:
        self.materials.append(material(*args, **kwargs))
        return len(self.materials) - 1

    def box(self, x, z, width, depth, height, mat, lift=0.0):
        """A box standing on the ground (or ``lift`` metres above it), footprint ``width x depth``."""
        top = self.h - lift - height
        self.boxes.append(((x, (top + self.h - lift) / 2, z), (width / 2, height / 2, depth / 2), mat))

    def tree(self, x, z, trunk_mat, leaf_mat, scale=1.0):
        r_trunk = 0.12 + 0.1 * scale
        canopy_r = float(self.rng.uniform(0.9, 1.6)) * scale
        canopy_y = self.h - float(self.rng.uniform(2.6, 3.6)) * scale - canopy_r * 0.6
        self.cyls.append(((x, 0.0, z), r_trunk, canopy_y, trunk_mat, canopy_r))
        self.sphs.append(((x, canopy_y, z), canopy_r, leaf_mat))

    def pole(self, x, z, radius, height, mat):
        self.cyls.append(((x, 0.0, z), radius, self.h - height, mat, radius))

    def street(self, side_x: tuple[float, float], z_range: tuple[float, float], facade_mats, gap=0.35):
        """Building fronts along both sides of a street, with random gaps."""
        for side in (-1, 1):
            z = z_range[0]
            while z < z_range[1]:
                width = float(self.rng.uniform(4.0, 10.0))
                if self.rng.uniform() > gap:
                    depth = float(self.rng.uniform(4.0, 8.0))
                    x = side * (float(self.rng.uniform(*side_x)) + depth / 2)
                    height = float(self.rng.uniform(4.0, 12.0))
                    self.box(x, z + width / 2, depth, width, height, int(self.rng.choice(facade_mats)))
                z += width + float(self.rng.uniform(0.0, 2.0))

    def scatter(self, n, x_range, z_range, fn):
        for _ in range(n):
            x = float(self.rng.uniform(*x_range)) * (1 if self.rng.uniform() < 0.5 else -1)
            fn(x, float(self.rng.uniform(*z_range)))

    def finish(self, family, seed, keep_clear, clearance) -> Scene:
        boxes, cyls, sphs = self.boxes, self.cyls, self.sphs
        if keep_clear is not None:
            pts = _to_layout_xz(torch.as_tensor(keep_clear, dtype=torch.float64), self.layout_yaw).numpy()
            if pts.ndim != 2 or pts.shape[1] != 2:
                raise ValueError(
                    f"keep_clear must be (P, 2) world (x, z) points, got shape {tuple(pts.shape)}"
                )
            boxes = [b for b in boxes if not _box_near(b, pts, clearance)]
            # a tree is kept or dropped with its canopy, so trunks never stand alone
            keep = [not _disc_near(c[0], max(c[1], c[4]), pts, clearance) for c in cyls]
            sphs = [s for s in sphs if not _disc_near(s[0], s[1], pts, clearance)]
            cyls = [c for c, k in zip(cyls, keep) if k]
        f32 = dict(dtype=torch.float32)
        env = self.env
        sun_elev, sun_az = env["sun_elevation"], float(self.rng.uniform(-math.pi, math.pi))
        light = torch.tensor(
            [
                math.cos(sun_elev) * math.sin(sun_az),
                -math.sin(sun_elev),
                math.cos(sun_elev) * math.cos(sun_az),
            ],
            **f32,
        )
        return Scene(
            family=family,
            seed=int(seed),
            ground_y=float(self.h),
            layout_yaw=self.layout_yaw,
            mirror=1.0,
            box_center=torch.tensor([b[0] for b in boxes], **f32).reshape(-1, 3),
            box_half=torch.tensor([b[1] for b in boxes], **f32).reshape(-1, 3),
            box_mat=torch.tensor([b[2] for b in boxes], dtype=torch.int64),
            cyl_center=torch.tensor([c[0] for c in cyls], **f32).reshape(-1, 3),
            cyl_radius=torch.tensor([c[1] for c in cyls], **f32),
            cyl_top=torch.tensor([c[2] for c in cyls], **f32),
            cyl_mat=torch.tensor([c[3] for c in cyls], dtype=torch.int64),
            sph_center=torch.tensor([s[0] for s in sphs], **f32).reshape(-1, 3),
            sph_radius=torch.tensor([s[1] for s in sphs], **f32),
            sph_mat=torch.tensor([s[2] for s in sphs], dtype=torch.int64),
            ground_mat=env["ground_mat"],
            materials=torch.tensor(self.materials, **f32).reshape(-1, NUM_FIELDS),
            light=light,
            sun=torch.tensor(env["sun"], **f32),
            ambient=torch.tensor(env["ambient"], **f32),
            sky_zenith=torch.tensor(env["zenith"], **f32),
            sky_horizon=torch.tensor(env["horizon"], **f32),
            clouds=float(env["clouds"]),
            fog_density=float(env["fog"]),
        )


def _to_layout_xz(xz: Tensor, yaw: float) -> Tensor:
    """World ``(x, z)`` -> layout ``(x, z)``: ``R_y(yaw)^T`` applied in the ground plane."""
    c, s = math.cos(yaw), math.sin(yaw)
    x, z = xz[..., 0], xz[..., 1]
    return torch.stack([c * x - s * z, s * x + c * z], dim=-1)


def _box_near(box, pts: np.ndarray, clearance: float) -> bool:
    (cx, _, cz), (hx, _, hz), _ = box
    dx = np.maximum(np.abs(pts[:, 0] - cx) - hx, 0.0)
    dz = np.maximum(np.abs(pts[:, 1] - cz) - hz, 0.0)
    return bool((np.hypot(dx, dz) < clearance).any())


def _disc_near(center, radius, pts: np.ndarray, clearance: float) -> bool:
    return bool((np.hypot(pts[:, 0] - center[0], pts[:, 1] - center[2]) < radius + clearance).any())


# ---------------------------------------------------------------------------------------------
# Families. Seen: campus, park (training). Unseen: industrial, old_town (held out: other layouts,
# palettes and textures). Each family's sky and materials are data (world.json); its layout, the
# part that places primitives, is a function below.
# ---------------------------------------------------------------------------------------------

_FAMILY_DATA = WORLD["scene_families"]


def _sky(b: _Builder, sky: dict) -> None:
    """The family's light and sky, the zenith and horizon colours jittered per scene."""
    b.env.update(
        zenith=b.jitter(sky["zenith"], sky["zenith_jitter"]),
        horizon=b.jitter(sky["horizon"], sky["horizon_jitter"]),
        sun=tuple(sky["sun"]),
        ambient=tuple(sky["ambient"]),
        sun_elevation=float(b.rng.uniform(*sky["sun_elevation"])),
        clouds=float(b.rng.uniform(*sky["clouds"])),
        fog=sky["fog"],
    )


def _materials(b: _Builder, rows: list[dict]) -> dict[str, int | list[int]]:
    """Add the family's materials in table order: ``{name: index}``, ``{group: [indices]}`` for groups.

    A row's base and accent colours are jittered per scene unless it is ``fixed``; ``accent_scale``
    derives the accent from the base (``min(1, scale * base)``)."""
    found: dict[str, int | list[int]] = {}
    for row in rows:
        base = row["base"]
        accent = row["accent"] if "accent" in row else tuple(min(1.0, row["accent_scale"] * c) for c in base)
        if not row.get("fixed", False):
            base, accent = b.jitter(base), b.jitter(accent)
        options = {k: row[k] for k in ("cell", "line", "freq", "jitter", "grain") if k in row}
        index = b.add_material(base, accent, row["line_colour"], row["pattern"], **options)
        if "group" in row:
            found.setdefault(row["group"], []).append(index)
        else:
            found[row["name"]] = index
    return found


def _campus(b: _Builder, m: dict) -> None:
    b.street((3.5, 7.0), (-6.0, 40.0), [m["facade_red"], m["facade_stone"], m["brick"]])
    b.box(float(b.rng.uniform(-4, 4)), float(b.rng.uniform(28, 40)), 14.0, 6.0, 10.0, m["facade_stone"])
    b.scatter(5, (1.2, 3.5), (2.0, 25.0), lambda x, z: b.tree(x, z, m["bark"], m["leaves"]))
    b.scatter(
        4,
        (0.8, 3.5),
        (1.5, 22.0),
        lambda x, z: b.box(x, z, *b.rng.uniform((0.6, 0.6, 0.4), (2.5, 1.5, 1.1)), m["brick"]),
    )
    b.scatter(2, (0.5, 3.0), (3.0, 20.0), lambda x, z: b.box(x, z, 1.0, 1.0, 0.6, m["planter"]))


def _park(b: _Builder, m: dict) -> None:
    b.scatter(
        10,
        (1.0, 9.0),
        (0.0, 30.0),
        lambda x, z: b.tree(x, z, m["bark"], m["leaves"], float(b.rng.uniform(0.8, 1.4))),
    )
    b.scatter(
        4,
        (1.5, 6.0),
        (1.0, 20.0),
        lambda x, z: b.box(x, z, *b.rng.uniform((1.0, 0.6, 0.6), (4.0, 1.2, 1.4)), m["hedge"]),
    )
    b.scatter(3, (1.0, 4.0), (1.5, 15.0), lambda x, z: b.box(x, z, 1.6, 0.5, 0.45, m["bench"]))
    b.scatter(4, (1.0, 5.0), (1.0, 25.0), lambda x, z: b.pole(x, z, 0.07, 3.5, m["lamp"]))
    b.box(float(b.rng.uniform(-6, 6)), float(b.rng.uniform(25, 35)), 30.0, 1.0, 3.0, m["wall"])


def _industrial(b: _Builder, m: dict) -> None:
    # warehouses far to both sides, rows of containers, and pillars of an overhead structure
    b.street((6.0, 10.0), (-5.0, 45.0), [m["metal"]], gap=0.15)
    for _ in range(6):
        side = 1 if b.rng.uniform() < 0.5 else -1
        x, z, stacked = (
            side * float(b.rng.uniform(1.8, 5.5)),
            float(b.rng.uniform(2.0, 30.0)),
            b.rng.uniform() < 0.4,
        )
        for level in range(2 if stacked else 1):
            b.box(x, z, 2.4, 6.0, 2.6, int(b.rng.choice(m["container"])), lift=2.6 * level)
    for z in np.arange(float(b.rng.uniform(2.0, 5.0)), 32.0, float(b.rng.uniform(5.0, 8.0))):
        for side in (-1, 1):
            x = side * float(b.rng.uniform(1.6, 2.6))
            b.pole(x, float(z), float(b.rng.uniform(0.25, 0.45)), 6.0, m["concrete"])


def _old_town(b: _Builder, m: dict) -> None:
    # a narrow street that opens on a plaza with a fountain-like block, palms and stone walls
    b.street((2.5, 4.5), (-4.0, 14.0), m["plaster"], gap=0.1)
    b.street((9.0, 13.0), (14.0, 40.0), m["plaster"], gap=0.2)
    b.box(float(b.rng.uniform(-2, 2)), float(b.rng.uniform(20, 26)), 3.0, 3.0, 1.2, m["stone"])
    b.scatter(4, (4.0, 8.0), (15.0, 30.0), lambda x, z: b.pole(x, z, 0.18, 5.0, m["palm"]))
    b.scatter(4, (1.2, 2.2), (1.0, 12.0), lambda x, z: b.sphs.append(((x, b.h - 0.35, z), 0.45, m["bush"])))
    b.scatter(
        3,
        (1.0, 2.0),
        (2.0, 14.0),
        lambda x, z: b.box(x, z, 0.5, 0.5, float(b.rng.uniform(0.5, 1.0)), m["stone"]),
    )


_LAYOUTS = {"campus": _campus, "park": _park, "industrial": _industrial, "old_town": _old_town}


def _build_family(b: _Builder, family: str) -> None:
    """Sky, then materials, then layout: the order the family's random draws are taken in."""
    data = _FAMILY_DATA[family]
    _sky(b, data["sky"])
    materials = _materials(b, data["materials"])
    b.env["ground_mat"] = materials[data["ground"]]
    _LAYOUTS[family](b, materials)
