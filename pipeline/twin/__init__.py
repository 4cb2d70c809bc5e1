"""The digital twin: a synthetic sorghum row with known truth, rendered as real stereo pairs.

No public sorghum stereo data exists, so stalkbot makes its own (issue 2): a field of plants
(:mod:`.field`), the thesis's three cameras (:mod:`.cameras`), ray-cast rendering with texture
and flash lighting (:mod:`.render`, :mod:`.texture`), truth-depth clouds with a stereo noise
model (:mod:`.noise`), OpenCV stereo reconstructions, true poses and drifting odometry
(:mod:`.poses`), all written in the dataset format of :mod:`.dataset`.

Per-point and per-pixel labels are int32: 0 background, 1 ground, 2 leaf, 3 dead (brown,
necrotic) leaf, 4 vine, and 1000 + id for the stalk with truth id ``id``, leaf sheaths that
wrap it included; :func:`stalk_id_from_label` gives -1 where a label is not a stalk.
Named fields (the hard cases of issue 16 alone or mixed) are in :mod:`.variants`. Names are
imported on first use (:mod:`pipeline.lazy`): the renderer loads Open3D.
"""

from pipeline.lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(
    __name__,
    {
        "cameras": ["PROFILES", "CameraProfile"],
        "dataset": ["Calibration", "Manifest", "TwinDataset", "TwinFrame", "load_dataset"],
        "generate": [
            "first_frame_range_m",
            "generate_dataset",
            "regrow_field",
        ],
        "labels": [
            "BACKGROUND",
            "DEAD_LEAF",
            "GROUND",
            "LEAF",
            "STALK_BASE",
            "VINE",
            "stalk_id_from_label",
        ],
        "params": [
            "FieldParams",
            "MotionParams",
            "NoiseParams",
            "OdometryParams",
            "RenderParams",
            "TwinParams",
            "VariationParams",
        ],
        "request": ["TwinRequest"],
        "variants": ["VARIANTS", "variant_params"],
    },
)
