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
