"""The twin's third hard case (issue 16, with :mod:`pipeline.twin.hard_cases`): hidden stalks.

A row-0 stalk that leaf blades crossing a few centimetres in front of it hide from the cameras
everywhere in their view but one 10-25 cm window of its height. The blades are stacked from
the window's edges outwards; each is placed by tracing the rays from the cameras' line (at the
heights they ride at over the ground there) past it to the stalk, so that together they cover
the stalk, whichever frame looks at it, everywhere outside the window. It draws only from the
stream it is given, as the other cases do.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from pipeline.twin import labels
from pipeline.twin.hard_cases import StalkArrays, unit
from pipeline.twin.organs import LEAF_RGB, blade_widths, jitter
from pipeline.twin.params import FieldParams
from pipeline.twin.specs import CameraView, Ground, LeafSpec, StalkSpec

F64 = NDArray[np.float64]

HIDING_LENGTH_SPARE = (1.0, 1.3)  # a blade's length / the least that hides the stalk
HIDING_WIDTH_M = (0.06, 0.08)
HIDING_FRONT_M = (0.03, 0.08)  # from the hidden stalk's surface towards the cameras
VIEW_MARGIN_M = 0.04  # hidden beyond the view's edges, for the stalk's lean and scatter
OVERLAP_M = 0.005  # between neighbouring hiding blades' covered heights
SHAKE_M = 0.006  # how far the cameras shake off their height above the ground (3 sd)


def hide_stalks(
    params: FieldParams,
    rng: np.random.Generator,
    ground: Ground,
    view: CameraView,
    stalks: list[StalkSpec],
    max_height_m: float,
) -> tuple[list[LeafSpec], dict[int, tuple[float, float]]]:
    """The blades hiding each row-0 stalk drawn with ``hidden_stalk_probability``, and each
    hidden stalk's open window (world z). A stalk the cameras see no more of than a window
    anyway, or with no room between it and the robot's band, is left as it is."""
    arrays = StalkArrays(stalks)
    out: list[LeafSpec] = []
    windows: dict[int, tuple[float, float]] = {}
    for i, s in enumerate(stalks):
        if s.row != 0 or rng.random() >= params.hidden_stalk_probability:
            continue
        hider = _Hider(params, rng, ground, view, s, i, arrays)
        got = hider.hide(max_height_m)
        if got is not None:
            out += got[0]
            windows[s.id] = got[1]
    return out, windows


class _Hider:
    """Blades across one stalk, placed in the heights of the stalk they hide."""

    def __init__(
        self,
        params: FieldParams,
        rng: np.random.Generator,
        ground: Ground,
        view: CameraView,
        s: StalkSpec,
        index: int,
        arrays: StalkArrays,
    ) -> None:
        self.params, self.rng, self.view, self.s = params, rng, view, s
        self.index, self.arrays = index, arrays
        # The heights the cameras ride at wherever they see the stalk from.
        w = s.base[1] * view.tan_half_width + 0.05
        z_cam = ground.height(np.linspace(s.base[0] - w, s.base[0] + w, 15), 0.0) + view.height_m
        self.z_cams = (float(z_cam.min()) - SHAKE_M, float(z_cam.max()) + SHAKE_M)

    def at(self, z: F64 | float) -> tuple[F64, F64]:
        """The stalk's axis points at heights ``z`` and their distances along it."""
        t = (np.asarray(z, dtype=np.float64) - self.s.base[2]) / self.s.axis[2]
        return self.s.base + t[..., None] * self.s.axis, t

    def hide(self, max_height_m: float) -> tuple[list[LeafSpec], tuple[float, float]] | None:
        """The blades and the window (world z): a random stretch of the heights the cameras
        see of the stalk, the blades stacked below and above it past the view's edges."""
        s, p, rng = self.s, self.params, self.rng
        z_cam = 0.5 * sum(self.z_cams)
        y = s.base[1]
        for _ in range(2):  # the band seen at the stalk's distance there
            lo, hi = z_cam + y * self.view.tan_low, z_cam + y * self.view.tan_high
            y = float(self.at(0.5 * (lo + hi))[0][1])
        lo = max(lo, s.base[2])
        hi = min(hi, s.base[2] + min(s.height_m * s.axis[2], max_height_m))
        length = rng.uniform(p.hidden_window_min_m, p.hidden_window_max_m)
        if hi - lo <= length:
            return None
        w0 = rng.uniform(lo, hi - length)
        below = self._stack(w0, max(lo - VIEW_MARGIN_M, s.base[2] - 0.02), down=True)
        above = self._stack(w0 + length, hi + VIEW_MARGIN_M, down=False)
        if below is None or above is None:
            return None
        return below + above, (float(w0), float(w0 + length))

    def _stack(self, start: float, stop: float, down: bool) -> list[LeafSpec] | None:
        """Blades covering the stalk from height ``start`` to ``stop``; None if none fit."""
        out: list[LeafSpec] = []
        edge = start
        while (edge > stop) if down else (edge < stop):
            target = edge if not out else edge + (OVERLAP_M if down else -OVERLAP_M)
            for _ in range(8):
                got = self._blade(target, down, near_window=not out)
                if got is not None:
                    break
            else:
                return None
            leaf, (cb, ct) = got
            out.append(leaf)
            edge = cb if down else ct
            if len(out) > 40:
                return None
        return out

    def _blade(
        self, target: float, down: bool, near_window: bool
    ) -> tuple[LeafSpec, tuple[float, float]] | None:
        """A blade whose covered stalk heights end at ``target`` (its top if ``down``)."""
        rng = self.rng
        tilt = 0.05 if near_window else 0.08  # the window's edges stay sharp
        spare = rng.uniform(*HIDING_LENGTH_SPARE)
        shape = {
            "width": rng.uniform(*HIDING_WIDTH_M),
            "tilt": rng.uniform(-tilt, tilt),
            "arch": rng.uniform(-0.4, 0.4),
            "twist": rng.uniform(-0.2, 0.2),
            "twist_rate": rng.uniform(-0.6, 0.6),
            "heading": rng.uniform(-0.05, 0.05) + (np.pi if rng.random() < 0.5 else 0.0),
            "cross": rng.uniform(0.45, 0.55),
            "front": rng.uniform(*HIDING_FRONT_M),
        }
        tint = jitter(rng, LEAF_RGB, 0.1)
        # Just long enough that its wide middle spans the rays to the stalk from every frame
        # (the sideways reach of those rays where the blade is), so it hides little else.
        r = float(self.s.radius_base_m)
        reach = (r + shape["front"]) * self.view.tan_half_width + r + 0.015
        shape["length"] = spare * max(2.0 * reach / 0.7, 0.15)
        z = target + (-0.03 if down else 0.03)
        for _ in range(8):
            got = self._place(z, shape, tint)
            if got is None:
                return None
            leaf, (cb, ct) = got
            miss = target - (ct if down else cb)
            if abs(miss) < 2e-4:
                break
            z += miss
        if ct - cb < 0.015 or abs(miss) > 0.002:
            return None
        return leaf, (cb, ct)

    def _place(
        self, z: float, shape: dict[str, float], tint: F64
    ) -> tuple[LeafSpec, tuple[float, float]] | None:
        """The blade of ``shape`` crossing in front of the stalk's height ``z``, and the
        stalk heights it hides from every camera position; None where it has no room."""
        s = self.s
        c, t = self.at(z)
        y_front = float(c[1] - s.radius_at(t))
        n, length = 33, shape["length"]
        z_mid = 0.5 * sum(self.z_cams)
        # In front of the stalks it would run into, if that is not far (other leaves run
        # through stalks too).
        y0 = y_front - shape["front"]
        y0 = max(self._in_front(float(c[0]), z, y0, length), min(y0, y_front - HIDING_FRONT_M[1]))
        start = np.array([c[0], y0, z_mid + (z - z_mid) * y0 / c[1]])
        sv = np.linspace(0.0, length, n)
        i_c = round(shape["cross"] * (n - 1))
        sig = sv - sv[i_c]
        theta = shape["tilt"] - shape["arch"] * sig
        phi = np.full(n, shape["heading"])
        d = np.stack([np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi), np.sin(theta)], 1)
        cum = np.vstack([np.zeros(3), np.cumsum(d[:-1] * (length / (n - 1)), axis=0)])
        centers = start + cum - cum[i_c]
        side0 = unit(np.stack([-d[:, 2], np.zeros(n), d[:, 0]], 1))  # faces the cameras
        tau = shape["twist"] + shape["twist_rate"] * sig
        sides = side0 * np.cos(tau)[:, None] + np.cross(d, side0) * np.sin(tau)[:, None]
        widths = blade_widths(sv / length, shape["width"])
        leaf = LeafSpec(labels.LEAF, centers, sides, widths, 0.12 * widths, tint)
        near = centers[:, 1] - 0.5 * widths * np.abs(sides[:, 1])
        if near.min() < self.params.robot_clearance_m + 0.005:
            return None
        half = 0.5 * widths[:, None] * sides
        local = np.abs(centers[:, 0] - c[0]) < 0.15
        back = centers[:, 1] + np.abs(half[:, 1]) + 0.12 * widths + 0.005
        if (back[local] > y_front).any():
            return None  # no room in front of the stalk
        covered = self._covered(centers, centers + half, centers - half)
        return None if covered is None else (leaf, covered)

    def _in_front(self, x: float, z: float, y: float, length: float) -> float:
        """``y``, or nearer the cameras so that a blade there ``length`` long passes in front
        of the other stalks it would run into."""
        a = self.arrays
        zs = z + np.linspace(-0.2, 0.2, 9)[:, None]
        t = (zs - a.base[:, 2]) / a.axis[:, 2]
        cx = a.base[:, 0] + t * a.axis[:, 0]
        cy = a.base[:, 1] + t * a.axis[:, 1]
        r = a.r0 * (1.0 - (1.0 - a.taper) * np.clip(t, 0.0, a.height) / a.height)
        near = (np.abs(cx - x) < length + r + 0.03) & (t >= -0.03) & (t <= a.height)
        near[:, self.index] = False
        for _ in range(6):
            hit = near & (np.abs(cy - y) < r + 0.025)
            if not hit.any():
                break
            y = float((cy - r)[hit].min()) - 0.025
        return y

    def _covered(self, centers: F64, e1: F64, e2: F64) -> tuple[float, float] | None:
        """The stalk heights the blade hides, for every camera along the row, at the heights
        the cameras ride at and to the stalk's front and its sides: traced back from each
        station's edges to the stalk's depth."""
        lows, highs = [], []
        for z_cam in self.z_cams:
            for depth in (0.0, float(self.s.radius_at(0.0))):
                z1, z2 = self._seen(e1, z_cam, depth), self._seen(e2, z_cam, depth)
                lows.append(np.minimum(z1, z2))
                highs.append(np.maximum(z1, z2))
        low, high = np.max(lows, axis=0), np.min(highs, axis=0)
        zc = self._seen(centers, 0.5 * sum(self.z_cams), 0.0)
        c, _ = self.at(zc)
        k = centers[:, 1] / c[:, 1]
        reach = (1.0 - k) * c[:, 1] * self.view.tan_half_width
        reach += k * self.s.radius_base_m + 0.01 + np.abs(np.diff(centers[:2, 0]))
        rel = np.abs(centers[:, 0] - c[:, 0]) <= reach
        if not rel.any() or rel[0] or rel[-1]:
            return None  # too short to span the rays to the stalk
        return float(low[rel].max()), float(high[rel].min())

    def _seen(self, points: F64, z_cam: float, depth: float) -> F64:
        """The stalk heights rays from the cameras' line at ``z_cam`` through ``points`` meet,
        at ``depth`` in front of the stalk's axis."""
        z = points[:, 2]
        y_s = self.at(z)[0][:, 1] - depth
        z1 = z_cam + (z - z_cam) * y_s / points[:, 1]
        y_s = self.at(z1)[0][:, 1] - depth
        return z_cam + (z - z_cam) * y_s / points[:, 1]
