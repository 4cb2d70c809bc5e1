"""Procedural surface textures of the twin, so stereo matching has something to lock onto.

Textures are functions of a surface point's ``st`` coordinates (metres along and across the
surface, attached to the surface, so the left and right views see the same pattern). They are
band-limited to the pixel footprint: octaves finer than about two pixels fade out instead of
aliasing into noise that differs between the two views. All functions are vectorised over
points and return a brightness factor around 1.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from pipeline.twin.mesh import Material

F32 = NDArray[np.float32]


_PERM = np.random.default_rng(20170817).permutation(1024).astype(np.int32)
_VALUES = np.random.default_rng(61).random(1024).astype(np.float32)
# The lattice hash, tabulated with one row and column of wrap-around: _LATTICE[x * 1025 + y]
# is _VALUES[(_PERM[x & 1023] + y) & 1023] for x, y in 0..1024 (the pattern repeats every
# 1024 cells, far beyond any view). A cell's four corners are then one index and three fixed
# offsets, one lookup each in a 4 MB table instead of two dependent ones.
_SIDE = 1025
_WRAP = np.arange(_SIDE, dtype=np.int32) & 1023
_LATTICE = _VALUES[(_PERM[_WRAP][:, None] + _WRAP[None, :]) & 1023].ravel()


def value_noise(x: F32, y: F32, seed: int) -> F32:
    """Smooth value noise in [-1, 1] on the unit lattice."""
    fx, fy = np.floor(x), np.floor(y)
    ix, iy = fx.astype(np.int32), fy.astype(np.int32)
    corner = (ix + seed) & 1023
    corner *= _SIDE
    iy &= 1023
    corner += iy
    a = _LATTICE.take(corner)
    c = _LATTICE.take(corner + 1)
    b = _LATTICE.take(corner + _SIDE)
    d = _LATTICE.take(corner + (_SIDE + 1))
    tx = _smoothstep(np.subtract(x, fx, out=fx))
    ty = _smoothstep(np.subtract(y, fy, out=fy))
    # In place, in the same order of operations as a + (b - a) * t, so values are unchanged.
    top = _lerp(a, b, tx)
    bottom = _lerp(c, d, tx)
    out = _lerp(top, bottom, ty)
    out *= 2.0
    out -= 1.0
    return out


def _smoothstep(t: F32) -> F32:
    """t * t * (3 - 2 t), overwriting ``t``."""
    tt = t * t
    t *= 2.0
    np.subtract(3.0, t, out=t)
    tt *= t
    return tt


def _lerp(a: F32, b: F32, t: F32) -> F32:
    """a + (b - a) * t, overwriting ``b``."""
    b -= a
    b *= t
    b += a
    return b


def band_noise(
    s: F32, t: F32, wavelengths: tuple[tuple[float, float], ...], footprint_m: F32, seed: int
) -> F32:
    """Sum of value-noise octaves with (along, across) wavelengths in metres, each faded out
    where it is finer than two pixel footprints; the result is roughly in [-1, 1]."""
    out = np.zeros_like(s)
    total = 0.0
    twice_fp = 2.0 * footprint_m
    for i, (ws, wt) in enumerate(wavelengths):
        finest = min(ws, wt)
        total += 1.0
        # Fine octaves are faded out over most of a view: evaluate them only where the
        # weight can be positive (elsewhere they would add zero).
        live = np.flatnonzero(twice_fp < finest)
        if len(live) == len(s):
            weight = np.clip(finest / twice_fp - 1.0, 0.0, 1.0)
            out += weight * value_noise(s / ws, t / wt, seed + 7919 * i)
        elif len(live):
            weight = np.clip(finest / twice_fp.take(live) - 1.0, 0.0, 1.0)
            noise = value_noise(s.take(live) / ws, t.take(live) / wt, seed + 7919 * i)
            # Cast before assigning: a fancy-indexed assignment that casts runs element by
            # element (the same float32 rounding either way).
            out[live] = (out.take(live) + weight * noise).astype(np.float32)
    return out * np.float32(1.6 / max(total, 1.0))


def _stalk(s: F32, t: F32, fp: F32) -> F32:
    # Fine longitudinal striations (long along the stalk, narrow across) and mottling.
    stri = band_noise(s, t, ((0.08, 0.0015), (0.03, 0.0008)), fp, 11)
    mottle = band_noise(s, t, ((0.012, 0.005),), fp, 23)
    return 1.0 + 0.22 * stri + 0.14 * mottle


def _leaf(s: F32, t: F32, fp: F32) -> F32:
    # Parallel veins along the blade, a lighter midrib, blotches.
    veins = band_noise(s, t, ((0.1, 0.0012), (0.05, 0.0025)), fp, 31)
    blotch = band_noise(s, t, ((0.01, 0.006),), fp, 37)
    midrib = 0.3 * np.exp(-0.5 * (t / 0.0015) ** 2)
    return 1.0 + 0.15 * veins + 0.18 * blotch + midrib


def _dead(s: F32, t: F32, fp: F32) -> F32:
    streak = band_noise(s, t, ((0.05, 0.002), (0.01, 0.003)), fp, 41)
    spots = band_noise(s, t, ((0.006, 0.006),), fp, 43)
    return 1.0 + 0.25 * streak + 0.25 * spots


def _soil(s: F32, t: F32, fp: F32) -> F32:
    clods = band_noise(s, t, ((0.05, 0.05),), fp, 51)
    speckle = band_noise(s, t, ((0.006, 0.006), (0.003, 0.003), (0.0015, 0.0015)), fp, 53)
    return 1.0 + 0.25 * clods + 0.35 * speckle


def _vine(s: F32, t: F32, fp: F32) -> F32:
    return 1.0 + 0.2 * band_noise(s, t, ((0.01, 0.002),), fp, 61)


_TEXTURES = {
    Material.SOIL: _soil,
    Material.STALK: _stalk,
    Material.LEAF: _leaf,
    Material.DEAD_LEAF: _dead,
    Material.VINE: _vine,
}


def texture(material: NDArray[np.uint8], st: F32, footprint_m: F32) -> F32:
    """Brightness factor (>= 0) per point of the given materials and surface coordinates."""
    out = np.ones(len(material), dtype=np.float32)
    # Contiguous copies once: take on a strided column copies the whole column each time.
    s, t = np.ascontiguousarray(st[:, 0]), np.ascontiguousarray(st[:, 1])
    for mat, fn in _TEXTURES.items():
        idx = np.flatnonzero(material == mat)
        if len(idx):
            out[idx] = fn(s.take(idx), t.take(idx), footprint_m.take(idx))
    return np.maximum(out, 0.05)
