"""Tests for drivemvs_jax.metrics: hand-computed values, numpy/jnp agreement, averaging, TAE."""

import csv

import jax
import numpy as np
import pytest

from drivemvs_jax import metrics
from drivemvs_jax.geometry import cameras


def test_per_image_metrics_hand_computed():
  # The 0.3 m pixel is below the 0.5 m validity threshold.
  gt = np.array([[1.0, 2.0], [4.0, 0.3]])
  pred = np.array([[1.5, 2.0], [2.0, 9.0]])
  m = metrics.depth_metrics(pred, gt)
  # errors gt - pred: -0.5, 0, 2; ratios: 1.5, 1, 2.
  expected = {
      "mae": 2.5 / 3,
      "abs_rel": 100 * (0.5 + 0 + 0.5) / 3,
      "tau": 100 / 3,
      "delta2": 200 / 3,
      "delta3": 200 / 3,
      "rmse": np.sqrt((0.25 + 4.0) / 3),
      "sq_rel": (0.25 + 1.0) / 3,
      "valid_px": 3,
  }
  for k, v in expected.items():
    np.testing.assert_allclose(m[k], v, rtol=1e-12, err_msg=k)


def test_masks_max_depth_and_nonpositive_predictions():
  gt = np.array([[2.0, 100.0, 3.0, 5.0]])
  pred = np.array([[-2.0, 100.0, 3.0, 0.0]])
  mask = np.array([[True, True, True, False]])
  m = metrics.depth_metrics(pred, gt, mask, max_depth=80.0)
  # Valid: pixels 0 and 2 (pixel 1 beyond the cap, pixel 3 masked). pred -2 is an outlier.
  assert m["valid_px"] == 2
  np.testing.assert_allclose(m["tau"], 50.0)
  np.testing.assert_allclose(m["mae"], 2.0)
  np.testing.assert_allclose(m["abs_rel"], 100.0)


def test_prediction_is_nearest_upsampled():
  gt = np.array([[1.0, 1.0, 2.0, 4.0], [1.0, 1.0, 2.0, 2.0]])
  pred = np.array([[1.0, 2.0]])  # -> [[1, 1, 2, 2], [1, 1, 2, 2]]
  m = metrics.depth_metrics(pred, gt)
  np.testing.assert_allclose(m["mae"], 2.0 / 8)
  np.testing.assert_allclose(m["tau"], 100 * 7 / 8)


def test_numpy_and_jnp_share_the_spec():
  rng = np.random.default_rng(0)
  gt = rng.uniform(0.0, 60.0, size=(2, 3, 12, 16)).astype(np.float32)
  gt[rng.uniform(size=gt.shape) < 0.3] = 0.0
  pred = rng.uniform(0.3, 60.0, size=(2, 3, 6, 8)).astype(np.float32)
  mask = rng.uniform(size=gt.shape) > 0.1
  host = metrics.depth_metrics(pred, gt, mask, max_depth=50.0)
  jitted = jax.jit(lambda p, g, m: metrics.depth_metrics_jnp(p, g, m, max_depth=50.0))
  dev = jitted(pred, gt, mask)
  assert set(host) == set(dev) == set(metrics.METRIC_NAMES) | {"valid_px"}
  for k in host:
    assert host[k].shape == (2, 3)
    np.testing.assert_allclose(np.asarray(dev[k]), host[k], rtol=2e-5, atol=1e-5, err_msg=k)


def test_image_average_is_not_pixel_average(tmp_path):
  # Image A: 1 valid pixel with error 1 m; image B: 3 valid pixels with error 0.
  gt = np.array([[[10.0, 0.0], [0.0, 0.0]], [[3.0, 4.0], [5.0, 0.0]], [[0.0, 0.0], [0.0, 0.0]]])
  pred = np.array([[[11.0, 1.0], [1.0, 1.0]], [[3.0, 4.0], [5.0, 7.0]], [[1.0, 1.0], [1.0, 1.0]]])
  per_image = metrics.depth_metrics(pred, gt)
  acc = metrics.MetricAccumulator()
  acc.add(per_image, meta=[{"scene": "a", "frame": 0}, {"scene": "b", "frame": 1},
                           {"scene": "c", "frame": 2}])
  acc.add_tae("a", 2.0)
  acc.add_tae("b", 4.0)
  summary = acc.summary()
  np.testing.assert_allclose(summary["mae"], 0.5)  # the pixel mean would be 0.25
  np.testing.assert_allclose(summary["abs_rel"], 100 * 0.1 / 2)
  assert summary["num_images"] == 2 and summary["num_images_skipped"] == 1
  np.testing.assert_allclose(summary["tae"], 3.0)

  path = tmp_path / "per_frame.csv"
  acc.write_csv(path)
  with open(path) as f:
    rows = list(csv.DictReader(f))
  assert [r["scene"] for r in rows] == ["a", "b", "c"]
  assert [int(r["valid_px"]) for r in rows] == [1, 3, 0]
  np.testing.assert_allclose(float(rows[0]["mae"]), 1.0)
  assert list(rows[0])[:2] == ["scene", "frame"]


def test_accumulator_rejects_bad_input():
  acc = metrics.MetricAccumulator()
  with pytest.raises(KeyError, match="valid_px"):
    acc.add({k: np.zeros(2) for k in metrics.METRIC_NAMES})
  with pytest.raises(ValueError, match="meta"):
    acc.add(metrics.depth_metrics(np.ones((2, 2, 2)), np.ones((2, 2, 2))), meta=[{}])
  with pytest.raises(ValueError, match="TAE"):
    acc.add_tae("x", float("nan"))
  with pytest.raises(ValueError, match="non-finite"):
    metrics.depth_metrics(np.array([[np.nan, 1.0]]), np.ones((1, 2)))
  # Under jit a NaN prediction cannot raise: it shows up as NaN, which the accumulator refuses.
  nan_metrics = metrics.depth_metrics_jnp(np.array([[np.nan, 1.0]]), np.ones((1, 2)))
  assert np.isnan(float(nan_metrics["mae"]))
  with pytest.raises(ValueError, match="non-finite"):
    acc.add({k: np.asarray(v)[None] for k, v in nan_metrics.items()})


# ------------------------------------------------------------------------------------------
# TAE
# ------------------------------------------------------------------------------------------

H, W = 24, 32
K = np.array([[20.0, 0.0, 16.0], [0.0, 20.0, 12.0], [0.0, 0.0, 1.0]])


def translation(tx, ty, tz):
  pose = np.eye(4)
  pose[:3, 3] = (tx, ty, tz)
  return pose


def test_tae_static_constant_depth_is_zero():
  depths = np.full((3, H, W), 7.0)
  poses = np.stack([np.eye(4)] * 3)
  assert metrics.temporal_alignment_error(depths, K, poses) == 0.0


def test_tae_scaled_frame_has_closed_form():
  depths = np.full((2, H, W), 7.0)
  depths[1] *= 1.1
  poses = np.stack([np.eye(4)] * 2)
  # forward: |1.1d - d| / 1.1d; reverse: |d - 1.1d| / d; VDA divides by 2 (N - 1) = 2.
  expected = (0.1 / 1.1 + 0.1) / 2 * 100
  np.testing.assert_allclose(metrics.temporal_alignment_error(depths, K, poses), expected,
                             rtol=1e-12)
  np.testing.assert_allclose(
      metrics.temporal_alignment_error(depths, K, poses, normalization="paper"), expected / 2,
      rtol=1e-12)
  three = np.concatenate([depths, depths[1:]])
  np.testing.assert_allclose(metrics.temporal_alignment_error(three, K, np.stack([np.eye(4)] * 3)),
                             (0.1 / 1.1 + 0.1) / 4 * 100, rtol=1e-12)


def test_tae_moving_camera_uses_extrinsics_convention():
  # World = camera 0. The camera moves 1 m forward and 0.5 m right: a wall at z = 10 m in the
  # world is at z = 9 m in camera 1. cam1_T_world translates world points by (-0.5, 0, -1).
  depths = np.stack([np.full((H, W), 10.0), np.full((H, W), 9.0)])
  cam_T_world = np.stack([np.eye(4), translation(-0.5, 0.0, -1.0)])
  np.testing.assert_allclose(metrics.temporal_alignment_error(depths, K, cam_T_world), 0.0,
                             atol=1e-12)
  # Passing world_T_cam instead (the wrong convention) moves the wall the wrong way.
  world_T_cam = np.stack([cameras.invert_pose(p) for p in cam_T_world])
  assert metrics.temporal_alignment_error(depths, K, world_T_cam) > 1.0


def test_splat_last_write_wins_in_row_major_order():
  u = np.array([1.0, 1.0, 0.0, 1.0])
  v = np.array([0.0, 0.0, 0.0, 0.0])
  z = np.array([5.0, 7.0, 3.0, 9.0])
  ok = np.array([True, True, True, False])
  out = metrics._splat_last_write(u, v, z, ok, 1, 2)
  np.testing.assert_array_equal(out, [[3.0, 7.0]])


def test_disparity_alignment_recovers_affine_disparity():
  rng = np.random.default_rng(1)
  gt = rng.uniform(2.0, 40.0, size=(3, 6, 8))
  pred = 1.0 / (0.5 / gt + 0.02)  # disparity 0.5 * gt_disp + 0.02
  aligned = metrics.align_disparity(pred, gt, max_depth=80.0)
  np.testing.assert_allclose(aligned, gt, rtol=1e-6)
  # TAE after alignment equals the TAE of the GT sequence itself (a non-trivial value here).
  small_K = np.array([[6.0, 0.0, 4.0], [0.0, 6.0, 3.0], [0.0, 0.0, 1.0]])
  poses = np.stack([translation(0.1 * i, 0.0, 0.2 * i) for i in range(3)])
  tae_aligned = metrics.temporal_alignment_error(pred, small_K, poses, align="disparity",
                                                 gt_depths=gt, max_depth=80.0)
  tae_gt = metrics.temporal_alignment_error(gt, small_K, poses)
  assert tae_gt > 1.0
  np.testing.assert_allclose(tae_aligned, tae_gt, rtol=1e-5)


def test_tae_rejects_bad_input():
  depths = np.full((2, H, W), 7.0)
  with pytest.raises(ValueError, match="cam_T_world"):
    metrics.temporal_alignment_error(depths, K, np.eye(4))
  with pytest.raises(ValueError, match="N>=2"):
    metrics.temporal_alignment_error(depths[:1], K, np.eye(4)[None])
  with pytest.raises(ValueError, match="gt_depths"):
    metrics.temporal_alignment_error(depths, K, np.stack([np.eye(4)] * 2), align="disparity")


# ------------------------------------------------------------------------------------------
# Metrics away from the prompts (*_np)
# ------------------------------------------------------------------------------------------


def test_near_prompt_mask_hand_computed():
  prompt = np.zeros((5, 7))
  prompt[0, 0] = 12.0
  prompt[4, 5] = 3.0
  prompt[2, 3] = -1.0  # invalid: negative
  prompt[0, 6] = np.nan  # invalid: non-finite
  expected_r1 = np.array([
      [1, 1, 0, 0, 0, 0, 0],
      [1, 1, 0, 0, 0, 0, 0],
      [0, 0, 0, 0, 0, 0, 0],
      [0, 0, 0, 0, 1, 1, 1],
      [0, 0, 0, 0, 1, 1, 1],
  ], dtype=bool)
  np.testing.assert_array_equal(metrics.near_prompt_mask(prompt, radius=1), expected_r1)
  # Default radius 2 (the release's 5x5 max-pool); windows are clipped at the border.
  expected_r2 = np.array([
      [1, 1, 1, 0, 0, 0, 0],
      [1, 1, 1, 0, 0, 0, 0],
      [1, 1, 1, 1, 1, 1, 1],
      [0, 0, 0, 1, 1, 1, 1],
      [0, 0, 0, 1, 1, 1, 1],
  ], dtype=bool)
  np.testing.assert_array_equal(metrics.near_prompt_mask(prompt), expected_r2)
  np.testing.assert_array_equal(metrics.near_prompt_mask(prompt, radius=0),
                                np.isfinite(prompt) & (prompt > 0))


def test_near_prompt_mask_is_chebyshev_distance_per_image():
  rng = np.random.default_rng(3)
  prompt = np.where(rng.uniform(size=(2, 3, 9, 11)) < 0.04, rng.uniform(1, 50, (2, 3, 9, 11)), 0.0)
  got = metrics.near_prompt_mask(prompt, radius=2)
  # Brute force: min over prompt pixels of the Chebyshev distance, image by image.
  rows, cols = np.meshgrid(np.arange(9), np.arange(11), indexing="ij")
  for idx in np.ndindex(2, 3):
    pr, pc = np.nonzero(prompt[idx] > 0)
    dist = np.full((9, 11), np.inf)
    for r, c in zip(pr, pc):
      dist = np.minimum(dist, np.maximum(np.abs(rows - r), np.abs(cols - c)))
    np.testing.assert_array_equal(got[idx], dist <= 2, err_msg=str(idx))
  assert got.any() and not got.all()


def test_depth_metrics_np_hand_computed():
  gt = np.full((3, 6), 4.0)
  pred = gt.copy()
  pred[:, :2] = 40.0  # huge errors, all within 1 px of the prompt at (1, 0): excluded
  pred[2, 5] = 5.0  # the only error left: |4 - 5| = 1 m, ratio 1.25 (not < 1.25)
  prompt = np.zeros((3, 6))
  prompt[1, 0] = 4.0
  m = metrics.depth_metrics_np(pred, gt, prompt=prompt, radius=1)
  assert set(m) == set(metrics.NP_METRIC_NAMES) | {"valid_px_np"}
  assert m["valid_px_np"] == 12
  np.testing.assert_allclose(m["mae_np"], 1.0 / 12, rtol=1e-12)
  np.testing.assert_allclose(m["abs_rel_np"], 100 * 0.25 / 12, rtol=1e-12)
  np.testing.assert_allclose(m["tau_np"], 100 * 11 / 12, rtol=1e-12)
  # The default radius 2 also drops column 2: 9 pixels left.
  m2 = metrics.depth_metrics_np(pred, gt, prompt=prompt)
  assert m2["valid_px_np"] == 9
  np.testing.assert_allclose(m2["mae_np"], 1.0 / 9, rtol=1e-12)
  # A mask combines with the exclusion; without a prompt *_np equals the plain metrics.
  mask = np.ones((3, 6), bool)
  mask[2, 5] = False
  np.testing.assert_allclose(metrics.depth_metrics_np(pred, gt, mask, prompt, 1)["mae_np"], 0.0)
  plain = metrics.depth_metrics(pred, gt)
  no_prompt = metrics.depth_metrics_np(pred, gt)
  for k in metrics.METRIC_NAMES + ("valid_px",):
    np.testing.assert_array_equal(no_prompt[k + "_np"], plain[k])
  with pytest.raises(ValueError, match="prompt shape"):
    metrics.depth_metrics_np(pred, gt, prompt=prompt[:, :4])


def test_above_prompt_mask_and_metrics_hand_computed():
  """Column 0 has returns at rows 2 and 4 (rows 0-1 above), column 1 at row 0 (nothing above),
  column 2 none (the whole column), column 3 a NaN and a 0 (no return: whole column)."""
  prompt = np.zeros((5, 4))
  prompt[2, 0], prompt[4, 0], prompt[0, 1] = 3.0, 6.0, 2.0
  prompt[1, 3] = np.nan
  want = np.zeros((5, 4), bool)
  want[:2, 0] = True
  want[:, 2] = want[:, 3] = True
  np.testing.assert_array_equal(metrics.above_prompt_mask(prompt), want)
  np.testing.assert_array_equal(metrics.above_prompt_mask(np.stack([prompt, 0 * prompt])),
                                np.stack([want, np.ones_like(want)]))
  gt = np.full((5, 4), 10.0)
  pred = gt.copy()
  pred[0, 0] = 14.0       # above: |err| 4, ratio 1.4
  pred[3, 1] = 100.0      # below column 1's return: not counted
  pred[4, 2] = 12.0       # above (column without returns): |err| 2, ratio 1.2
  gt[0, 3] = 0.0          # invalid GT: not counted
  m = metrics.depth_metrics_above(pred, gt, prompt)
  assert set(m) == set(metrics.ABOVE_METRIC_NAMES) | {"valid_px_above"}
  assert m["valid_px_above"] == 2 + 5 + 4
  np.testing.assert_allclose(m["mae_above"], 6.0 / 11, rtol=1e-12)
  np.testing.assert_allclose(m["abs_rel_above"], 100 * 0.6 / 11, rtol=1e-12)
  np.testing.assert_allclose(m["tau_above"], 100 * 10 / 11, rtol=1e-12)
  with pytest.raises(ValueError, match="prompt shape"):
    metrics.depth_metrics_above(pred, gt, prompt[:, :3])


def test_accumulator_reports_np_and_release_tae_keys(tmp_path):
  gt = np.full((2, 3, 6), 4.0)
  pred = gt.copy()
  pred[0, 2, 5] = 5.0
  prompt = np.zeros((2, 3, 6))
  prompt[:, 1, 0] = 4.0
  acc = metrics.MetricAccumulator()
  acc.add({**metrics.depth_metrics(pred, gt), **metrics.depth_metrics_np(pred, gt, None, prompt),
           **metrics.depth_metrics_above(pred, gt, prompt)})
  acc.add_tae("a", 2.0)
  acc.add_tae("a", 1.0, key="tae_release")
  acc.add_tae("b", 3.0, key="tae_release")
  acc.add_tae("c", None, key="tae_release")
  s = acc.summary()
  np.testing.assert_allclose(s["mae"], 0.5 * 1.0 / 18)
  np.testing.assert_allclose(s["mae_np"], 0.5 * 1.0 / 9)
  assert s["num_images_np"] == 2
  # Above row 1 of column 0 and in columns 1-5 (no returns): pred[0, 2, 5] counts, 16 px each.
  np.testing.assert_allclose(s["mae_above"], 0.5 * 1.0 / 16)
  assert s["num_images_above"] == 2
  assert s["tae"] == 2.0 and s["num_sequences"] == 1
  assert s["tae_release"] == 2.0 and s["num_sequences_tae_release"] == 2
  assert s["num_sequences_tae_release_skipped"] == 1 and "tae_release_tol" not in s
  acc.write_csv(tmp_path / "f.csv")
  with open(tmp_path / "f.csv") as f:
    header = next(csv.reader(f))
  assert header[0] == "mae" and header.index("valid_px_np") < header.index("mae_above")
  assert header[-1] == "valid_px_above"
  with pytest.raises(KeyError, match="valid_px_above"):
    acc.add({**metrics.depth_metrics(pred, gt),
             **{k: v for k, v in metrics.depth_metrics_above(pred, gt, prompt).items()
                if k != "valid_px_above"}})
  with pytest.raises(ValueError, match="key"):
    acc.add_tae("a", 1.0, key="tae_tol")
  with pytest.raises(ValueError, match="None"):
    acc.add_tae("a", None)


# ------------------------------------------------------------------------------------------
# The release's corrected TAE
# ------------------------------------------------------------------------------------------


def plane_depth(normal, offset, K_, height, width):
  """Depth at pixel centres (+0.5) of the plane normal . X = offset (float64 closed form)."""
  rows, cols = np.meshgrid(np.arange(height) + 0.5, np.arange(width) + 0.5, indexing="ij")
  rays = np.stack([cols, rows, np.ones_like(cols)], -1) @ np.linalg.inv(K_).T  # z = 1
  return offset / (rays @ normal)


def test_release_tae_fronto_parallel_forward_motion_closed_form():
  # Wall at Z = 10 m, camera moves t = 2 m forward: frame b sees it at Z - t = 8 m.
  z_wall, t = 10.0, 2.0
  depth_a = np.full((H, W), z_wall)
  depth_b = np.full((H, W), z_wall - t)
  b_T_a = translation(0.0, 0.0, -t)
  np.testing.assert_allclose(metrics.release_tae_pair(depth_a, depth_b, K, b_T_a), 0.0,
                             atol=1e-14)
  # Frame b scaled by s. a -> b: expected Z - t, observed s (Z - t): |1 - s| / s.
  # b -> a: expected s (Z - t) + t, observed Z: |s - 1| (Z - t) / Z.
  for s in (1.1, 0.8):
    expected = 0.5 * (abs(1 - s) / s + abs(s - 1) * (z_wall - t) / z_wall)
    got = metrics.release_tae_pair(depth_a, s * depth_b, K, b_T_a)
    np.testing.assert_allclose(got, expected, rtol=1e-12)
    # The tolerance keeps errors < 0.25 (all of them here).
    np.testing.assert_allclose(metrics.release_tae_pair(depth_a, s * depth_b, K, b_T_a, 0.25),
                               expected, rtol=1e-12)
  # Sequence level (percent): cam_T_world of a camera moving forward by t per frame.
  cam_T_world = np.stack([translation(0.0, 0.0, -t * k) for k in range(3)])
  depths = np.stack([np.full((H, W), z_wall - t * k) for k in range(3)])
  assert metrics.release_temporal_alignment_error(depths, K, cam_T_world) == pytest.approx(
      0.0, abs=1e-12)
  depths[2] *= 1.1
  pair1 = 0.5 * (0.1 / 1.1 + 0.1 * (z_wall - 2 * t) / (z_wall - t))
  np.testing.assert_allclose(metrics.release_temporal_alignment_error(depths, K, cam_T_world),
                             100 * pair1 / 2, rtol=1e-12)
  # Passing world_T_cam (the v1 script's mistake) moves the wall the wrong way.
  world_T_cam = np.stack([cameras.invert_pose(p) for p in cam_T_world])
  assert metrics.release_temporal_alignment_error(depths[:2], K, world_T_cam[:2]) > 10.0


def test_release_tae_is_exact_on_a_tilted_plane():
  # Bilinear interpolation of inverse depth is exact on planes (inverse depth is affine in the
  # pixel coordinates) if the pixel centres sit at +0.5; depth itself is not affine.
  normal, offset = np.array([0.3, -0.2, 1.0]), 12.0
  angle = 0.03
  rot = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
  b_T_a = cameras.pose_from_rt(rot, np.array([0.4, 0.1, -1.5]))
  depth_a = plane_depth(normal, offset, K, H, W)
  normal_b = rot @ normal
  depth_b = plane_depth(normal_b, offset + normal_b @ b_T_a[:3, 3], K, H, W)
  got = metrics.release_tae_pair(depth_a, depth_b, K, b_T_a)
  assert got is not None and got < 1e-13  # measured 0 up to ~1e-16 rounding
  _, _, valid = metrics.release_lookup(depth_a, K, b_T_a, depth_b)
  assert 0.5 < valid.mean() < 1.0  # a real overlap, with pixels leaving the view
  # The same planes sampled at integer pixels (VDA's convention) are not consistent under the
  # +0.5 lookup: measured 4.2e-4, so the test sees the pixel-centre convention.
  rows, cols = np.meshgrid(np.arange(H, dtype=float), np.arange(W, dtype=float), indexing="ij")
  rays = np.stack([cols, rows, np.ones_like(cols)], -1) @ np.linalg.inv(K).T
  int_a = offset / (rays @ normal)
  int_b = (offset + normal_b @ b_T_a[:3, 3]) / (rays @ normal_b)
  assert metrics.release_tae_pair(int_a, int_b, K, b_T_a) > 1e-4


def test_release_tae_tolerance_drops_an_occluder():
  # Static camera. K with power-of-two entries and depths with few mantissa bits keep every
  # step exact, so each pixel maps onto itself (x = u) and all H*W pixels are valid in both
  # directions. Frame b: the wall scaled by s and an object at 1/k of the wall's depth covering
  # n pixels (it moved in between the frames).
  K2 = np.array([[32.0, 0.0, 16.0], [0.0, 32.0, 12.0], [0.0, 0.0, 1.0]])
  wall, s, k = 8.0, 7.0 / 8.0, 8.0
  depth_a = np.full((H, W), wall)
  depth_b = np.full((H, W), s * wall)
  depth_b[5:9, 10:15] = s * wall / k
  n, total = 20, H * W
  # Errors a -> b: wall |1 - s| / s = 1/7, object k / s - 1 = 8.14;
  # b -> a: wall |s - 1| = 1/8, object 1 - s / k = 0.89.
  fwd = ((total - n) * (1 - s) / s + n * (k / s - 1)) / total
  bwd = ((total - n) * (1 - s) + n * (1 - s / k)) / total
  np.testing.assert_allclose(metrics.release_tae_pair(depth_a, depth_b, K2, np.eye(4)),
                             0.5 * (fwd + bwd), rtol=1e-12)
  # With the tolerance 0.25 the object's errors are dropped, the wall's stay.
  np.testing.assert_allclose(metrics.release_tae_pair(depth_a, depth_b, K2, np.eye(4), 0.25),
                             0.5 * ((1 - s) / s + (1 - s)), rtol=1e-12)
  # A tolerance below every error leaves nothing: None, and the sequence mean skips the pair.
  assert metrics.release_tae_pair(depth_a, depth_b, K2, np.eye(4), 0.05) is None
  poses = np.stack([np.eye(4)] * 3)
  assert metrics.release_temporal_alignment_error(
      np.stack([depth_a, depth_b]), K2, poses[:2], tolerance=0.05) is None
  seq = np.stack([depth_a, 1.01 * depth_a, depth_b])
  # Pair 0: errors 0.01 / 1.01 and 0.01, kept; pair 1: none below 0.05, skipped.
  np.testing.assert_allclose(
      metrics.release_temporal_alignment_error(seq, K2, poses, tolerance=0.05),
      100 * 0.5 * (0.01 / 1.01 + 0.01), rtol=1e-12)
  assert metrics.release_tae_pairs(seq, K2, poses, tolerance=0.05)[1] is None


def test_release_tae_support_and_invalid_pixels():
  K2 = np.array([[32.0, 0.0, 16.0], [0.0, 32.0, 12.0], [0.0, 0.0, 1.0]])
  depth = np.full((H, W), 8.0)
  holed = depth.copy()
  holed[4, 6] = 0.0
  _, observed, valid = metrics.release_lookup(depth, K2, np.eye(4), holed)
  assert not valid[4, 6] and valid.sum() == H * W - 1
  assert observed[4, 6] == pytest.approx(1e9, rel=1e-12)  # no support: 1 / clamp(0, 1e-9)
  # A half-pixel shift mixes two neighbours: the hole invalidates both lookups that touch it.
  _, _, valid = metrics.release_lookup(depth, K2, translation(0.5 * 8.0 / 32.0, 0.0, 0.0), holed)
  assert not valid[4, 5] and not valid[4, 6] and valid[4, 7] and valid[4, 4]
  assert metrics.release_tae_pair(depth, np.zeros((H, W)), K2, np.eye(4)) is None


def test_release_tae_matches_the_release_vectors(data_dir):
  from safetensors.numpy import load_file
  ref = load_file(str(data_dir / "release_temporal_metrics_public.safetensors"))
  depths = ref["inputs/pred_depth_bhw"]
  K_ref = ref["inputs/K_33"]
  b_T_a = ref["inputs/b_cam_T_a_cam_pairs"]
  for i in range(2):
    got = metrics.release_tae_pair(depths[i], depths[i + 1], K_ref, b_T_a[i])
    got_tol = metrics.release_tae_pair(depths[i], depths[i + 1], K_ref, b_T_a[i],
                                       metrics.RELEASE_TAE_TOLERANCE)
    # measured relative error 0 after float32 storage of the reference
    np.testing.assert_allclose(got, ref["outputs/tae_per_pair"][i], rtol=1e-5)
    np.testing.assert_allclose(got_tol, ref["outputs/tae_tol_per_pair"][i], rtol=1e-5)
  expected, observed, valid = metrics.release_lookup(depths[0], K_ref, b_T_a[0], depths[1])
  np.testing.assert_array_equal(valid, ref["intermediates/pair0/lookup_valid_hw"] > 0.5)
  assert 0.3 < valid.mean() < 0.9
  # measured max relative error 5.9e-8 (float32 storage) on all pixels, 1e9 included
  np.testing.assert_allclose(expected, ref["intermediates/pair0/lookup_expected_hw"], rtol=1e-6)
  np.testing.assert_allclose(observed, ref["intermediates/pair0/lookup_observed_hw"], rtol=1e-6)
  # Sequence level: chain the pair poses into cam_T_world and average the pairs (percent).
  cam_T_world = [np.eye(4)]
  for pose in b_T_a.astype(np.float64):
    cam_T_world.append(pose @ cam_T_world[-1])
  cam_T_world = np.stack(cam_T_world)
  np.testing.assert_allclose(
      metrics.release_tae_pairs(depths, K_ref, cam_T_world), ref["outputs/tae_per_pair"],
      rtol=1e-5)
  np.testing.assert_allclose(
      metrics.release_temporal_alignment_error(depths, K_ref, cam_T_world, 0.25),
      100 * np.mean(ref["outputs/tae_tol_per_pair"].astype(np.float64)), rtol=1e-5)


def test_release_tae_rejects_bad_input():
  depths = np.full((2, H, W), 7.0)
  with pytest.raises(ValueError, match="cam_T_world"):
    metrics.release_temporal_alignment_error(depths, K, np.eye(4))
  with pytest.raises(ValueError, match="T>=2"):
    metrics.release_temporal_alignment_error(depths[:1], K, np.eye(4)[None])
  with pytest.raises(ValueError, match="K must"):
    metrics.release_temporal_alignment_error(depths, np.stack([K] * 3), np.stack([np.eye(4)] * 2))
  with pytest.raises(ValueError, match="one size"):
    metrics.release_tae_pair(depths[0], depths[1, :, :5], K, np.eye(4))
