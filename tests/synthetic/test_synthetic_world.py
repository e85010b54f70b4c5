"""Geometric and photometric truth of the synthetic driving world, determinism, conditions."""
import cv2
import numpy as np
import pytest

from drivemvs_jax.data.synthetic import LidarSpec
from drivemvs_jax.data.synthetic import SyntheticSequence
from drivemvs_jax.data.synthetic import scene as scene_lib
from drivemvs_jax.geometry import lidar

HW = (96, 128)
SEED = 3  # a curved road, ego at ~7.8 m/s


def _interp_depth(depth, u, v, max_ratio=1.1):
  """Bilinear inverse-depth lookup at continuous (u, v) (+0.5 convention); exact on planes."""
  h, w = depth.shape
  x, y = u - 0.5, v - 0.5
  x0 = np.clip(np.floor(x).astype(int), 0, w - 2)
  y0 = np.clip(np.floor(y).astype(int), 0, h - 2)
  inside = (x >= 0) & (y >= 0) & (x < w - 1) & (y < h - 1)
  fx, fy = x - x0, y - y0
  q = np.stack([depth[y0, x0], depth[y0, x0 + 1], depth[y0 + 1, x0], depth[y0 + 1, x0 + 1]])
  ok = inside & (q > 0).all(0)
  ok &= q.max(0) < max_ratio * np.maximum(q.min(0), 1e-6)  # one surface under the 4 taps
  inv = 1.0 / np.maximum(q, 1e-6)
  inv_i = (inv[0] * (1 - fx) + inv[1] * fx) * (1 - fy) + (inv[2] * (1 - fx) + inv[3] * fx) * fy
  return 1.0 / inv_i, ok


@pytest.fixture(scope="module")
def day():
  seq = SyntheticSequence(SEED, "day", num_frames=4, image_hw=HW)
  return seq, [seq.frame(0), seq.frame(1)]


def _backproject(depth, K, mask):
  ys, xs = np.nonzero(mask)
  pix = np.stack([xs + 0.5, ys + 0.5, np.ones(xs.size)], -1)
  return (pix @ np.linalg.inv(K).T) * depth[ys, xs, None].astype(np.float64), ys, xs


def test_frame_keys_and_scale(day):
  seq, (f0, _) = day
  assert f0["image"].dtype == np.uint8 and f0["image"].shape == HW + (3,)
  assert f0["depth"].dtype == np.float32 and f0["sky"].dtype == bool
  assert f0["lidar_points"].dtype == np.float32 and f0["lidar_points"].shape[1] == 4
  assert f0["cam_T_world"].shape == (4, 4) and f0["condition"] == "day"
  # Camera 1.65 m above the road (world z up), looking along the road.
  world_T_cam = np.linalg.inv(f0["cam_T_world"])
  assert world_T_cam[2, 3] == pytest.approx(1.65, abs=0.05)
  valid = f0["depth"] > 0
  assert not np.any(valid & f0["sky"])
  assert 0.01 < f0["sky"].mean() < 0.6
  assert 3.0 < np.median(f0["depth"][valid]) < 80.0
  # The bottom image row sees the road: z = h * f / (v - cy).
  v = HW[0] - 0.5
  expected = 1.65 * seq.K[1, 1] / (v - seq.K[1, 2])
  assert np.median(f0["depth"][-1]) == pytest.approx(expected, rel=0.05)


def test_depth_reprojects_between_frames(day):
  seq, (f0, f1) = day
  moved = np.linalg.norm((f1["cam_T_world"] @ np.linalg.inv(f0["cam_T_world"]))[:3, 3])
  assert moved > 0.5  # real parallax between the frames
  mask = (f0["depth"] > 0) & ~f0["dynamic"]
  pts0, _, _ = _backproject(f0["depth"], seq.K, mask)
  pts1 = lidar.transform_points(f1["cam_T_world"] @ np.linalg.inv(f0["cam_T_world"]), pts0)
  z = pts1[:, 2]
  u = seq.K[0, 0] * pts1[:, 0] / z + seq.K[0, 2]
  v = seq.K[1, 1] * pts1[:, 1] / z + seq.K[1, 2]
  d1, ok = _interp_depth(np.where(f1["dynamic"], 0, f1["depth"]), u, v)
  ok &= z > 0
  assert ok.sum() > 0.5 * mask.sum()
  rel = np.abs(z[ok] - d1[ok]) / d1[ok]
  assert np.median(rel) < 0.005
  assert np.mean(rel < 0.01) > 0.8  # the rest: occlusions and depth edges


def test_lidar_agrees_with_depth(day):
  seq, (f0, _) = day
  pc = lidar.transform_points(f0["cam_T_lidar"], f0["lidar_points"])
  pc = pc[pc[:, 2] > 0.5]
  u = seq.K[0, 0] * pc[:, 0] / pc[:, 2] + seq.K[0, 2]
  v = seq.K[1, 1] * pc[:, 1] / pc[:, 2] + seq.K[1, 2]
  d, ok = _interp_depth(f0["depth"], u, v)
  assert ok.sum() > 1000
  rel = np.abs(pc[ok, 2] - d[ok]) / d[ok]
  assert np.median(rel) < 0.005
  # The calibration is a KITTI-like offset: LiDAR 27 cm behind, 8 cm above the camera.
  lidar_in_cam = f0["cam_T_lidar"][:3, 3]
  np.testing.assert_allclose(lidar_in_cam, [0.0, -0.08, -0.27], atol=0.03)


def test_lidar_has_64_hdl_beams(day):
  _, (f0, _) = day
  pts = f0["lidar_points"]
  table = lidar.HDL64E_ELEVATIONS_DEG
  ids = lidar.beam_ids_from_elevation(pts, 64)
  np.testing.assert_array_equal(ids, lidar.beam_ids_from_elevation(pts, table))
  # Range noise is radial, so elevations sit exactly on the table.
  assert np.abs(lidar.elevation_deg(pts) - table[ids]).max() < 1e-3
  assert np.unique(ids).size == 64
  for keep in (32, 16, 8, 4):
    sparse = lidar.downsample_beams(pts, keep, 64)
    bands = np.unique(lidar.beam_ids_from_elevation(sparse, table))
    assert bands.size == keep
  # Bottom-up occlusion removes the lowest beams first.
  kept = lidar.occlude_bottom_up(pts, 0.25, 64)
  assert lidar.elevation_deg(kept).min() > table[15]
  assert np.all(np.isin(lidar.beam_ids_from_elevation(kept, table), np.arange(16, 64)))


def _reproject(seq, f0, f1, depth_scale, mask):
  """Continuous (u, v) in frame 1 and depth of frame-0 pixels `mask` at depth0 * depth_scale."""
  pts0, ys, xs = _backproject(f0["depth"] * depth_scale, seq.K, mask)
  pts1 = lidar.transform_points(f1["cam_T_world"] @ np.linalg.inv(f0["cam_T_world"]), pts0)
  z = np.maximum(pts1[:, 2], 1e-3)
  u = seq.K[0, 0] * pts1[:, 0] / z + seq.K[0, 2]
  v = seq.K[1, 1] * pts1[:, 1] / z + seq.K[1, 2]
  return u, v, z, ys, xs


def _warp(img1, u, v, ys, xs):
  """Frame-1 image sampled at (u, v) for frame-0 pixels (ys, xs); -1 outside."""
  map_x = np.full(img1.shape[:2], -10, np.float32)
  map_y = np.full(img1.shape[:2], -10, np.float32)
  map_x[ys, xs], map_y[ys, xs] = u - 0.5, v - 0.5
  return cv2.remap(img1, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                   borderValue=(-1, -1, -1))


def test_photometric_consistency(day):
  """Warping frame 1 into frame 0 with the true depth matches far better than with depth x 1.2.

  Compared on static, co-visible, textured pixels where the wrong depth moves the sample by more
  than a pixel (textureless surfaces are deliberately ambiguous).
  """
  seq, (f0, f1) = day
  img0 = f0["image"].astype(np.float32) / 255.0
  img1 = f1["image"].astype(np.float32) / 255.0
  mask = (f0["depth"] > 0) & ~f0["dynamic"]
  u, v, z, ys, xs = _reproject(seq, f0, f1, 1.0, mask)
  d1, ok = _interp_depth(np.where(f1["dynamic"], 0, f1["depth"]), u, v)
  covis = ok & (np.abs(z - d1) < 0.01 * d1)
  ub, vb, _, _, _ = _reproject(seq, f0, f1, 1.2, mask)
  gray = img0.mean(-1)
  grad = np.hypot(cv2.Sobel(gray, cv2.CV_32F, 1, 0), cv2.Sobel(gray, cv2.CV_32F, 0, 1))
  sel = covis & (np.hypot(ub - u, vb - v) > 1.0) & (grad[ys, xs] > 0.1)
  assert sel.sum() > 300
  good = _warp(img1, u, v, ys, xs)
  bad = _warp(img1, ub, vb, ys, xs)
  sel &= (bad[ys, xs, 0] >= 0) & (good[ys, xs, 0] >= 0)
  err_good = np.abs(good[ys, xs] - img0[ys, xs])[sel].mean()
  err_bad = np.abs(bad[ys, xs] - img0[ys, xs])[sel].mean()
  assert err_good < 0.5 * err_bad
  assert err_good < 0.02


def test_static_condition_has_identical_poses():
  poses = SyntheticSequence(SEED, "static", num_frames=6, image_hw=HW).poses()
  for p in poses[1:]:
    np.testing.assert_array_equal(p, poses[0])
  moving = SyntheticSequence(SEED, "day", num_frames=6, image_hw=HW).poses()
  assert np.linalg.norm(moving[5][:3, 3] - moving[0][:3, 3]) > 1.0


def test_speeds_and_turns_are_plausible():
  speeds = []
  for seed in range(12):
    poses = SyntheticSequence(seed, "day", num_frames=11, image_hw=HW).poses()
    centres = np.stack([np.linalg.inv(p)[:3, 3] for p in poses])
    step = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    speeds.append(step.max() * 10.0)
    assert np.all(step <= 1.7)  # <= ~16 m/s at 10 Hz
  assert min(speeds) < 3.0 and max(speeds) > 10.0
  curvatures = [scene_lib.Scene(seed).road.curvature for seed in range(12)]
  assert any(c == 0 for c in curvatures) and any(c != 0 for c in curvatures)


@pytest.fixture(scope="module")
def per_condition():
  out = {}
  for cond in ("day", "dark", "rain"):
    seq = SyntheticSequence(11, cond, num_frames=2, image_hw=(64, 96), with_lidar=False)
    out[cond] = seq.frame(1)
  return out


def test_conditions_differ_only_photometrically(per_condition):
  day = per_condition["day"]
  for cond in ("dark", "rain"):
    other = per_condition[cond]
    np.testing.assert_array_equal(other["depth"], day["depth"])
    np.testing.assert_array_equal(other["sky"], day["sky"])
    np.testing.assert_array_equal(other["cam_T_world"], day["cam_T_world"])
    diff = np.abs(other["image"].astype(float) - day["image"].astype(float)).mean()
    assert diff > 10.0, cond
  assert per_condition["dark"]["image"].mean() < 0.5 * day["image"].mean()
  # Rain lowers contrast.
  assert per_condition["rain"]["image"].std() < day["image"].std()


def test_determinism_and_seed_dependence():
  a = SyntheticSequence(21, "rain", num_frames=3, image_hw=(48, 64))
  b = SyntheticSequence(21, "rain", num_frames=3, image_hw=(48, 64))
  fb2 = b.frame(2)  # other order, other instance
  fa2 = a.frame(2)
  for key in ("image", "depth", "sky", "lidar_points", "cam_T_world"):
    np.testing.assert_array_equal(fa2[key], fb2[key])
  c = SyntheticSequence(22, "rain", num_frames=3, image_hw=(48, 64), with_lidar=False).frame(2)
  assert not np.array_equal(c["depth"], fa2["depth"])


def test_images_have_texture_and_flat_regions(day):
  """Matching has signal on much of the image, and some surfaces are deliberately flat."""
  _, (f0, _) = day
  gray = cv2.GaussianBlur(f0["image"].astype(np.float32).mean(-1), (0, 0), 0.7)
  grad = np.hypot(cv2.Sobel(gray, cv2.CV_32F, 1, 0), cv2.Sobel(gray, cv2.CV_32F, 0, 1))
  ground = ~f0["sky"]
  assert np.mean(grad[ground] > 20.0) > 0.2
  assert np.mean(grad[ground] < 4.0) > 0.1


@pytest.mark.parametrize("seed", [3, 8])
def test_culling_matches_brute_force(seed):
  """Footprint culling (camera and LiDAR grids) changes nothing against testing every ray."""
  from drivemvs_jax.data.synthetic import raycast
  spec = LidarSpec(azimuth_step_deg=1.0)
  seq = SyntheticSequence(seed, "day", num_frames=3, image_hw=(48, 64), lidar=spec)
  prims = seq.primitives(2)
  world_T_cam = np.linalg.inv(seq.cam_T_world(2))
  elev, az = spec.grid_angles()
  grids = [raycast.pinhole_grid(world_T_cam, seq.K, (48, 64)),
           raycast.spherical_grid(seq.world_T_vehicle(2) @ seq.vehicle_T_lidar, elev, az)]
  elev, az = LidarSpec(azimuth_step_deg=1.0, azimuth_range_deg=(-150.0, 100.0)).grid_angles()
  grids.append(raycast.spherical_grid(seq.world_T_vehicle(2) @ seq.vehicle_T_lidar, elev, az))
  for grid in grids:
    fast = raycast.cast(grid, seq.scene, prims)
    slow = raycast.cast(grid, seq.scene, prims, cull=False)
    np.testing.assert_array_equal(fast.lam, slow.lam)
    np.testing.assert_array_equal(fast.prim, slow.prim)
    assert (fast.kind == raycast.KIND_PRIM).mean() > 0.05


def test_poses_without_rendering_and_pickling(day):
  import pickle
  seq, (f0, f1) = day
  poses = seq.poses()
  np.testing.assert_array_equal(poses[0], f0["cam_T_world"])
  np.testing.assert_array_equal(poses[1], f1["cam_T_world"])
  clone = pickle.loads(pickle.dumps(seq))  # data-pipeline workers receive sequences this way
  np.testing.assert_array_equal(clone.frame(1)["depth"], f1["depth"])


def test_bad_arguments():
  with pytest.raises(ValueError, match="condition"):
    SyntheticSequence(0, "fog")
  with pytest.raises(IndexError):
    SyntheticSequence(0, num_frames=2).frame(2)
