"""The digital twin: a synthetic sorghum row with known truth, rendered as real stereo pairs.

No public sorghum stereo data exists, so stalkbot makes its own (issue 2): a field of plants
(:mod:`.field`), the thesis's three cameras (:mod:`.cameras`), ray-cast rendering with texture
and flash lighting (:mod:`.render`, :mod:`.texture`), truth-depth clouds with a stereo noise
model (:mod:`.noise`), OpenCV stereo reconstructions, true poses and drifting odometry
(:mod:`.poses`), all written in the dataset format of :mod:`.dataset`.

Per-point and per-pixel labels are int32: 0 background, 1 ground, 2 leaf, 3 dead (brown,
necrotic) leaf, 4 vine, and 1000 + id for the stalk with truth id ``id``, leaf sheaths that
wrap it included; :func:`stalk_id_from_label` gives -1 where a label is not a stalk.
"""

from pipeline.twin.cameras import PROFILES, CameraProfile
from pipeline.twin.dataset import Calibration, Manifest, TwinDataset, TwinFrame, load_dataset
from pipeline.twin.field import FieldParams
from pipeline.twin.generate import TwinParams, VariationParams, generate_dataset
from pipeline.twin.labels import (
    BACKGROUND,
    DEAD_LEAF,
    GROUND,
    LEAF,
    STALK_BASE,
    VINE,
    stalk_id_from_label,
)
from pipeline.twin.noise import NoiseParams
from pipeline.twin.poses import MotionParams, OdometryParams
from pipeline.twin.render import RenderParams

__all__ = [
    "BACKGROUND",
    "DEAD_LEAF",
    "GROUND",
    "LEAF",
    "PROFILES",
    "STALK_BASE",
    "VINE",
    "Calibration",
    "CameraProfile",
    "FieldParams",
    "Manifest",
    "MotionParams",
    "NoiseParams",
    "OdometryParams",
    "RenderParams",
    "TwinDataset",
    "TwinFrame",
    "TwinParams",
    "VariationParams",
    "generate_dataset",
    "load_dataset",
    "stalk_id_from_label",
]
