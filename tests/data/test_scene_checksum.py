"""The synthetic world is a fixed function of its seed: scenes, renders and trajectories keep their bits.

The scene checksums were recorded from the renderer before the scene families' materials became a
table, the trajectory ones before the motion styles did; a change that moves one random draw, one
material value or one pixel fails here. Intended changes to the
world record new checksums (and say so in the commit: every cached clip and shipped weight was made
from the old world).
"""

import hashlib

import pytest
import torch

from rlwg.data.synthetic import FAMILIES, MOTION_STYLES, Scene, render
from rlwg.data.synthetic.trajectory import sample_trajectory
from rlwg.geometry import actions_to_poses, default_intrinsics

# sha256 over each family's scenes (seeds 0..2: every tensor field, then the scalars) and their renders
CHECKSUMS = {
    "campus": "015cdc069cb573a85a8d3a3ec52f734088e673b819318aa4c3ab4a6917f94766",
    "park": "3057a789d910ffaa2be856a3ee8443cb3c13b2ae0b4651af04863285d4f5b777",
    "industrial": "6ae5a316c28ba1c982dc1ac728e15d332c7aa2a79e04ec919f37b47cdab43465",
    "old_town": "3ea44b62bbaacc40943809716606be3f036a49ceb81230400ab1455ad4de3041",
}
# sha256 over each motion style's trajectories (seeds 0..3, 13 frames at 5 fps)
TRAJECTORY_CHECKSUMS = {
    "robot": "c0b9f275a2197bffe0a0b427d662f714ddcc69a2674c6512951f9b257b9404ee",
    "walk": "d5bbcd3b84573eb158fb2ae113e9df0ee8a514d8a61dfe92806c9a63cd48cb6d",
}
H, W = 24, 32


def family_digest(family: str) -> str:
    digest = hashlib.sha256()
    actions = torch.tensor(
        [[0.0, 0.0, 0.5, 0.0, 0.0, 0.05], [0.1, 0.0, 1.0, 0.0, 0.02, 0.1], [0.2, -0.05, 1.5, 0.03, 0.0, 0.2]]
    )  # (3, 6) a gentle left-forward path
    R, t = actions_to_poses(torch.cat([torch.zeros(1, 6), actions]))  # (4, 3, 3), (4, 3)
    K = default_intrinsics(H, W)  # (3, 3)
    for seed in range(3):
        scene = Scene.sample(seed, family)
        for name, value in sorted(vars(scene).items()):
            if torch.is_tensor(value):
                digest.update(name.encode() + value.contiguous().numpy().tobytes())
            else:
                digest.update(f"{name}={value!r}".encode())
        for world in (scene, scene.reflected()):
            rgb, depth = render(world, R, t, K, H, W)  # (4, 3, H, W), (4, H, W)
            digest.update(rgb.numpy().tobytes() + depth.numpy().tobytes())
    return digest.hexdigest()


@pytest.mark.parametrize("family", FAMILIES)
def test_scene_family_is_bit_identical_to_its_recorded_checksum(family):
    assert family_digest(family) == CHECKSUMS[family]


def trajectory_digest(style: str) -> str:
    digest = hashlib.sha256()
    for seed in range(4):
        trajectory = sample_trajectory(MOTION_STYLES[style], seed, 13, 5.0)
        for name, value in sorted(vars(trajectory).items()):
            data = value.contiguous().numpy().tobytes() if torch.is_tensor(value) else repr(value).encode()
            digest.update(name.encode() + data)
    return digest.hexdigest()


@pytest.mark.parametrize("style", sorted(TRAJECTORY_CHECKSUMS))
def test_motion_style_is_bit_identical_to_its_recorded_checksum(style):
    assert sorted(MOTION_STYLES) == sorted(TRAJECTORY_CHECKSUMS)
    assert trajectory_digest(style) == TRAJECTORY_CHECKSUMS[style]


def test_world_data_has_every_family_and_style_and_nothing_else():
    from rlwg.data.synthetic.scene import _LAYOUTS
    from rlwg.data.synthetic.world_data import WORLD

    assert sorted(WORLD["scene_families"]) == sorted(FAMILIES) == sorted(_LAYOUTS)
    assert sorted(WORLD["motion_styles"]) == sorted(MOTION_STYLES)
    for family, data in WORLD["scene_families"].items():
        names = [m.get("name") for m in data["materials"] if "name" in m]
        assert data["ground"] in names, (
            f"{family}: the ground material {data['ground']!r} is not in its table"
        )
        assert len(names) == len(set(names)), f"{family}: material names repeat: {names}"
