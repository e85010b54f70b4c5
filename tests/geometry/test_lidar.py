"""Tests of the LiDAR prompt tools (drivemvs_jax.geometry.lidar) against brute-force references."""
import numpy as np
import pytest

from drivemvs_jax.geometry import lidar

K = np.array([[60.0, 0.0, 48.0], [0.0, 60.0, 32.0], [0.0, 0.0, 1.0]])
HW = (64, 96)


def _brute_force_depth(points, K, hw):
  """Per-point loop in float64: pixel floor(u), floor(v); nearest wins."""
  out = np.zeros(hw)
  for x, y, z in points:
    if z <= 1e-3:
      continue
    u = K[0, 0] * x / z + K[0, 2]
    v = K[1, 1] * y / z + K[1, 2]
    c, r = int(np.floor(u)), int(np.floor(v))
    if 0 <= r < hw[0] and 0 <= c < hw[1] and (out[r, c] == 0 or z < out[r, c]):
      out[r, c] = z
  return out


def test_project_points_to_depth_matches_brute_force():
  rng = np.random.default_rng(0)
  pts = np.stack([rng.uniform(-30, 30, 3000), rng.uniform(-20, 20, 3000),
                  rng.uniform(-5, 40, 3000)], -1)
  got = lidar.project_points_to_depth(pts, K, HW)
  np.testing.assert_allclose(got, _brute_force_depth(pts, K, HW), rtol=1e-6)
  assert got.dtype == np.float32 and got.shape == HW


def test_projection_pixel_convention_and_zbuffer():
  z = 10.0
  # u = 60 * x / 10 + 48: x chosen so that u = 50.999 -> col 50, u = 51.0 -> col 51.
  def point(u, v, depth):
    return [(u - 48.0) * depth / 60.0, (v - 32.0) * depth / 60.0, depth]
  pts = np.array([point(50.999, 10.2, z), point(51.0, 10.2, z + 1), point(51.5, 10.7, z - 2),
                  point(-0.01, 5.0, z), point(96.0, 5.0, z), point(20.0, 20.0, -z)])
  d = lidar.project_points_to_depth(pts, K, HW)
  assert d[10, 50] == pytest.approx(z)
  assert d[10, 51] == pytest.approx(z - 2)  # nearest of the two points in pixel (10, 51)
  assert np.count_nonzero(d) == 2           # off-image and behind-camera points dropped


def test_lidar_to_prompt_is_transform_then_project():
  rng = np.random.default_rng(1)
  pts_l = np.stack([rng.uniform(2, 40, 500), rng.uniform(-10, 10, 500),
                    rng.uniform(-2, 1, 500), rng.uniform(0, 1, 500)], -1)
  cam_T_lidar = np.eye(4)
  cam_T_lidar[:3, :3] = lidar.CAM_R_LIDAR_ALIGNED
  cam_T_lidar[:3, 3] = [0.0, -0.08, -0.27]
  pc = pts_l[:, :3] @ cam_T_lidar[:3, :3].T + cam_T_lidar[:3, 3]
  np.testing.assert_array_equal(lidar.lidar_to_prompt(pts_l, cam_T_lidar, K, HW),
                                lidar.project_points_to_depth(pc, K, HW, min_depth=0.1))
  # Forward in the LiDAR frame (x) is depth in the camera.
  np.testing.assert_allclose(pc[:, 2], pts_l[:, 0] - 0.27)


def _sweep(table_deg, n_az=400, seed=0, elev_noise_deg=0.02):
  """Points on every beam of `table_deg` at random ranges, shuffled (no ring index)."""
  rng = np.random.default_rng(seed)
  beam = np.repeat(np.arange(len(table_deg)), n_az)
  el = np.radians(np.asarray(table_deg)[beam] + rng.normal(0, elev_noise_deg, beam.size))
  az = rng.uniform(-np.pi, np.pi, beam.size)
  r = rng.uniform(3.0, 80.0, beam.size)
  pts = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el),
                  rng.uniform(size=beam.size)], -1)
  order = rng.permutation(beam.size)
  return pts[order].astype(np.float32), beam[order]


def test_beam_ids_from_elevation_recovers_rings():
  pts, beam = _sweep(lidar.HDL64E_ELEVATIONS_DEG)
  np.testing.assert_array_equal(lidar.beam_ids_from_elevation(pts, 64), beam)
  np.testing.assert_array_equal(lidar.beam_ids_from_elevation(pts, lidar.HDL64E_ELEVATIONS_DEG),
                                beam)


@pytest.mark.parametrize("keep", [32, 16, 8, 4])
def test_downsample_beams_gives_exactly_k_bands(keep):
  pts, beam = _sweep(lidar.HDL64E_ELEVATIONS_DEG, n_az=100)
  out, mask = lidar.downsample_beams(pts, keep, 64, return_mask=True)
  kept = np.unique(beam[mask])
  assert kept.size == keep
  np.testing.assert_array_equal(kept, np.arange(0, 64, 64 // keep))
  # Every point of a kept beam survives, nothing else does.
  np.testing.assert_array_equal(mask, np.isin(beam, kept))
  assert out.shape == (mask.sum(), 4)


def test_occlude_bottom_up_removes_lowest_beams_first():
  pts, beam = _sweep(lidar.HDL64E_ELEVATIONS_DEG, n_az=50)
  for ratio, removed in ((0.0, 0), (0.25, 16), (0.5, 32), (1.0, 64)):
    _, mask = lidar.occlude_bottom_up(pts, ratio, 64, return_mask=True)
    np.testing.assert_array_equal(mask, beam >= removed)
  # After downsampling to 16 beams, ratios count the beams that are left.
  sparse, sparse_mask = lidar.downsample_beams(pts, 16, 64, return_mask=True)
  _, mask = lidar.occlude_bottom_up(sparse, 0.25, 16, return_mask=True)
  assert np.unique(beam[sparse_mask][mask]).min() == 16  # beams 0, 4, 8, 12 gone
  with pytest.raises(ValueError, match="ratio"):
    lidar.occlude_bottom_up(pts, 1.5)


def test_blind_views_only_clears_chosen_views():
  prompts = np.random.default_rng(0).uniform(1, 50, (2, 3, 8, 10)).astype(np.float32)
  out = lidar.blind_views(prompts, [0, 2])
  assert np.all(out[:, [0, 2]] == 0)
  np.testing.assert_array_equal(out[:, 1], prompts[:, 1])
  assert np.all(prompts > 0)  # input untouched


def _dense_scene_depth():
  """A street-like dense depth: ground plane 1.65 m below the camera, a wall at 30 m, a box."""
  h, w = 96, 160
  k = np.array([[80.0, 0, 80.0], [0, 80.0, 48.0], [0, 0, 1.0]])
  ys, xs = np.mgrid[0:h, 0:w] + 0.5
  ray_y = (ys - k[1, 2]) / k[1, 1]
  ground = np.where(ray_y > 1e-3, 1.65 / np.maximum(ray_y, 1e-3), np.inf)
  depth = np.minimum(ground, 30.0)
  box = (xs > 30) & (xs < 60) & (ys > 30) & (ys < 70)
  depth = np.where(box, np.minimum(depth, 8.0), depth)
  return depth.astype(np.float32), k


def _noiseless_cfg(beams):
  return dict(beams_range=(beams, beams), elevation_range_deg=(-25.0, 10.0),
              shift_jitter_deg=0.0, angle_jitter_deg=0.0, mount_offset_m=(0.0, 0.0, 0.0),
              mount_shift_m=0.0, mount_rot_deg=0.0, noise_std_m=0.0, noise_std_rel=0.0,
              dropout=0.0, outlier_frac=0.0, edge_perturb=0.0, azimuth_step_deg=0.5)


@pytest.mark.parametrize("beams", [8, 16, 32])
def test_synthesis_is_line_structured_with_configured_beams(beams):
  depth, k = _dense_scene_depth()
  prompt, info = lidar.synthesize_lidar_from_depth(depth, k, 0, _noiseless_cfg(beams),
                                                   return_info=True)
  assert info["num_beams"] == beams
  # The sensor sits at the camera: every return is the exact depth of its own pixel.
  valid = prompt > 0
  np.testing.assert_allclose(prompt[valid], depth[valid], rtol=1e-5)
  # Returns lie on exactly `beams` elevation bands (all beams fall inside this field of view).
  el = lidar.elevation_deg(info["points_lidar"])
  nearest = np.abs(el[:, None] - info["beam_elevations_deg"][None]).argmin(1)
  assert np.unique(nearest).size == beams
  tol = np.degrees(0.55 / k[1, 1])
  assert np.all(np.abs(el - info["beam_elevations_deg"][nearest]) <= tol + 1e-9)
  # Line structure: each image column holds at most one return per beam.
  assert valid.sum(axis=0).max() <= beams


def test_synthesis_point_count_follows_beams():
  depth, k = _dense_scene_depth()
  counts = [np.count_nonzero(lidar.synthesize_lidar_from_depth(depth, k, 0, _noiseless_cfg(b)))
            for b in (8, 16, 32)]
  assert counts[0] * 1.6 < counts[1] and counts[1] * 1.6 < counts[2]


def test_synthesis_default_knobs_deterministic_and_noisy():
  depth, k = _dense_scene_depth()
  a = lidar.synthesize_lidar_from_depth(depth, k, np.random.default_rng(5))
  b = lidar.synthesize_lidar_from_depth(depth, k, np.random.default_rng(5))
  c = lidar.synthesize_lidar_from_depth(depth, k, np.random.default_rng(6))
  np.testing.assert_array_equal(a, b)
  assert not np.array_equal(a, c)
  assert np.all(np.isfinite(a)) and np.count_nonzero(a) > 50
  valid = a > 0
  rel = np.abs(a[valid] - depth[valid]) / depth[valid]
  assert 0 < np.median(rel) < 0.05  # noisy, but mostly close to the surface


def test_synthesis_knobs_dropout_and_outliers():
  depth, k = _dense_scene_depth()
  cfg = _noiseless_cfg(16)
  assert np.count_nonzero(lidar.synthesize_lidar_from_depth(depth, k, 0, {**cfg, "dropout": 1.0})
                          ) == 0
  clean, info = lidar.synthesize_lidar_from_depth(depth, k, 0, cfg, return_info=True)
  out = lidar.synthesize_lidar_from_depth(depth, k, 0, {**cfg, "outlier_frac": 1.0,
                                                        "outlier_scale": (0.5, 0.5)})
  # All ranges halved: depths halve too (sensor at the camera centre).
  np.testing.assert_allclose(np.sort(out[out > 0]), np.sort(clean[clean > 0] * 0.5), rtol=1e-5)


def test_synthesis_config_errors_name_the_key():
  depth, k = _dense_scene_depth()
  with pytest.raises(ValueError, match="beams_rang"):
    lidar.synthesize_lidar_from_depth(depth, k, 0, {"beams_rang": (8, 8)})
  with pytest.raises(ValueError, match="dropout"):
    lidar.LidarSynthesisConfig(dropout=2.0)


def test_sensor_draw_then_simulation_is_the_one_call_stream():
  depth, k = _dense_scene_depth()
  for seed in (0, 3):
    whole, info = lidar.synthesize_lidar_from_depth(depth, k, seed, return_info=True)
    rng = np.random.default_rng(seed)
    sensor = lidar.sample_virtual_sensor(rng)
    split = lidar.simulate_lidar(depth, k, sensor, rng)
    np.testing.assert_array_equal(whole, split)
    assert info["sensor"] == sensor and info["num_beams"] == sensor.num_beams


def test_a_given_sensor_fixes_the_scan_pattern_and_noise_stays_per_frame():
  depth, k = _dense_scene_depth()
  sensor = lidar.sample_virtual_sensor(7)
  lo, hi = lidar.LidarSynthesisConfig().beams_range
  assert lo <= sensor.num_beams <= hi
  np.testing.assert_array_equal(np.sort(sensor.beam_elevations_deg), sensor.beam_elevations_deg)
  infos = [lidar.synthesize_lidar_from_depth(depth, k, s, sensor=sensor, return_info=True)
           for s in (1, 2)]
  for _, info in infos:
    np.testing.assert_array_equal(info["beam_elevations_deg"], sensor.beam_elevations_deg)
    np.testing.assert_array_equal(info["cam_T_lidar"], sensor.cam_T_lidar())
  # Same sensor, other frame rng: the same lines, other per-return noise and dropouts.
  (a, _), (b, _) = infos
  assert not np.array_equal(a, b)
  # Without per-return effects the sensor alone decides the prompt: any frame rng gives it.
  quiet = dict(noise_std_m=0.0, noise_std_rel=0.0, dropout=0.0, outlier_frac=0.0,
               edge_perturb=0.0)
  c, d = (lidar.synthesize_lidar_from_depth(depth, k, s, quiet, sensor=sensor) for s in (1, 2))
  np.testing.assert_array_equal(c, d)
  assert np.count_nonzero(c) > 100
  # Without a sensor each call draws its own: the fans differ.
  fans = [lidar.synthesize_lidar_from_depth(depth, k, s, return_info=True)[1][
      "beam_elevations_deg"] for s in (1, 2)]
  assert fans[0].shape != fans[1].shape or not np.array_equal(fans[0], fans[1])


def test_sensor_mount_is_a_rigid_pose_near_the_nominal_offset():
  cfg = lidar.LidarSynthesisConfig()
  for seed in range(5):
    pose = lidar.sample_virtual_sensor(seed, cfg).cam_T_lidar(cfg)
    np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(pose[:3, :3]) > 0
    assert np.all(np.abs(pose[:3, 3] - cfg.mount_offset_m) <= cfg.mount_shift_m + 1e-12)
