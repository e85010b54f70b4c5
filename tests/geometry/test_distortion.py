"""Lens distortion removal (geometry/distortion.py) against the Brown-Conrady model written out
in float64 numpy, and clip folders with distortion.txt (data/clip_folder.py)."""

import numpy as np
import pytest

from drivemvs_jax.data import clip_folder
from drivemvs_jax.geometry import distortion

SEED = 1218
HW = (48, 64)
K = np.array([[50.0, 0.0, 33.0], [0.0, 52.0, 23.5], [0.0, 0.0, 1.0]])
COEFFS = np.array([-0.28, 0.09, 0.0012, -0.0008, -0.015])  # a typical wide automotive lens


def _distort(uv, K=K, c=COEFFS):
  """Pinhole pixel positions [N,2] (our convention, centres at +0.5) -> distorted positions."""
  k1, k2, p1, p2, k3 = c
  x = (uv[:, 0] - K[0, 2]) / K[0, 0]
  y = (uv[:, 1] - K[1, 2]) / K[1, 1]
  r2 = x * x + y * y
  radial = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
  xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
  yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
  return np.stack([K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]], -1)


def _undistort(uv_d):
  """The inverse of `_distort` by Newton's method on the 2-D map (float64, to 1e-10 px)."""
  uv = uv_d.copy()
  for _ in range(50):
    f = _distort(uv) - uv_d
    eps = 1e-6
    jx = (_distort(uv + [eps, 0]) - _distort(uv - [eps, 0])) / (2 * eps)
    jy = (_distort(uv + [0, eps]) - _distort(uv - [0, eps])) / (2 * eps)
    jac = np.stack([jx, jy], -1)                       # [N,2,2]: d distorted / d (u, v)
    uv = uv - np.linalg.solve(jac, f[..., None])[..., 0]
  return uv


def test_maps_are_the_distortion_of_every_pinhole_pixel_centre():
  map_x, map_y = distortion.undistortion_maps(K, COEFFS, HW)
  rows, cols = np.mgrid[0:HW[0], 0:HW[1]]
  centres = np.stack([cols.ravel() + 0.5, rows.ravel() + 0.5], -1).astype(np.float64)
  expected = _distort(centres) - 0.5   # OpenCV's remap reads pixel centres at integers
  got = np.stack([map_x.ravel(), map_y.ravel()], -1)
  np.testing.assert_allclose(got, expected, atol=2e-3)   # float32 maps of ~60 px values
  # The distortion is real: corners move by pixels.
  assert np.abs(got - (centres - 0.5)).max() > 3.0


def test_an_image_blob_moves_to_its_pinhole_position():
  rng = np.random.default_rng(SEED)
  target = np.array([[rng.uniform(12, 52), rng.uniform(10, 38)]])      # pinhole position
  blob_d = _distort(target)[0]                                          # where the lens put it
  rows, cols = np.mgrid[0:HW[0], 0:HW[1]] + 0.5
  image = np.exp(-((cols - blob_d[0]) ** 2 + (rows - blob_d[1]) ** 2) / (2 * 1.2 ** 2))
  out = distortion.undistort_image(image.astype(np.float32), K, COEFFS).astype(np.float64)
  centroid = np.array([(out * cols).sum(), (out * rows).sum()]) / out.sum()
  np.testing.assert_allclose(centroid, target[0], atol=0.15, err_msg=f"seed {SEED}")


def test_sparse_returns_move_to_the_pixel_of_their_pinhole_position():
  rng = np.random.default_rng(SEED)
  depth = np.zeros(HW, np.float32)
  rows = rng.integers(4, HW[0] - 4, 80)
  cols = rng.integers(4, HW[1] - 4, 80)
  depth[rows, cols] = rng.uniform(2.0, 60.0, 80).astype(np.float32)
  out = distortion.undistort_sparse_depth(depth, K, COEFFS)
  r, c = np.nonzero(depth)
  target = _undistort(np.stack([c + 0.5, r + 0.5], -1).astype(np.float64))
  pixel = np.floor(target).astype(int)
  # Each output pixel holds the nearest of the returns whose pinhole position falls in it.
  expected = np.zeros(HW, np.float32)
  for (u, v), z in sorted(zip(map(tuple, pixel), depth[r, c]), key=lambda t: -t[1]):
    if 0 <= u < HW[1] and 0 <= v < HW[0]:
      expected[v, u] = z
  near_border = np.abs(target - np.round(target)).min(-1) < 1e-4
  assert not near_border.any(), f"seed {SEED}: a sample on a pixel border, pick another seed"
  np.testing.assert_array_equal(out, expected, err_msg=f"seed {SEED}")
  assert set(out[out > 0].tolist()) <= set(depth[depth > 0].tolist())


def test_labels_are_resampled_without_blending():
  rng = np.random.default_rng(SEED)
  depth = rng.choice([0.0, 5.0, 30.0], size=HW).astype(np.float32)
  out = distortion.undistort_labels(depth, K, COEFFS)
  assert set(np.unique(out).tolist()) <= {0.0, 5.0, 30.0}
  mask = distortion.undistort_labels(depth > 10, K, COEFFS)
  assert mask.dtype == bool
  np.testing.assert_array_equal(mask, out > 10)


def _clip(tmp_path, lines):
  rng = np.random.default_rng(SEED)
  frames = [{"image": rng.integers(0, 256, HW + (3,), dtype=np.uint8), "K": K,
             "cam_T_world": np.eye(4),
             "depth": rng.uniform(1.0, 50.0, HW).astype(np.float32),
             "sky": rng.random(HW) > 0.8} for _ in range(2)]
  root = clip_folder.write_clip(tmp_path / "clip", frames)
  (root / "distortion.txt").write_text(lines)
  return root, frames


def test_clip_folder_undistorts_every_image_file_on_read(tmp_path):
  root, frames = _clip(tmp_path, " ".join(repr(float(c)) for c in COEFFS) + "\n")
  seq = clip_folder.read_clip(root, check_files=True)
  np.testing.assert_array_equal(seq.distortion, np.tile(COEFFS, (2, 1)))
  raw = clip_folder.read_rgb_image(root / "images" / "000001.png")
  np.testing.assert_array_equal(seq.image(1), distortion.undistort_image(raw, K, COEFFS))
  assert not np.array_equal(seq.image(1), raw)
  raw_depth = clip_folder.read_depth_png(root / "depth" / "000001.png", seq.depth_scale)
  np.testing.assert_array_equal(seq.depth(1), distortion.undistort_labels(raw_depth, K, COEFFS))
  np.testing.assert_array_equal(seq.K[1], K)   # the pinhole camera keeps K
  assert "distortion" in clip_folder.summary_line(seq)


def test_zero_coefficients_are_a_pinhole_clip(tmp_path):
  root, _ = _clip(tmp_path, "0 0 0 0 0\n")
  seq = clip_folder.read_clip(root)
  assert seq.distortion is None
  np.testing.assert_array_equal(seq.image(0),
                                clip_folder.read_rgb_image(root / "images" / "000000.png"))


@pytest.mark.parametrize("lines,message", [
    ("-0.1 0.01 0.001 0.002\n", r"distortion\.txt:1: expected 5 numbers .*fisheye"),
    ("-0.1 0 0 0 0\n-0.1 0 0 0 0\n-0.1 0 0 0 0\n", r"distortion\.txt: expected 1 or 2 lines"),
])
def test_other_distortion_files_fail_naming_the_file(tmp_path, lines, message):
  root, _ = _clip(tmp_path, lines)
  with pytest.raises(clip_folder.ClipFormatError, match=message):
    clip_folder.read_clip(root)
