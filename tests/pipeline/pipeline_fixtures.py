"""An analytic test world for the pipeline tests: a textured tilted plane seen by a moving camera.

Images, depth and LiDAR are exact closed forms (ray-plane intersection), so photo-consistency
and projection checks have an independent reference. Written as clip folders with
`clip_folder.write_clip`.
"""

from __future__ import annotations

import pathlib

import numpy as np

from drivemvs_jax.data import clip_folder
from drivemvs_jax.geometry import lidar

# Plane n . X = d in world coordinates (world = camera 0, OpenCV axes).
PLANE_N = np.array([0.25, -0.1, -1.0]) / np.linalg.norm([0.25, -0.1, -1.0])
PLANE_D = float(PLANE_N @ np.array([0.0, 0.0, 9.0]))


def texture(points: np.ndarray) -> np.ndarray:
  """Smooth RGB in [0.1, 0.9] of world points `[...,3]` (varies along the plane)."""
  x, y, z = points[..., 0], points[..., 1], points[..., 2]
  r = 0.5 + 0.4 * np.sin(1.3 * x + 0.4 * z)
  g = 0.5 + 0.4 * np.sin(1.1 * y - 0.3 * x + 1.0)
  b = 0.5 + 0.4 * np.cos(0.9 * x + 0.8 * y)
  return np.stack([r, g, b], -1)


def camera_pose(k: int, speed: float) -> np.ndarray:
  """cam_T_world of frame k: moving right/forward with a slight yaw."""
  yaw = 0.02 * k * (speed > 0)
  c, s = np.cos(yaw), np.sin(yaw)
  world_T_cam = np.eye(4)
  world_T_cam[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
  world_T_cam[:3, 3] = [0.35 * speed * k, 0.0, 0.2 * speed * k]
  return np.linalg.inv(world_T_cam)


def render(cam_T_world: np.ndarray, K: np.ndarray, hw: tuple[int, int]):
  """(image uint8 [H,W,3], depth float32 [H,W]) of the plane from one camera."""
  h, w = hw
  world_T_cam = np.linalg.inv(cam_T_world)
  xs, ys = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
  rays_cam = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(K).T
  rays = rays_cam @ world_T_cam[:3, :3].T
  origin = world_T_cam[:3, 3]
  s = (PLANE_D - PLANE_N @ origin) / (rays @ PLANE_N)
  points = origin + s[..., None] * rays
  depth = (s * rays_cam[..., 2]).astype(np.float32)
  image = (texture(points) * 255 + 0.5).astype(np.uint8)
  return image, depth


CAM_T_LIDAR = np.eye(4)
CAM_T_LIDAR[:3, :3] = lidar.CAM_R_LIDAR_ALIGNED
CAM_T_LIDAR[:3, 3] = [0.0, 0.08, 0.27]


def write_plane_clip(out_dir: pathlib.Path, num_frames: int = 8, hw=(48, 64),
                     speed: float = 1.0, with_lidar: bool = True, condition: str = "day"
                     ) -> pathlib.Path:
  """A clip folder of the plane world (depth, sky=False, LiDAR from a point grid)."""
  K = np.array([[0.9 * hw[1], 0, hw[1] / 2], [0, 0.9 * hw[1], hw[0] / 2], [0, 0, 1.0]])
  frames = []
  for k in range(num_frames):
    pose = camera_pose(k, speed)
    image, depth = render(pose, K, hw)
    frame = {"image": image, "K": K, "cam_T_world": pose, "depth": depth,
             "condition": condition}
    if with_lidar:
      ys, xs = np.mgrid[1:hw[0]:3, 0:hw[1]:2]
      d = depth[ys, xs]
      cam = np.stack([(xs + 0.5 - K[0, 2]) / K[0, 0] * d, (ys + 0.5 - K[1, 2]) / K[1, 1] * d, d],
                     -1).reshape(-1, 3)
      pts = (cam - CAM_T_LIDAR[:3, 3]) @ CAM_T_LIDAR[:3, :3]
      frame["lidar_points"] = pts.astype(np.float32)
      frame["cam_T_lidar"] = CAM_T_LIDAR
    frames.append(frame)
  return clip_folder.write_clip(out_dir, frames, depth_scale=1000.0)
