"""Slices, normal-weighted 2-D histograms and region growing (thesis 6.1.3, Algorithm 2 l. 1-13).

A levelled cloud (ground at z = 0, +z up) is cut into ``n_slices`` horizontal layers
``thickness_m`` thick, one every ``step_m`` (Table 6.1: 6 layers, 0.2 m, every 0.1 m, so they
overlap by half). Each layer is collapsed onto the x-y plane as a 2-D histogram of ``bin_m``
(1 cm) square bins. Every point adds ``1 - |n_z|`` to its bin, so a bin's value is its point count
times the mean horizontality of its normals -- the thesis's ``bin * (1 - |cos(phi)|)`` with the
mean taken over the points' ``|n_z|`` (averaging signed normals would cancel on a thin stalk).
Bins below the noise threshold ``alpha`` are zeroed; bins above the seed threshold ``beta`` seed
an 8-connected region growing over the non-zero bins (connected components that contain a
seed); each region's value-weighted centroid is put back in 3-D at the layer's mid height.
Optionally (``split_distance_m`` > 0, not in the thesis) a region holding several density peaks
-- stalks that touch, tillers of one plant -- is split into one part per peak
(:func:`split_regions`). That does not part stalks closer than about 4 cm: a front arc's
points fall densest in the bins at its sides (where its surface runs along the view), so two
touching arcs are densest where they meet and the 1 cm smoothing leaves one broad peak
there. With ``circle_split`` (not in the thesis either) such a region is split by the stalk
axes its points' normals vote for (:mod:`pipeline.stalks.clumps`).

Thresholds and density. The thesis's alpha = 40 and beta = 80 are weighted point counts per
cm^2 for its cameras and range; they do not carry over to another density. ``threshold_mode``
chooses how they are expressed:

- ``"absolute"``: ``alpha`` / ``beta`` are weighted counts per bin (the thesis, Table 6.1).
- ``"density"``: ``alpha_strips`` / ``beta_strips`` count in *strips*: one strip is what a
  vertical surface crossing a bin fully adds to it, ``D * thickness_m / bin_m`` points, where
  ``D`` is the cloud's surface density in points per ``bin_m`` cube (:func:`surface_density`,
  the median over points of their cube's count). Doubling the density doubles every bin and
  ``D`` alike, so the same numbers work at any density, and they do not depend on what the
  scene holds (a threshold relative to the slice's mean bin would: a slice of bare stalks
  would be judged against the stalks themselves).
- ``"cloud_size"``: alpha = N / ``noise_factor``, beta = N / ``hotspot_factor`` with N the
  cloud's point count (chapter 7, Table 7.1: 200 and 100); assumes a fixed scene extent.

This module is shared: pipeline B (:mod:`pipeline.stalks.detect`) and pipeline C (grasp
points) both use :func:`slice_histograms` and :func:`region_centroids`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from pipeline.arrays import column_max, column_min
from pipeline.cloud import PointCloud
from pipeline.errors import StalkbotError
from pipeline.stalks.clumps import split_point_regions
from pipeline.stalks.params import SliceParams

MAX_GRID_BINS = 20_000_000
"""Largest histogram (bins) a slice may need; a wider cloud should be cropped first."""

_EIGHT_CONNECTED = np.ones((3, 3), dtype=bool)


@dataclass(frozen=True, eq=False)
class Regions:
    """Seeded 8-connected regions of one thresholded histogram.

    Attributes:
        labels: (H, W) int32, region number per bin (1..K), 0 where no region.
        centroids_ij: (K, 2) value-weighted centroids in bin coordinates (row i, column j).
        weight: (K,) summed bin value of each region.
        n_bins: (K,) bins in each region.
    """

    labels: NDArray[np.int32]
    centroids_ij: NDArray[np.float64]
    weight: NDArray[np.float64]
    n_bins: NDArray[np.int64]


@dataclass(frozen=True, eq=False)
class SliceResult:
    """One layer's histogram, regions and 3-D centroids.

    The histogram's bin (i, j) covers x in ``origin_xy[0] + [i, i+1) * bin_m`` and y in
    ``origin_xy[1] + [j, j+1) * bin_m`` (the same grid for every slice of a call).

    Attributes:
        index: slice number, 0 at the bottom.
        z_min_m, z_max_m: the layer's bottom and top heights; ``z_m`` its mid height.
        alpha, beta: the thresholds used, in weighted counts per bin.
        histogram: (H, W) weighted histogram before thresholding.
        regions: the seeded regions (:class:`Regions`).
        centroids: (K, 3) region centroids in metres, z = ``z_m`` (Algorithm 2 line 13);
            with ``circle_split``, K may exceed the histogram regions' count: a split region's
            first part keeps its number, the others follow the regions'.
        point_index: (M,) indices into the cloud of the points in this layer.
        point_region: (M,) region number (1..K) of each of those points, 0 if in none.
    """

    index: int
    z_min_m: float
    z_max_m: float
    z_m: float
    alpha: float
    beta: float
    origin_xy: NDArray[np.float64]
    bin_m: float
    histogram: NDArray[np.float64]
    regions: Regions
    centroids: NDArray[np.float64]
    point_index: NDArray[np.int64]
    point_region: NDArray[np.int32]

    @property
    def n_regions(self) -> int:
        return int(self.centroids.shape[0])


def region_centroids(histogram: NDArray[np.float64], alpha: float, beta: float) -> Regions:
    """Zero bins below ``alpha``, grow 8-connected regions from bins above ``beta``.

    A region is a connected component of the bins >= alpha that contains at least one seed
    (> beta); that is what growing from every seed over the non-zero bins reaches. Centroids
    are weighted by bin value.
    """
    h = np.asarray(histogram, dtype=np.float64)
    kept = h >= alpha
    if alpha <= 0.0:
        kept &= h > 0.0  # an empty bin is never part of a region
    labels, n = ndimage.label(kept, structure=_EIGHT_CONNECTED)
    if n == 0:
        return _no_regions(h.shape)
    seeded = np.zeros(n + 1, dtype=bool)
    seeded[labels[h > beta]] = True
    seeded[0] = False
    if not seeded.any():
        return _no_regions(h.shape)
    # Renumber the seeded components 1..K, everything else 0.
    renumber = np.zeros(n + 1, dtype=np.int32)
    renumber[seeded] = np.arange(1, int(seeded.sum()) + 1, dtype=np.int32)
    return _region_stats(h, renumber[labels], int(seeded.sum()))


def _region_stats(h: NDArray[np.float64], labels: NDArray[np.int32], k: int) -> Regions:
    """Weights, sizes and value-weighted centroids of regions 1..k of ``labels``."""
    # Over the bins in a region only (most of the grid is in none): the same sums, in the
    # same order, without two index grids the size of the histogram.
    at = np.flatnonzero(labels)
    flat = labels.ravel()[at]
    w = h.ravel()[at]
    ii, jj = np.divmod(at, h.shape[1])
    weight = np.bincount(flat, weights=w, minlength=k + 1)[1:]
    ci = np.bincount(flat, weights=w * ii, minlength=k + 1)[1:]
    cj = np.bincount(flat, weights=w * jj, minlength=k + 1)[1:]
    n_bins = np.bincount(flat, minlength=k + 1)[1:]
    safe = np.where(weight > 0, weight, 1.0)
    return Regions(labels, np.column_stack([ci / safe, cj / safe]), weight, n_bins)


def split_regions(
    histogram: NDArray[np.float64], regions: Regions, min_distance_bins: int, sigma_bins: float
) -> Regions:
    """Split regions holding several density peaks (touching stalks, tillers) into one part
    per peak: each bin goes to the nearest peak of its region.

    Peaks are the local maxima of the histogram smoothed by a Gaussian of ``sigma_bins``, at
    least ``min_distance_bins`` apart (a maximum filter of that half-width). Not in the thesis.
    """
    lab = regions.labels
    k = len(regions.weight)
    if k == 0 or min_distance_bins < 1:
        return regions
    h = np.asarray(histogram, dtype=np.float64)
    sm = ndimage.gaussian_filter(h, sigma_bins) if sigma_bins > 0 else h
    peak = (sm == ndimage.maximum_filter(sm, size=2 * min_distance_bins + 1)) & (lab > 0)
    # A plateau of equal maxima is one peak: its connected pieces, by their centres.
    plab, npk = ndimage.label(peak, structure=_EIGHT_CONNECTED)
    if npk == 0:
        return regions
    pk = np.array(ndimage.center_of_mass(peak, plab, np.arange(1, npk + 1))).reshape(-1, 2)
    owner = lab[np.round(pk[:, 0]).astype(int), np.round(pk[:, 1]).astype(int)]
    counts = np.bincount(owner, minlength=k + 1)
    multi = np.flatnonzero(counts > 1)
    multi = multi[multi > 0]
    if not len(multi):
        return regions
    new = lab.copy()
    next_label = k + 1
    for r in multi:
        bins = np.argwhere(lab == r)
        peaks = pk[owner == r]
        d = ((bins[:, None, :] - peaks[None, :, :]) ** 2).sum(axis=2)
        part = np.argmin(d, axis=1)
        # Part 0 keeps the region's number, the others get new ones.
        ids = np.concatenate([[r], np.arange(next_label, next_label + len(peaks) - 1)])
        new[bins[:, 0], bins[:, 1]] = ids[part]
        next_label += len(peaks) - 1
    return _region_stats(h, new.astype(np.int32), next_label - 1)


def peak_centres(histogram: NDArray[np.float64], regions: Regions, sigma_bins: float) -> Regions:
    """``regions`` with each centroid moved to its region's densest spot: the maximum of the
    histogram smoothed by ``sigma_bins``, refined to the value-weighted mean of the 3 x 3 bins
    around it (within the region). A region's mean is pulled towards the leaves it touches;
    its peak stays on the stalk. Not in the thesis."""
    k = len(regions.weight)
    if k == 0:
        return regions
    h = np.asarray(histogram, dtype=np.float64)
    lab = regions.labels
    sm = ndimage.gaussian_filter(h, sigma_bins) if sigma_bins > 0 else h
    # Each region's densest bin (the first of equals), sorting only the bins in a region:
    # ndimage.maximum_position sorts the whole grid.
    at = np.flatnonzero(lab)
    region = lab.ravel()[at]
    order = np.lexsort((-sm.ravel()[at], region))
    first = np.searchsorted(region[order], np.arange(1, k + 1))
    pos = np.column_stack(np.divmod(at[order[first]], h.shape[1])).astype(np.int64)
    off = np.array([(a, b) for a in (-1, 0, 1) for b in (-1, 0, 1)])
    ij = pos[:, None, :] + off[None]  # (k, 9, 2)
    ij[..., 0] = np.clip(ij[..., 0], 0, h.shape[0] - 1)
    ij[..., 1] = np.clip(ij[..., 1], 0, h.shape[1] - 1)
    w = h[ij[..., 0], ij[..., 1]] * (lab[ij[..., 0], ij[..., 1]] == np.arange(1, k + 1)[:, None])
    tot = w.sum(axis=1, keepdims=True)
    centre = np.where(tot > 0, (w[..., None] * ij).sum(axis=1) / np.where(tot > 0, tot, 1), pos)
    return Regions(lab, centre.astype(np.float64), regions.weight, regions.n_bins)


def _no_regions(shape: tuple[int, ...]) -> Regions:
    return Regions(
        np.zeros(shape, dtype=np.int32),
        np.empty((0, 2)),
        np.empty(0),
        np.empty(0, dtype=np.int64),
    )


def point_weights(cloud: PointCloud, normal_weighting: bool = True) -> NDArray[np.float64]:
    """Each point's histogram weight: ``1 - |n_z|`` (thesis 6.1.3), or 1 without weighting."""
    if not normal_weighting:
        return np.ones(len(cloud))
    if cloud.normals is None:
        raise StalkbotError(
            "slice histograms weighted by normals need a cloud with normals: estimate them "
            "first (pipeline.frontend.filters.estimate_normals) or set normal_weighting to false"
        )
    return 1.0 - np.abs(cloud.normals[:, 2])


def surface_density(xyz: NDArray[np.float64], cube_m: float) -> float:
    """Median over points of how many points share their ``cube_m`` voxel (0 if no points)."""
    if not len(xyz):
        return 0.0
    key = np.floor((xyz - column_min(xyz)) / cube_m).astype(np.int64)
    span = column_max(key) + 1
    flat = (key[:, 0] * span[1] + key[:, 1]) * span[2] + key[:, 2]
    if int(np.prod(span)) <= 16 * len(flat) + 1_000_000:
        # A count per cube of the box is cheaper than sorting the keys.
        return float(np.median(np.bincount(flat)[flat]))
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    return float(np.median(counts[inverse]))


def thresholds(params: SliceParams, cloud_size: int, density: float) -> tuple[float, float]:
    """(alpha, beta) in weighted counts per bin (module docstring); ``density`` is ``D``."""
    if params.threshold_mode == "absolute":
        return params.alpha, params.beta
    if params.threshold_mode == "cloud_size":
        return cloud_size / params.noise_factor, cloud_size / params.hotspot_factor
    strip = density * params.thickness_m / params.bin_m
    return params.alpha_strips * strip, params.beta_strips * strip


def slice_histograms(
    cloud: PointCloud,
    params: SliceParams | None = None,
    weights: NDArray[np.float64] | None = None,
) -> list[SliceResult]:
    """Slice a levelled cloud (+z up, ground at ``base_z_m``) and find each layer's regions.

    ``weights`` overrides the per-point weights (default :func:`point_weights`). Layers with no
    points give empty results; a cloud with no point in any layer gives every layer empty.
    """
    p = params or SliceParams()
    w = point_weights(cloud, p.normal_weighting) if weights is None else np.asarray(weights)
    if w.shape != (len(cloud),):
        raise ValueError(f"weights must have shape ({len(cloud)},), got {w.shape}")
    z = cloud.xyz[:, 2]
    top = p.slice_bounds(p.n_slices - 1)[1]
    in_any = np.flatnonzero((z >= p.base_z_m) & (z < top))
    xy = cloud.xyz[in_any, :2]
    if len(in_any):
        origin = np.floor(column_min(xy) / p.bin_m) * p.bin_m
        ij = np.floor((xy - origin) / p.bin_m).astype(np.int64)
        shape = (int(ij[:, 0].max()) + 1, int(ij[:, 1].max()) + 1)
    else:
        origin = np.zeros(2)
        ij = np.empty((0, 2), dtype=np.int64)
        shape = (1, 1)
    if shape[0] * shape[1] > MAX_GRID_BINS:
        raise StalkbotError(
            f"the cloud spans {shape[0] * p.bin_m:.1f} m x {shape[1] * p.bin_m:.1f} m, too wide "
            f"for {p.bin_m} m histogram bins; crop it to the region of interest first"
        )
    flat_all = ij[:, 0] * shape[1] + ij[:, 1]
    z_any = z[in_any]
    w_any = w[in_any]
    density = surface_density(cloud.xyz[in_any], p.bin_m) if p.threshold_mode == "density" else 0.0
    alpha, beta = thresholds(p, len(cloud), density)
    out: list[SliceResult] = []
    for s in range(p.n_slices):
        lo, hi = p.slice_bounds(s)
        sel = (z_any >= lo) & (z_any < hi)
        flat = flat_all[sel]
        hist = np.bincount(flat, weights=w_any[sel], minlength=shape[0] * shape[1])
        hist = hist.reshape(shape)
        regions = region_centroids(hist, alpha, beta)
        if p.split_distance_m > 0:
            regions = split_regions(
                hist, regions, round(p.split_distance_m / p.bin_m), p.split_sigma_m / p.bin_m
            )
        if p.centroid == "peak":
            regions = peak_centres(hist, regions, p.split_sigma_m / p.bin_m)
        ci = regions.centroids_ij
        cxy = origin + (ci + 0.5) * p.bin_m
        point_index = in_any[sel]
        point_region = regions.labels.ravel()[flat].astype(np.int32)
        if p.circle_split is not None and cloud.normals is not None and len(ci):
            # Only the points in a region take part (and their labels change).
            inr = np.flatnonzero(point_region)
            pi = point_index[inr]
            split = split_point_regions(
                cloud.xyz[pi, :2], cloud.normals[pi], w_any[sel][inr], point_region[inr], cxy,
                p.circle_split,
            )  # fmt: skip
            cxy = split.centroids_xy
            point_region[inr] = split.point_region
        mid = 0.5 * (lo + hi)
        centroids = np.column_stack([cxy, np.full(len(cxy), mid)]) if len(cxy) else np.empty((0, 3))
        out.append(
            SliceResult(
                index=s,
                z_min_m=lo,
                z_max_m=hi,
                z_m=mid,
                alpha=float(alpha),
                beta=float(beta),
                origin_xy=origin,
                bin_m=p.bin_m,
                histogram=hist,
                regions=regions,
                centroids=centroids,
                point_index=point_index,
                point_region=point_region,
            )
        )
    return out
