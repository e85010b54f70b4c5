"""A ray-cast spinning LiDAR (HDL-64E-like): one instantaneous 360-degree sweep per frame.

Rays: the 64 beam elevations of `geometry.lidar.HDL64E_ELEVATIONS_DEG` x an azimuth grid
(default 0.2 deg). Returns get Gaussian range noise, and drop out with a probability that grows
on dark surfaces (low reflectance: glass, black cars, asphalt at grazing angles) and towards the
maximum range. Intensity is reflectance x incidence. Points are in the LiDAR frame (x forward,
y left, z up). Motion during the sweep is not modelled (all rays at the frame time).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from drivemvs_jax.data.synthetic import raycast
from drivemvs_jax.data.synthetic import scene as scene_lib
from drivemvs_jax.geometry import lidar as lidar_tools


@dataclasses.dataclass(frozen=True)
class LidarSpec:
  """Sensor model knobs (defaults: HDL-64E-like at 10 Hz)."""
  elevations_deg: tuple[float, ...] = tuple(float(e) for e in lidar_tools.HDL64E_ELEVATIONS_DEG)
  azimuth_step_deg: float = 0.2
  azimuth_range_deg: tuple[float, float] = (-180.0, 180.0)  # narrow it to save time
  min_range_m: float = 1.5
  max_range_m: float = 120.0
  range_noise_m: float = 0.015
  base_dropout: float = 0.01
  dark_dropout: float = 0.6      # extra dropout as reflectance -> 0 (below dark_reflectance)
  dark_reflectance: float = 0.12
  far_dropout_start_m: float = 70.0
  far_dropout: float = 0.5       # extra dropout reached at max_range_m
  rain_dropout: float = 0.05

  @property
  def num_beams(self) -> int:
    return len(self.elevations_deg)

  def grid_angles(self) -> tuple[np.ndarray, np.ndarray]:
    """(elevations [R] ascending, azimuths [C]) in radians; azimuth 0 = forward, + = left."""
    lo, hi = self.azimuth_range_deg
    if not -180.0 <= lo < hi <= 180.0:
      raise ValueError(f"azimuth_range_deg: expected -180 <= lo < hi <= 180, found {(lo, hi)}.")
    cols = int(round((hi - lo) / self.azimuth_step_deg))
    az = np.radians(lo) + (np.arange(cols) + 0.5) * (np.radians(hi - lo) / cols)
    return np.radians(np.sort(np.asarray(self.elevations_deg, np.float64))), az


def reflectance(scene: scene_lib.Scene, prims: scene_lib.Primitives, hits: raycast.Hits,
                points: np.ndarray) -> np.ndarray:
  """Per-hit reflectance [R,C] in [0,1] (material means; glass and black paint are dark)."""
  refl = np.zeros(hits.kind.shape)
  kind = hits.kind
  refl[kind == raycast.KIND_ROAD] = 0.10
  sel = kind == raycast.KIND_SIDEWALK
  if sel.any():
    _, t = scene.road.to_road(points[sel][:, 0], points[sel][:, 1])
    verge = np.abs(t) - scene.road.half_width > scene.road.sidewalk_width
    refl[sel] = np.where(verge, 0.25, 0.35)
  refl[kind == raycast.KIND_KERB] = 0.40
  refl[kind == raycast.KIND_BACKDROP] = 0.30
  sel = kind == raycast.KIND_PRIM
  if sel.any():
    m = hits.prim[sel]
    r = prims.colour[m].mean(axis=-1).astype(np.float64)
    glass = (prims.material[m] == scene_lib.MAT_CAR_CABIN) & (hits.face[sel] < 4)
    r = np.where(glass, 0.03, r)
    refl[sel] = r
  return refl


def sweep(scene: scene_lib.Scene, prims: scene_lib.Primitives, world_T_lidar: np.ndarray,
          spec: LidarSpec, rng: np.random.Generator, condition: str = "day",
          sensor_dirs: np.ndarray | None = None) -> np.ndarray:
  """One sweep: points [P,4] float32 (x, y, z, intensity) in the LiDAR frame."""
  elev, az = spec.grid_angles()
  if sensor_dirs is None:
    sensor_dirs = raycast.spherical_directions(elev, az)
  grid = raycast.spherical_grid(world_T_lidar, elev, az, sensor_dirs)
  hits = raycast.cast(grid, scene, prims)
  rng_m = hits.lam
  valid = np.isfinite(rng_m) & (rng_m >= spec.min_range_m) & (rng_m <= spec.max_range_m) & (
      hits.kind != raycast.KIND_SKY)
  points_w = grid.origin + rng_m[..., None] * grid.dirs
  points_w = np.where(valid[..., None], points_w, 0.0)
  normals = raycast.surface_normals(grid, scene, prims, hits, points_w)
  refl = reflectance(scene, prims, hits, points_w)
  incidence = np.abs((normals * grid.dirs).sum(-1))
  # Random draws with fixed shapes (independent of the scene content).
  noise = rng.normal(0.0, spec.range_noise_m, rng_m.shape)
  u = rng.uniform(size=rng_m.shape)
  dark = np.clip((spec.dark_reflectance - refl * incidence) / spec.dark_reflectance, 0.0, 1.0)
  far = np.clip((rng_m - spec.far_dropout_start_m)
                / (spec.max_range_m - spec.far_dropout_start_m), 0.0, 1.0)
  p_drop = spec.base_dropout + spec.dark_dropout * dark + spec.far_dropout * far
  if condition == "rain":
    p_drop = p_drop + spec.rain_dropout
  keep = valid & (u >= p_drop)
  r = (rng_m + noise)[keep]
  xyz = sensor_dirs[keep] * r[:, None]
  intensity = np.clip(refl[keep] * (0.3 + 0.7 * incidence[keep]), 0.0, 1.0)
  return np.concatenate([xyz, intensity[:, None]], axis=1).astype(np.float32)
