"""The embedded synthetic navigation world: procedural scenes, an exact ray-casting renderer (RGB and
z-depth) filmed as a :class:`RenderOptions` says, navigation trajectories, the seen / counterfactual /
unseen regimes, their data modules and a threaded clip renderer for training on a device."""

from rlwg.data.synthetic.clip_source import DeviceClipSource
from rlwg.data.synthetic.dataset import (
    EVAL_REGIMES,
    EvaluatorDataModule,
    PreloadedSequences,
    SyntheticDataModule,
    SyntheticSequenceDataset,
)
from rlwg.data.synthetic.options import RenderOptions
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
    "DeviceClipSource",
    "EVAL_REGIMES",
    "EvaluatorDataModule",
    "FAMILIES",
    "MOTION_STYLES",
    "REGIMES",
    "ROBOT",
    "SEEN_FAMILIES",
    "UNSEEN_FAMILIES",
    "WALK",
    "MotionStyle",
    "PreloadedSequences",
    "Regime",
    "RenderOptions",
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
