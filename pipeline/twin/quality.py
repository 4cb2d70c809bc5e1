"""How well real stereo matching recovers a twin frame's truth depth (issue 2's SGBM check).

The pair is shrunk to the cloud resolution and matched exactly as the generator does, then the
matched depth is compared with the truth depth on stalk pixels: only blocks whose k x k truth
pixels all belong to one stalk (so the block's mean depth is the surface's), and only where
the right camera can see the point at all (a strip as wide as the disparity at the left edge
has no partner).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel

from pipeline.errors import StalkbotError
from pipeline.frontend.params import BmParams, SgbmParams
from pipeline.frontend.stereo import compute_disparity
from pipeline.twin.cameras import PROFILES, shrink_intrinsics
from pipeline.twin.dataset import TwinDataset
from pipeline.twin.generate import stereo_matcher_params
from pipeline.twin.labels import STALK_BASE
from pipeline.twin.render import shrink


class StereoError(BaseModel):
    """Relative depth error |z_stereo - z_truth| / z_truth over matchable stalk pixels."""

    median_rel: float
    p90_rel: float
    valid_fraction: float
    pixels: int


def _blocks(a: NDArray[np.generic], k: int) -> NDArray[np.generic]:
    h, w = a.shape[0] // k, a.shape[1] // k
    return a[: h * k, : w * k].reshape(h, k, w, k).swapaxes(1, 2).reshape(h, w, k * k)


def matcher_for(ds: TwinDataset) -> SgbmParams | BmParams:
    """The matcher settings the generator used (from the manifest), else the profile's."""
    gen = ds.manifest.generator or {}
    if gen.get("matcher"):
        m = gen["matcher"]
        return BmParams(**m) if "texture_threshold" in m else SgbmParams(**m)
    if ds.profile not in PROFILES:
        raise StalkbotError(f"no matcher settings for profile {ds.profile!r}")
    k = ds.manifest.cloud_downsample
    return stereo_matcher_params(PROFILES[ds.profile], float(ds.calibration.K[0, 0]) / k)


def stereo_depth_error(ds: TwinDataset, frame: int = 0) -> StereoError:
    """Stereo vs truth depth on the stalk pixels of ``ds.frames[frame]``."""
    f = ds.frames[frame]
    depth, labels = f.depth(), f.label_image()
    if depth is None or labels is None:
        raise StalkbotError(f"{ds.root}: frame {frame} has no truth depth or labels")
    k = ds.manifest.cloud_downsample
    left, right = shrink(f.left_image(), k), shrink(f.right_image(), k)
    disp = compute_disparity(left, right, matcher_for(ds))
    fb = float(shrink_intrinsics(ds.calibration.K, k)[0, 0]) * ds.calibration.baseline_m
    lab_b = _blocks(labels, k)
    z_true = _blocks(depth, k).mean(axis=2)
    one_stalk = (lab_b[..., 0] >= STALK_BASE) & (lab_b == lab_b[..., :1]).all(axis=2)
    u = np.arange(z_true.shape[1])[None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        matchable = one_stalk & np.isfinite(z_true) & (u >= fb / z_true + 2)
        z = fb / disp[: z_true.shape[0], : z_true.shape[1]]
    ok = matchable & np.isfinite(z)
    if not ok.any():
        raise StalkbotError(f"{ds.root}: frame {frame}: stereo matched no stalk pixel")
    rel = np.abs(z[ok] - z_true[ok]) / z_true[ok]
    return StereoError(
        median_rel=float(np.median(rel)),
        p90_rel=float(np.percentile(rel, 90)),
        valid_fraction=float(ok.sum() / matchable.sum()),
        pixels=int(matchable.sum()),
    )
