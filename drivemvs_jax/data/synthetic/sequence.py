"""`SyntheticSequence`: random access to rendered frames of one procedural driving clip.

The ego vehicle drives along its lane at 10 Hz (speed 0 to ~15 m/s with gentle acceleration, a
lateral wobble that makes gentle turns, small pitch/roll jitter); condition `static` keeps it
parked (speed exactly 0, no jitter: identical poses). The camera is KITTI-like: ~1.65 m above
the road, square pixels, KITTI's horizontal field of view (f = 0.581 W) at any size. The
LiDAR sits 27 cm behind and 8 cm above it (KITTI's Velodyne), so it sees different
occlusions.

Frames are pure functions of (seed, condition, index): construction is cheap and any frame can
be rendered in any order in any process.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any

import numpy as np

from drivemvs_jax.data.synthetic import conditions as conditions_lib
from drivemvs_jax.data.synthetic import lidar_sensor
from drivemvs_jax.data.synthetic import materials
from drivemvs_jax.data.synthetic import raycast
from drivemvs_jax.data.synthetic import scene as scene_lib
from drivemvs_jax.geometry import cameras

CAMERA_HEIGHT_M = 1.65
CAMERA_FORWARD_M = 1.0     # ahead of the vehicle origin
LIDAR_HEIGHT_M = 1.73
LIDAR_FORWARD_M = 0.73     # 27 cm behind the camera
MAX_DEPTH_M = 250.0        # hits beyond are drawn but carry no depth (0 = invalid)
VEHICLE_R_CAM = np.array([[0.0, 0.0, 1.0],
                          [-1.0, 0.0, 0.0],
                          [0.0, -1.0, 0.0]])  # columns: camera x, y, z in vehicle axes


def default_intrinsics(image_hw: tuple[int, int]) -> np.ndarray:
  """KITTI-like K [3,3] float64 for an image of (H, W): KITTI's f/W and principal point ratios."""
  height, width = image_hw
  f = 0.581 * width
  return np.array([[f, 0.0, 0.491 * width], [0.0, f, 0.461 * height], [0.0, 0.0, 1.0]])


def _rot_x(a):
  c, s = np.cos(a), np.sin(a)
  return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def _rot_y(a):
  c, s = np.cos(a), np.sin(a)
  return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def _rot_z(a):
  c, s = np.cos(a), np.sin(a)
  return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _pose(rot, trans):
  out = np.eye(4)
  out[:3, :3] = rot
  out[:3, 3] = trans
  return out


@dataclasses.dataclass(frozen=True)
class Trajectory:
  """Ego motion of a scene: arc length s(time), lane offset and jitter."""
  speed: float
  accel: float
  lane_t: float
  wobble: float
  wobble_period_m: float
  phase: tuple[float, ...]
  jitter: bool

  def arc_length(self, time_s: float) -> float:
    v0, a = self.speed, self.accel
    if v0 == 0.0 and a <= 0.0:
      return 0.0
    v_max = 16.0
    if a < 0:
      t_stop = -v0 / a
      tt = min(time_s, t_stop)
      return v0 * tt + 0.5 * a * tt * tt
    if a > 0:
      t_cap = (v_max - v0) / a
      if time_s > t_cap:
        return v0 * t_cap + 0.5 * a * t_cap ** 2 + v_max * (time_s - t_cap)
    return v0 * time_s + 0.5 * a * time_s * time_s

  def world_T_vehicle(self, road: scene_lib.Road, time_s: float) -> np.ndarray:
    s = self.arc_length(time_s)
    k = 2.0 * np.pi / self.wobble_period_m
    t = self.lane_t + self.wobble * np.sin(k * s + self.phase[0])
    dt_ds = self.wobble * k * np.cos(k * s + self.phase[0])
    x, y, heading = road.to_world(s, t)
    heading = float(heading) + float(np.arctan(dt_ds))
    pitch = roll = bounce = 0.0
    if self.jitter:
      w = 2.0 * np.pi * time_s
      pitch = np.radians(0.25 * np.sin(w * 0.9 + self.phase[1]) + 0.1 * np.sin(w * 2.3
                                                                               + self.phase[2]))
      roll = np.radians(0.2 * np.sin(w * 0.7 + self.phase[3]) + 0.08 * np.sin(w * 1.9
                                                                              + self.phase[4]))
      bounce = 0.01 * np.sin(w * 1.3 + self.phase[5])
    rot = _rot_z(heading) @ _rot_y(pitch) @ _rot_x(roll)
    return _pose(rot, (float(x), float(y), bounce))


class SyntheticSequence:
  """One synthetic clip: `len()`, `poses()`, `frame(i)`.

  Args:
    seed: scene seed (scene, traffic and trajectory).
    condition: 'day', 'dark', 'rain' or 'static'.
    num_frames: clip length (frames at `fps`).
    image_hw: (H, W) of the camera.
    K: [3,3] intrinsics for image_hw (default: KITTI-like, `default_intrinsics`).
    fps: frame rate (10 Hz like KITTI).
    with_lidar: render the LiDAR sweep in `frame()`.
    lidar: sensor model (HDL-64E-like by default).

  `frame(i)` returns a dict: `image` uint8 [H,W,3] RGB, `K` float64 [3,3], `cam_T_world`
  float64 [4,4], `depth` float32 [H,W] z-depth in metres (0 = sky or beyond 250 m), `sky` bool
  [H,W], `lidar_points` float32 [P,4] (x, y, z, intensity; LiDAR frame) and `cam_T_lidar`
  float64 [4,4] (with_lidar), `condition` str, and extras `dynamic` bool [H,W] (pixels on
  moving cars), `index` int, `timestamp` float seconds.
  """

  lidar_beams = 64

  def __init__(self, seed: int, condition: str = "day", num_frames: int = 24,
               image_hw: tuple[int, int] = (96, 128), K: np.ndarray | None = None,
               fps: float = 10.0, with_lidar: bool = True,
               lidar: lidar_sensor.LidarSpec | None = None):
    conditions_lib.condition_code(condition)
    if num_frames < 1:
      raise ValueError(f"num_frames: expected >= 1, found {num_frames}.")
    height, width = (int(v) for v in image_hw)
    if height < 2 or width < 2:
      raise ValueError(f"image_hw: expected (H, W) >= 2, found {image_hw}.")
    self.seed = int(seed)
    self.condition = condition
    self.num_frames = int(num_frames)
    self.image_hw = (height, width)
    self.K = default_intrinsics(self.image_hw) if K is None else np.asarray(K, np.float64)
    if self.K.shape != (3, 3) or not np.all(np.isfinite(self.K)) or self.K[0, 0] <= 0:
      raise ValueError(f"K: expected finite [3,3] intrinsics, found {K}.")
    self.fps = float(fps)
    self.with_lidar = with_lidar
    self.lidar_spec = lidar or lidar_sensor.LidarSpec()
    self.scene_id = f"synthetic/{self.seed}/{condition}"

  @functools.cached_property
  def scene(self) -> scene_lib.Scene:
    return scene_lib.Scene(self.seed)

  @functools.cached_property
  def trajectory(self) -> Trajectory:
    sc = self.scene
    static = self.condition == "static"
    return Trajectory(speed=0.0 if static else sc.ego_speed,
                      accel=0.0 if static else sc.ego_accel,
                      lane_t=-0.5 * sc.road.lane_width,
                      wobble=0.0 if static else sc.ego_lane_wobble,
                      wobble_period_m=10.0 * sc.ego_wobble_period,
                      phase=tuple(float(p) for p in sc.ego_phase), jitter=not static)

  @functools.cached_property
  def vehicle_T_cam(self) -> np.ndarray:
    rot = VEHICLE_R_CAM @ _rot_x(np.radians(self.scene.camera_pitch_deg))
    return _pose(rot, (CAMERA_FORWARD_M, 0.0, CAMERA_HEIGHT_M))

  @functools.cached_property
  def vehicle_T_lidar(self) -> np.ndarray:
    return _pose(np.eye(3), (LIDAR_FORWARD_M, 0.0, LIDAR_HEIGHT_M))

  @property
  def cam_T_lidar(self) -> np.ndarray:
    """[4,4] float64 LiDAR-to-camera calibration (constant over the clip)."""
    return cameras.invert_pose(self.vehicle_T_cam) @ self.vehicle_T_lidar

  def __len__(self) -> int:
    return self.num_frames

  def _check_index(self, i: int) -> int:
    if not -self.num_frames <= i < self.num_frames:
      raise IndexError(f"{self.scene_id}: frame {i} out of range for {self.num_frames} frames.")
    return int(i) % self.num_frames

  def timestamp(self, i: int) -> float:
    return self._check_index(i) / self.fps

  def world_T_vehicle(self, i: int) -> np.ndarray:
    return self.trajectory.world_T_vehicle(self.scene.road, self.timestamp(i))

  def cam_T_world(self, i: int) -> np.ndarray:
    """[4,4] float64 extrinsics of frame i (no rendering)."""
    return cameras.invert_pose(self.world_T_vehicle(i) @ self.vehicle_T_cam)

  def poses(self) -> np.ndarray:
    """[F,4,4] float64 cam_T_world of every frame."""
    return np.stack([self.cam_T_world(i) for i in range(self.num_frames)])

  @functools.cached_property
  def _cam_dirs(self) -> np.ndarray:
    return raycast.camera_directions(self.K, self.image_hw)

  @functools.cached_property
  def _lidar_dirs(self) -> np.ndarray:
    return raycast.spherical_directions(*self.lidar_spec.grid_angles())

  def _rng(self, i: int, stream: int) -> np.random.Generator:
    return np.random.default_rng([self.seed, i, conditions_lib.condition_code(self.condition),
                                  stream])

  def primitives(self, i: int) -> scene_lib.Primitives:
    """The primitives that can be visible from frame i (static chunks near the ego + traffic)."""
    s = self.trajectory.arc_length(self.timestamp(i))
    return self.scene.primitives(self.timestamp(i), s - 130.0, s + 260.0)

  def render_camera(self, i: int, prims: scene_lib.Primitives | None = None
                    ) -> dict[str, np.ndarray]:
    """Image, depth, sky and dynamic mask of frame i."""
    i = self._check_index(i)
    prims = self.primitives(i) if prims is None else prims
    world_T_cam = cameras.invert_pose(self.cam_T_world(i))
    grid = raycast.pinhole_grid(world_T_cam, self.K, self.image_hw, self._cam_dirs)
    hits = raycast.cast(grid, self.scene, prims)
    lam = hits.lam
    sky = hits.kind == raycast.KIND_SKY
    lam_safe = np.where(sky, 0.0, lam)
    points = grid.origin + lam_safe[..., None] * grid.dirs
    normals = raycast.surface_normals(grid, self.scene, prims, hits, points)
    ray_norm = np.linalg.norm(grid.dirs, axis=-1)
    view_unit = grid.dirs / ray_norm[..., None]
    dist = lam_safe * ray_norm
    focal = 0.5 * (self.K[0, 0] + self.K[1, 1])
    fp_iso = lam_safe / focal
    cos_inc = np.abs((normals * view_unit).sum(-1))
    # Footprint on the surface: the geometric mean of the across- and along-ray extents, a
    # compromise between blur and aliasing on grazing surfaces such as the road.
    fp = fp_iso / np.sqrt(np.maximum(cos_inc, 0.05))
    albedo, emit = materials.surface_albedo(grid, self.scene, prims, hits, points, normals, fp,
                                            fp_iso)
    sky_rgb = np.zeros(albedo.shape)
    if sky.any():
      sky_rgb[sky] = materials.sky_colour(view_unit[sky], self.scene.sun, self.seed)
    forward = world_T_cam[:3, 2]
    img = conditions_lib.compose(self.condition, albedo, emit, normals, np.where(sky, np.inf,
                                                                                 dist),
                                 hits.kind, sky_rgb, view_unit, self.scene.sun, forward,
                                 self._rng(i, 1))
    depth = np.where(~sky & (lam <= MAX_DEPTH_M), lam, 0.0).astype(np.float32)
    dynamic = (hits.kind == raycast.KIND_PRIM) & prims.dynamic[np.maximum(hits.prim, 0)]
    return {"image": (img * 255.0 + 0.5).astype(np.uint8), "depth": depth, "sky": sky,
            "dynamic": dynamic}

  def render_lidar(self, i: int, prims: scene_lib.Primitives | None = None) -> np.ndarray:
    """LiDAR points [P,4] float32 of frame i in the LiDAR frame."""
    i = self._check_index(i)
    prims = self.primitives(i) if prims is None else prims
    world_T_lidar = self.world_T_vehicle(i) @ self.vehicle_T_lidar
    return lidar_sensor.sweep(self.scene, prims, world_T_lidar, self.lidar_spec, self._rng(i, 2),
                              self.condition, self._lidar_dirs)

  def frame(self, i: int) -> dict[str, Any]:
    """Renders frame i (see the class docstring for the keys)."""
    i = self._check_index(i)
    prims = self.primitives(i)
    out: dict[str, Any] = {"index": i, "timestamp": self.timestamp(i), "K": self.K.copy(),
                           "cam_T_world": self.cam_T_world(i), "condition": self.condition}
    out.update(self.render_camera(i, prims))
    if self.with_lidar:
      out["lidar_points"] = self.render_lidar(i, prims)
      out["cam_T_lidar"] = self.cam_T_lidar
    return out

  def __getitem__(self, i: int) -> dict[str, Any]:
    return self.frame(i)
