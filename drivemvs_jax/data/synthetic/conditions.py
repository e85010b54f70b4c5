"""Photometric conditions: turn surface buffers (albedo, normals, distance) into a camera image.

Conditions only change light and sensor, never geometry, so depth, sky and poses of `day`,
`dark` and `rain` renders of one seed are identical (`static` changes the ego trajectory, not
the photometry, see sequence.py).

* day: sun + sky ambient, distance haze, mild sensor noise.
* dark: night; the ego's headlights (cone, inverse-square fall-off), some lit windows, low
  light boosted by a gain, so shot and read noise dominate.
* rain: overcast flat light, wet (darker) ground, fog, lower contrast, optical blur and rain
  streaks.
* static: photometrically `day`.
"""
from __future__ import annotations

import cv2
import numpy as np

from drivemvs_jax.data.synthetic import raycast

CONDITIONS = ("day", "dark", "rain", "static")
_CONDITION_CODE = {name: i for i, name in enumerate(CONDITIONS)}


def condition_code(condition: str) -> int:
  if condition not in _CONDITION_CODE:
    raise ValueError(f"condition: expected one of {CONDITIONS}, found {condition!r}.")
  return _CONDITION_CODE[condition]


def compose(condition: str, albedo: np.ndarray, emit: np.ndarray, normals: np.ndarray,
            dist: np.ndarray, kind: np.ndarray, sky_rgb: np.ndarray, view_unit: np.ndarray,
            sun: np.ndarray, forward: np.ndarray, rng: np.random.Generator) -> np.ndarray:
  """Final linear-ish display RGB [H,W,3] float32 in [0,1].

  Args:
    condition: one of CONDITIONS.
    albedo: [H,W,3]; emit: [H,W] lit-window emission; normals: [H,W,3] world.
    dist: [H,W] Euclidean distance to the hit (inf for sky); kind: [H,W] raycast kinds.
    sky_rgb: [H,W,3] sky radiance; view_unit: [H,W,3] unit world ray directions.
    sun: [3] unit direction to the sun; forward: [3] camera optical axis (world).
    rng: per-frame generator for noise and rain.
  """
  condition_code(condition)
  height, width = kind.shape
  sky = kind == raycast.KIND_SKY
  dist = np.where(sky, 1e4, dist)
  n_z = normals[..., 2]
  ndl = np.clip(normals @ sun, 0.0, 1.0)
  if condition in ("day", "static"):
    light = 0.36 + 0.10 * n_z + 0.72 * ndl
    img = albedo * light[..., None]
    haze = 1.0 - np.exp(-dist / 700.0)
    img = img + haze[..., None] * (np.array([0.78, 0.83, 0.88]) - img)
    img = np.where(sky[..., None], sky_rgb, img)
    img = img + rng.normal(0.0, 0.006, img.shape)
  elif condition == "dark":
    cos_fwd = np.clip(view_unit @ forward, -1.0, 1.0)
    # Low beams: a cone around the axis tilted slightly down, strongest on the road ahead.
    down = np.clip(-view_unit[..., 2] + 0.05, 0.0, 1.0)
    cone = np.exp(-(1.0 - cos_fwd) / 0.04) * (0.35 + 0.65 * np.clip(down * 8.0, 0, 1))
    facing = np.clip(-(normals * view_unit).sum(-1), 0.0, 1.0)
    head = 7.0 * cone * facing / (1.0 + (dist / 7.0) ** 2)
    img = albedo * (0.02 + 0.02 * ndl + head)[..., None]
    img = img + emit[..., None] * np.array([0.95, 0.75, 0.45]) * 0.55
    night_sky = np.array([0.012, 0.016, 0.03]) + np.clip(0.15 - view_unit[..., 2], 0, 0.15
                                                         )[..., None] * np.array([0.2, 0.15, 0.1])
    img = np.where(sky[..., None], night_sky, img)
    img = img * 1.8  # gain
    shot = np.sqrt(np.clip(img, 0, None) * 0.006)
    img = img + rng.normal(0.0, 1.0, img.shape) * (shot + 0.018)
  else:  # rain
    ground = (kind == raycast.KIND_ROAD) | (kind == raycast.KIND_SIDEWALK)
    wet = np.where(ground, 0.72, 1.0)
    light = 0.52 + 0.10 * n_z + 0.15 * ndl
    img = albedo * (light * wet)[..., None]
    fog = 1.0 - np.exp(-dist / 110.0)
    grey = np.array([0.60, 0.62, 0.64])
    img = img + fog[..., None] * (grey - img)
    img = np.where(sky[..., None], sky_rgb * 0.2 + grey * 0.8, img)
    img = 0.75 * img + 0.25 * 0.55
    sigma = max(0.6, 0.9 * width / 640.0)
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), sigma)
    img = img + rain_streaks((height, width), rng)[..., None] * 0.22
    img = img + rng.normal(0.0, 0.01, img.shape)
  return np.clip(img, 0.0, 1.0).astype(np.float32)


def rain_streaks(hw: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
  """[H,W] float32 streak layer in [0,1]: slanted, motion-blurred anti-aliased segments."""
  height, width = hw
  scale = np.sqrt(height * width / (640.0 * 480.0))
  layer = np.zeros((height, width), np.float32)
  count = int(rng.integers(150, 350) * scale * scale) + 4
  x = rng.uniform(0, width, count)
  y = rng.uniform(0, height, count)
  length = rng.uniform(8.0, 32.0, count) * max(scale, 0.25)
  angle = np.radians(rng.normal(100.0, 4.0, count))
  bright = rng.uniform(0.4, 1.0, count)
  for i in range(count):
    x2 = x[i] + length[i] * np.cos(angle[i])
    y2 = y[i] + length[i] * np.sin(angle[i])
    cv2.line(layer, (int(x[i] * 16), int(y[i] * 16)), (int(x2 * 16), int(y2 * 16)),
             float(bright[i]), 1, cv2.LINE_AA, shift=4)
  return cv2.GaussianBlur(layer, (0, 0), 0.6)
