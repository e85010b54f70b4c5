"""The shared exports of drivemvs_jax/visualize.py: the fused voxel cloud and depth.mp4."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest

from drivemvs_jax import visualize
from video_frames import read_rgb_frames

VOXEL = 0.5


def _pose(yaw: float, t) -> np.ndarray:
  """world_T_cam [4,4]: a rotation by `yaw` about the camera's y axis (down), then `t`."""
  c, s = np.cos(yaw), np.sin(yaw)
  pose = np.eye(4)
  pose[:3, :3] = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
  pose[:3, 3] = t
  return pose


def _reference(depths, K, poses, images, voxel):
  """Float64 fusion written out pixel by pixel: {voxel index: [x y z r g b] per point}."""
  fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
  cells = {}
  for depth, pose, image in zip(depths, poses, images):
    for v, u in zip(*np.nonzero(depth > 0)):
      z = float(depth[v, u])
      cam = np.array([(u + 0.5 - cx) / fx * z, (v + 0.5 - cy) / fy * z, z])
      world = pose[:3, :3] @ cam + pose[:3, 3]
      key = tuple(int(k) for k in np.floor(world / voxel))
      cells.setdefault(key, []).append(np.concatenate([world, image[v, u]]))
  return cells


def test_a_point_seen_from_two_frames_fuses_into_one_world_voxel():
  rng = np.random.default_rng(0)
  hw = (6, 8)
  K = np.array([[4.0, 0.0, 4.0], [0.0, 4.0, 3.0], [0.0, 0.0, 1.0]])
  # Frame 1 is frame 0 moved 1 m right: a point at 4 m moves 1 px left (fx * 1 m / 4 m).
  # Frame 2 looks elsewhere (turned and moved), so the grid is exercised off the axes too.
  poses = [_pose(0.0, [0.0, 0.0, 0.0]), _pose(0.0, [1.0, 0.0, 0.0]),
           _pose(0.3, [2.0, 0.1, -1.0])]
  depths = [rng.uniform(2.0, 9.0, hw) for _ in poses]
  depths[0][0, 0] = 0.0  # invalid: no point
  depths[0][2, 5] = depths[1][2, 4] = 4.0  # P, seen by frames 0 and 1
  P = np.array([(5.5 - 4.0) / 4.0 * 4.0, (2.5 - 3.0) / 4.0 * 4.0, 4.0])
  images = [rng.integers(0, 256, hw + (3,), dtype=np.uint8) for _ in poses]

  cloud = visualize.VoxelCloud(VOXEL)
  total = 0
  for depth, pose, image in zip(depths, poses, images):
    xyz, rgb = visualize.depth_to_points(depth, K, pose, image, dtype=np.float64)
    cloud.add(xyz, rgb)  # one frame at a time, as predict adds them
    total += xyz.shape[0]
  xyz, rgb = cloud.points()
  reference = _reference(depths, K, poses, images, VOXEL)
  assert len(cloud) == xyz.shape[0] == len(reference) < total == 3 * hw[0] * hw[1] - 1
  keys = sorted(reference)  # the cloud's order: voxel indices, lexicographic
  expected = np.stack([np.mean(reference[k], axis=0) for k in keys])
  np.testing.assert_allclose(xyz, expected[:, :3], rtol=1e-6, atol=1e-6)
  np.testing.assert_array_equal(rgb, np.round(expected[:, 3:]).astype(np.uint8))
  np.testing.assert_array_equal(cloud.counts, [len(reference[k]) for k in keys])
  # P's two observations (one per frame) are in one voxel: they count there together.
  cell = keys.index(tuple(int(k) for k in np.floor(P / VOXEL)))
  observed = np.array(reference[keys[cell]])[:, :3]
  assert np.sum(np.all(np.abs(observed - P) < 1e-9, axis=1)) == 2
  assert cloud.counts[cell] >= 2


def test_voxel_cloud_rejects_a_non_positive_voxel_and_points_beyond_its_span():
  with pytest.raises(ValueError, match="voxel: expected a size > 0"):
    visualize.VoxelCloud(0.0)
  cloud = visualize.VoxelCloud(0.2)
  cloud.add([[5.0e5, 4.0e6, 10.0]], [[1, 2, 3]])  # far from the world origin (UTM-like): fine
  cloud.add([[5.0e5 + 2.0e5, 4.0e6, 10.0]], [[1, 2, 3]])  # 1,000,000 voxels away: fine
  assert len(cloud) == 2
  with pytest.raises(ValueError, match=r"span more than 1048576 voxels of 0\.2 m"):
    cloud.add([[5.0e5 + 2.2e5, 4.0e6, 10.0]], [[1, 2, 3]])  # 1,100,000 voxels away


def _frames(count, hw=(34, 48)):
  """Distinct frames: a bright square that moves to the right, on grey."""
  frames = []
  for i in range(count):
    frame = np.full(hw + (3,), 60, np.uint8)
    frame[8:24, 4 * i:4 * i + 16] = (250, 200, 30)
    frames.append(frame)
  return frames


def test_video_without_imageio_ffmpeg_is_mp4v_with_one_warning(tmp_path, monkeypatch, caplog):
  monkeypatch.setattr(visualize, "h264_backend", lambda: None)
  frames = _frames(6)
  with caplog.at_level(logging.WARNING, logger="drivemvs_jax.visualize"):
    with visualize.VideoWriter(tmp_path / "depth.mp4", fps=10) as video:
      for frame in frames:
        video.write(frame)
  assert video.codec == visualize.MP4V and video.frames == 6
  warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
  assert len(warnings) == 1 and 'pip install -e ".[video]"' in warnings[0], warnings
  cap = cv2.VideoCapture(str(tmp_path / "depth.mp4"))
  fourcc = int(cap.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little").decode().lower()
  cap.release()
  assert fourcc in ("mp4v", "fmp4"), fourcc  # FFmpeg reports MPEG-4 Part 2 as FMP4
  read = read_rgb_frames(tmp_path / "depth.mp4")
  assert len(read) == 6 and all(f.shape == (34, 48, 3) for f in read)
  # Each decoded frame is its own picture (the square moves 4 px a frame).
  for i, frame in enumerate(read):
    errors = [np.abs(frame.astype(float) - f).mean() for f in frames]
    assert int(np.argmin(errors)) == i, errors


def test_video_with_imageio_ffmpeg_is_h264(tmp_path, caplog):
  backend = visualize.h264_backend()
  if backend is None:
    pytest.skip("imageio-ffmpeg is not installed (pip install -e '.[video]'); the mp4v "
                "fallback is tested above")
  frames = _frames(5, hw=(33, 47))  # odd: padded to 34x48 for 4:2:0
  with caplog.at_level(logging.WARNING, logger="drivemvs_jax.visualize"):
    with visualize.VideoWriter(tmp_path / "depth.mp4", fps=10) as video:
      for frame in frames:
        video.write(frame)
  assert video.codec == visualize.H264 and not caplog.records
  reader = backend.read_frames(str(tmp_path / "depth.mp4"))
  meta = next(reader)
  assert meta["codec"] == "h264" and tuple(meta["size"]) == (48, 34)
  assert sum(1 for _ in reader) == 5
  read = read_rgb_frames(tmp_path / "depth.mp4")
  assert len(read) == 5 and all(f.shape == (34, 48, 3) for f in read)
  for i, frame in enumerate(read):
    assert np.abs(frame[:33, :47].astype(float) - frames[i]).mean() < 3.0
    assert np.abs(frame[33:].astype(float)).max() < 40 and np.abs(frame[:, 47:]).max() < 40
