"""The embedded synthetic navigation world: procedural scenes, an exact ray-casting renderer (RGB and
z-depth), navigation trajectories, the seen / counterfactual / unseen regimes and their data module."""

from rlwg.data.synthetic.dataset import (
    EVAL_REGIMES,
    PreloadedSequences,
    SyntheticDataModule,
    SyntheticSequenceDataset,
)
from rlwg.data.synthetic.regimes import (
    REGIMES,
    Regime,
    SequenceSpec,
    build_sequence,
    get_regime,
    sample_sequence,
    scene_seed,
)
from rlwg.data.synthetic.render import render
from rlwg.data.synthetic.scene import FAMILIES, SEEN_FAMILIES, UNSEEN_FAMILIES, Scene
from rlwg.data.synthetic.trajectory import (
    MOTION_STYLES,
    ROBOT,
    WALK,
    MotionStyle,
    Trajectory,
    sample_trajectory,
)
from rlwg.geometry import default_intrinsics

__all__ = [
    "PreloadedSequences",
    "EVAL_REGIMES",
    "FAMILIES",
    "MOTION_STYLES",
    "REGIMES",
    "ROBOT",
    "SEEN_FAMILIES",
    "UNSEEN_FAMILIES",
    "WALK",
    "MotionStyle",
    "Regime",
    "Scene",
    "SequenceSpec",
    "SyntheticDataModule",
    "SyntheticSequenceDataset",
    "Trajectory",
    "build_sequence",
    "default_intrinsics",
    "get_regime",
    "render",
    "sample_sequence",
    "sample_trajectory",
    "scene_seed",
]
