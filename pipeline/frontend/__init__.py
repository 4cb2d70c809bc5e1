"""The front end shared by the three pipelines (thesis 5.2, 6.1.2, 7.3): stereo images to a
levelled, stitched, coloured cloud.

Calibration and rectification (:mod:`.calibration`), stereo matching and reprojection
(:mod:`.stereo`), filters (:mod:`.filters`), per-point normals (:mod:`.normals`), stitching by
ICP (:mod:`.stitch`, pair registration in :mod:`.icp`) and ground levelling (:mod:`.level`);
:mod:`.bench` times them. Names are imported on first use (:mod:`pipeline.lazy`).
"""

from pipeline.lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(
    __name__,
    {
        "calibration": [
            "CalibrationParams",
            "StereoCalibration",
            "calibrate_stereo",
            "load_calibration",
            "rectify_pair",
        ],
        "filters": [
            "FilterParams",
            "color_threshold",
            "crop_cylinder",
            "crop_sphere",
            "pass_through",
            "remove_dark",
            "remove_statistical_outliers",
            "voxel_downsample",
        ],
        "level": ["LevelParams", "LevelResult", "level_ground"],
        "normals": ["estimate_normals"],
        "stereo": [
            "compute_disparity",
            "disparity_to_cloud",
            "read_image",
        ],
        "params": ["BmParams", "IcpStage", "SgbmParams", "StitchParams"],
        "stitch": [
            "PairFit",
            "StitchResult",
            "register_clouds",
            "read_poses",
            "stitch_clouds",
            "write_poses",
        ],
    },
)
