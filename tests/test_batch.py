"""The batch validator: one test per error, each checking that the message names the key."""

import numpy as np
import pytest

from drivemvs_jax import batch as batch_lib
from drivemvs_jax.batch import BatchError, validate_batch


def good_batch(B=2, T=2, V=3, H=8, W=12):
  rng = np.random.default_rng(0)
  K = np.array([[10.0, 0, 6.0], [0, 10.0, 4.0], [0, 0, 1]], np.float32)
  pose = np.eye(4, dtype=np.float32)
  pose[:3, 3] = [0.1, 0.0, 0.5]
  return {
      "images": rng.uniform(0, 1, (B, T, V, H, W, 3)).astype(np.float32),
      "K": np.broadcast_to(K, (B, T, V, 3, 3)).copy(),
      "cam_T_world": np.broadcast_to(pose, (B, T, V, 4, 4)).copy(),
      "view_valid": np.ones((B, T, V), bool),
      "prompt": np.where(rng.uniform(size=(B, T, V, H, W)) < 0.1, 5.0, 0.0).astype(np.float32),
      "depth_range": np.array([[1.0, 50.0]] * B, np.float32),
      "depth": rng.uniform(1, 40, (B, T, H, W)).astype(np.float32),
      "sky": np.zeros((B, T, H, W), bool),
      "meta": {"scene": np.array(["a", "b"])},
  }


def test_good_batch_passes_and_reports_sizes():
  assert validate_batch(good_batch(), require_depth=True) == {"B": 2, "T": 2, "V": 3, "H": 8, "W": 12}
  arrays, meta = batch_lib.split_meta(good_batch())
  assert "meta" not in arrays and "scene" in meta


def test_padded_views_are_allowed():
  b = good_batch()
  b["view_valid"][:, :, 2] = False
  validate_batch(b)


def _raises(b, key, pattern, **kw):
  with pytest.raises(BatchError, match=pattern) as info:
    validate_batch(b, **kw)
  assert f"batch[{key!r}]" in str(info.value)
  return str(info.value)


def test_missing_key():
  b = good_batch()
  del b["prompt"]
  _raises(b, "prompt", "missing")
  b = good_batch()
  del b["depth"]
  _raises(b, "depth", "missing", require_depth=True)


def test_wrong_rank():
  b = good_batch()
  b["images"] = b["images"][:, 0]
  msg = _raises(b, "images", "rank 6")
  assert "B,T,V,H,W,3" in msg


def test_wrong_size():
  b = good_batch()
  b["prompt"] = b["prompt"][..., :-1]
  msg = _raises(b, "prompt", "shape")
  assert "[2,2,3,8,12]" in msg and "[2, 2, 3, 8, 11]" in msg
  b = good_batch()
  b["K"] = np.zeros((2, 2, 3, 4, 4), np.float32)
  _raises(b, "K", "shape")


def test_wrong_dtype():
  b = good_batch()
  b["images"] = b["images"].astype(np.float64)
  _raises(b, "images", "dtype float32")
  b = good_batch()
  b["view_valid"] = b["view_valid"].astype(np.float32)
  _raises(b, "view_valid", "dtype bool")


def test_non_finite_pose():
  b = good_batch()
  b["cam_T_world"][1, 0, 2, 0, 3] = np.nan
  msg = _raises(b, "cam_T_world", "non-finite")
  assert "b=1,t=0,v=2" in msg


def test_non_rigid_pose():
  b = good_batch()
  b["cam_T_world"][0, 1, 1, :3, :3] *= 1.5  # a scaled rotation
  msg = _raises(b, "cam_T_world", "rigid")
  assert "b=0,t=1,v=1" in msg
  b = good_batch()
  b["cam_T_world"][0, 0, 0, 0, 0] = -1.0  # a reflection: det -1
  _raises(b, "cam_T_world", "det R")


def test_singular_or_non_positive_intrinsics():
  b = good_batch()
  b["K"][0, 0, 1, 0, 0] = 0.0
  _raises(b, "K", "positive focal")
  b = good_batch()
  b["K"][0, 0, 1, 1, 1] = -3.0
  _raises(b, "K", "positive focal")
  b = good_batch()
  b["K"][0, 0, 1, 2, 2] = 0.0
  _raises(b, "K", "last row")


def test_negative_or_non_finite_prompt_and_depth():
  b = good_batch()
  b["prompt"][0, 0, 1, 2, 3] = -1.0
  msg = _raises(b, "prompt", "depth >= 0")
  assert "b=0,t=0,v=1" in msg
  b = good_batch()
  b["prompt"][0, 0, 1, 2, 3] = np.inf
  _raises(b, "prompt", "non-finite")
  b = good_batch()
  b["depth"][1, 1, 0, 0] = -2.0
  _raises(b, "depth", "depth >= 0")
  b = good_batch()
  b["depth"][1, 1, 0, 0] = np.nan
  _raises(b, "depth", "non-finite")


def test_images_outside_unit_range():
  b = good_batch()
  b["images"][0, 0, 0, 0, 0, 0] = 255.0
  _raises(b, "images", r"\[0, 1\]")


def test_bad_depth_range():
  b = good_batch()
  b["depth_range"][1] = [10.0, 5.0]
  msg = _raises(b, "depth_range", "d_min < d_max")
  assert "b=1" in msg
  b = good_batch()
  b["depth_range"][0, 0] = 0.0
  _raises(b, "depth_range", "0 < d_min")


def test_no_valid_reference_view():
  b = good_batch()
  b["view_valid"][1, 1, 0] = False
  msg = _raises(b, "view_valid", "reference view")
  assert "b=1,t=1" in msg
