"""The three stereo cameras of the thesis as twin profiles, and their rectified calibration.

========  ==========================  ========  ===============  ==========  ============
profile   sensor                      baseline  mount height     to stalks   thesis
========  ==========================  ========  ===============  ==========  ============
duo3d     752x480 grey, StereoBM      30 mm     arm, 0.45 m      0.30 m      5.1
flash     3376x2704 colour (9 MP)     120 mm    0.15 m           0.50 m      3.2.4, 6.1.1
s7        2048x1088 colour (S7)       70 mm     mast, 1.0 m      0.35 m      7.2
========  ==========================  ========  ===============  ==========  ============

The cameras look sideways at the row (towards world +y), perpendicular to it, and move along
+x, a frame every 0.1 m (0.5 m/s at 5 Hz, 6.1.1). duo3d and s7 have a horizontal optical axis.
The flash camera sits only 0.15 m above the ground but chapter 6 slices its clouds up to 0.7 m
(Table 6.1), so it is pitched up by 0.25 rad to see that span at 0.5 m; set ``pitch_rad`` to 0
for a horizontal axis. Focal lengths are not in the thesis; they are chosen for realistic
fields of view (flash about 70 x 59 degrees, S7 80 x 48 as its 4 mm lens, DUO3D about 70 x 48).

Clouds (truth and stereo) are made at ``cloud_scale`` of the full resolution, as the systems
did: the thesis shrank its 9 MP images 4x before SGBM (6.1.2), the S7 matches at 1024x544, the
DUO3D at its full 752x480.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from pipeline.twin.specs import CameraView

F64 = NDArray[np.float64]


class CameraProfile(BaseModel):
    """One stereo camera and how it is mounted (metres, radians, pixels at full resolution)."""

    model_config = ConfigDict(extra="forbid")

    name: str
    width_px: int = Field(gt=0)
    height_px: int = Field(gt=0)
    focal_px: float = Field(gt=0.0)
    baseline_m: float = Field(gt=0.0)
    grayscale: bool = False
    mount_height_m: float = Field(gt=0.0, description="optical centre above the ground")
    distance_m: float = Field(gt=0.0, description="optical centre to the imaged row")
    pitch_rad: float = Field(0.0, ge=-0.8, le=0.8, description="upward tilt of the axis")
    cloud_scale: float = Field(gt=0.0, le=1.0, description="cloud resolution / full")
    max_range_m: float = Field(gt=0.0, description="points farther away are background")
    min_range_m: float = Field(gt=0.0, description="closest depth stereo must resolve")
    step_m: float = Field(0.1, gt=0.0, description="travel between frames")
    matcher: Literal["sgbm", "bm"] = "sgbm"

    def intrinsics(self, scale: float) -> tuple[F64, int, int]:
        """K (3x3), width, height of the images rendered at ``scale`` of full resolution."""
        w = max(16, round(self.width_px * scale))
        h = max(16, round(self.height_px * scale))
        s = w / self.width_px
        f = self.focal_px * s
        K = np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
        return K, w, h

    def cloud_factor(self, scale: float) -> int:
        """Integer shrink factor from images at ``scale`` to the cloud resolution (>= 1)."""
        return max(1, round(scale / self.cloud_scale))

    def view_half_angles(self) -> tuple[float, float]:
        """Half fields of view (horizontal, vertical), radians."""
        return (
            float(np.arctan(self.width_px / 2.0 / self.focal_px)),
            float(np.arctan(self.height_px / 2.0 / self.focal_px)),
        )

    def view_heights(self, distance_m: float) -> tuple[float, float]:
        """Lowest and highest heights above the camera's ground seen at ``distance_m``."""
        _, hv = self.view_half_angles()
        lo = self.mount_height_m + distance_m * np.tan(self.pitch_rad - hv)
        hi = self.mount_height_m + distance_m * np.tan(self.pitch_rad + hv)
        return float(lo), float(hi)

    def view_half_width(self, distance_m: float) -> float:
        """Half the width along the row seen at ``distance_m``."""
        return float(distance_m * self.width_px / 2.0 / self.focal_px)

    def field_view(self) -> CameraView:
        """Where these cameras see the field from (the twin's hard cases are placed in it)."""
        hh, hv = self.view_half_angles()
        return CameraView(
            height_m=self.mount_height_m,
            tan_low=float(np.tan(self.pitch_rad - hv)),
            tan_high=float(np.tan(self.pitch_rad + hv)),
            tan_half_width=float(np.tan(hh)),
        )


def q_matrix(K: F64, baseline_m: float) -> F64:
    """OpenCV's reprojection matrix for a rectified pair (right camera at +baseline along x):
    [x y z w] = Q [u v d 1], depth z = f * B / d."""
    f, cx, cy = K[0, 0], K[0, 2], K[1, 2]
    return np.array(
        [
            [1.0, 0.0, 0.0, -cx],
            [0.0, 1.0, 0.0, -cy],
            [0.0, 0.0, 0.0, f],
            [0.0, 0.0, 1.0 / baseline_m, 0.0],
        ]
    )


def shrink_intrinsics(K: F64, factor: int) -> F64:
    """K of an image shrunk ``factor`` times by area averaging (pixel centres at integers)."""
    out = K.copy()
    out[0, 0] /= factor
    out[1, 1] /= factor
    out[0, 2] = (K[0, 2] + 0.5) / factor - 0.5
    out[1, 2] = (K[1, 2] + 0.5) / factor - 0.5
    return out


PROFILES: dict[str, CameraProfile] = {
    "duo3d": CameraProfile(
        name="duo3d",
        width_px=752,
        height_px=480,
        focal_px=540.0,
        baseline_m=0.030,
        grayscale=True,
        mount_height_m=0.45,
        distance_m=0.30,
        cloud_scale=1.0,
        max_range_m=1.5,
        min_range_m=0.2,
        matcher="bm",
    ),
    "flash": CameraProfile(
        name="flash",
        width_px=3376,
        height_px=2704,
        focal_px=2400.0,
        baseline_m=0.120,
        mount_height_m=0.15,
        distance_m=0.50,
        pitch_rad=0.25,
        cloud_scale=0.25,
        max_range_m=2.0,
        min_range_m=0.3,
    ),
    "s7": CameraProfile(
        name="s7",
        width_px=2048,
        height_px=1088,
        focal_px=1220.0,
        baseline_m=0.070,
        mount_height_m=1.0,
        distance_m=0.35,
        cloud_scale=0.5,
        max_range_m=1.6,
        min_range_m=0.2,
    ),
}
