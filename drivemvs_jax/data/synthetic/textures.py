"""Procedural, band-limited texture primitives (functions of surface coordinates, never of pixels).

Every texture is a function of a surface point's coordinates and the surface's seed, so it is
identical in every view. Patterns are pre-filtered with the pixel footprint `fp` (metres per
pixel on the surface): octaves finer than ~2 pixels fade to their mean and stripes/grids are
box-filtered analytically, which keeps distant facades and lane dashes free of aliasing.
"""
from __future__ import annotations

import numpy as np

_TABLE_SIZE = 256
_NOISE_TABLE = np.random.default_rng(20260101).uniform(
    size=(_TABLE_SIZE, _TABLE_SIZE)).astype(np.float64)


def hash1(i: np.ndarray, seed: int) -> np.ndarray:
  """Deterministic hash of integer-valued arrays to [0, 1)."""
  x = np.asarray(i, np.float64).astype(np.int64)
  x = (x * 0x9E3779B1 + int(seed) * 0x85EBCA77) & 0xFFFFFFFF
  x ^= x >> 16
  x = (x * 0x7FEB352D) & 0xFFFFFFFF
  x ^= x >> 15
  x = (x * 0x846CA68B) & 0xFFFFFFFF
  x ^= x >> 16
  return x.astype(np.float64) / 4294967296.0


def hash2(i: np.ndarray, j: np.ndarray, seed: int) -> np.ndarray:
  """Deterministic hash of two integer-valued arrays to [0, 1)."""
  ii = np.asarray(i, np.float64).astype(np.int64)
  jj = np.asarray(j, np.float64).astype(np.int64)
  return hash1(ii * 7919 + jj * 104729, seed)


def _seed_offset(seed: int) -> tuple[float, float]:
  h = (int(seed) * 2654435761) & 0xFFFFFFFF
  return (h % 9973) * 0.0253, ((h >> 12) % 9967) * 0.0317


def vnoise(x: np.ndarray, y: np.ndarray, seed: int = 0) -> np.ndarray:
  """Smooth 2-D value noise in [0, 1] with unit feature size."""
  ox, oy = _seed_offset(seed)
  x = x + ox
  y = y + oy
  xi = np.floor(x)
  yi = np.floor(y)
  fx = x - xi
  fy = y - yi
  fx = fx * fx * (3.0 - 2.0 * fx)
  fy = fy * fy * (3.0 - 2.0 * fy)
  ix = xi.astype(np.int64) & (_TABLE_SIZE - 1)
  iy = yi.astype(np.int64) & (_TABLE_SIZE - 1)
  jx = (ix + 1) & (_TABLE_SIZE - 1)
  jy = (iy + 1) & (_TABLE_SIZE - 1)
  t = _NOISE_TABLE
  a = t[iy, ix] + fx * (t[iy, jx] - t[iy, ix])
  b = t[jy, ix] + fx * (t[jy, jx] - t[jy, ix])
  return a + fy * (b - a)


def fade(period: float | np.ndarray, fp: np.ndarray) -> np.ndarray:
  """Contrast weight of a pattern of `period` metres at footprint `fp`: 1 at >= 4 px, 0 at 2."""
  return np.clip(period / np.maximum(fp, 1e-9) * 0.5 - 1.0, 0.0, 1.0)


def fbm(x: np.ndarray, y: np.ndarray, seed: int, fp: np.ndarray | float = 0.0,
        scale: float = 1.0, octaves: int = 3) -> np.ndarray:
  """Band-limited fractal noise, zero mean, roughly in [-0.5, 0.5]; feature size `scale` m."""
  out = np.zeros(np.broadcast(x, y).shape)
  amp = 1.0
  norm = 0.0
  freq = 1.0 / scale
  for k in range(octaves):
    w = amp * fade(2.0 / freq, fp)  # value noise: wavelengths >= 2 lattice cells
    if np.any(w > 0):  # octaves finer than every pixel's footprint cost nothing
      out += w * (vnoise(x * freq, y * freq, seed + 101 * k) - 0.5)
    norm += amp
    amp *= 0.55
    freq *= 2.07
  return out / norm


def fbm1(x: np.ndarray, seed: int, octaves: int = 3) -> np.ndarray:
  """1-D fractal noise in [0, 1]."""
  out = np.zeros(np.shape(x))
  amp, norm, freq = 1.0, 0.0, 1.0
  for k in range(octaves):
    out += amp * vnoise(x * freq, np.full(np.shape(x), 0.5 + 13.0 * k), seed)
    norm += amp
    amp *= 0.5
    freq *= 2.0
  return out / norm


def stripe(x: np.ndarray, centre: float | np.ndarray, width: float, fp: np.ndarray
           ) -> np.ndarray:
  """Box-filtered coverage in [0, 1] of the band |x - centre| < width/2 (filter width fp)."""
  fp = np.maximum(fp, 1e-6)
  lo = np.maximum(x - 0.5 * fp, centre - 0.5 * width)
  hi = np.minimum(x + 0.5 * fp, centre + 0.5 * width)
  return np.clip((hi - lo) / fp, 0.0, 1.0)


def _square_integral(x: np.ndarray, period: float, start: float, length: float) -> np.ndarray:
  """Integral from 0 to x of the indicator of [start, start+length) repeated every period."""
  y = x - start
  n = np.floor(y / period)
  return n * length + np.clip(y - n * period, 0.0, length)


def pulse_train(x: np.ndarray, period: float | np.ndarray, start: float | np.ndarray,
                length: float | np.ndarray, fp: np.ndarray) -> np.ndarray:
  """Box-filtered coverage of [start, start+length) + k*period (e.g. dashes, window columns)."""
  fp = np.maximum(fp, 1e-6)
  hi = _square_integral(x + 0.5 * fp, period, start, length)
  lo = _square_integral(x - 0.5 * fp, period, start, length)
  return np.clip((hi - lo) / fp, 0.0, 1.0)


def lerp(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
  """a + w (b - a) with w broadcast over a trailing colour axis."""
  w = np.asarray(w)
  if w.ndim and np.ndim(a) == w.ndim + 1:
    w = w[..., None]
  return a + w * (np.asarray(b) - a)
