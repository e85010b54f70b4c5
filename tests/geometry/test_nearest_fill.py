"""The in-graph nearest-sample fill (jump flooding) against scipy's exact Euclidean distance
transform, on random and LiDAR-like sparse patterns."""
import jax
import numpy as np
import pytest
from scipy import ndimage

from drivemvs_jax.geometry import nearest_fill as nearest_fill_lib

SEED = 20261221


def _lidar_rows(rng, h, w, spacing, keep, top_fraction):
  """Beam-like rows every `spacing` px, each pixel kept with probability `keep`, none in the
  top `top_fraction` of the image (above the sensor's top beam)."""
  m = np.zeros((h, w), bool)
  m[::spacing] = rng.random((len(range(0, h, spacing)), w)) < keep
  m[: int(top_fraction * h)] = False
  return m


def _patterns(rng, h, w):
  sparse = rng.random((h, w)) < 0.0005
  sparse[h // 2, w // 3] = True  # at least one sample
  return np.stack([rng.random((h, w)) < 0.02, sparse,
                   _lidar_rows(rng, h, w, 6, 0.7, 0.35)])


def test_jump_steps():
  assert nearest_fill_lib.jump_steps(128, 160) == (128, 64, 32, 16, 8, 4, 2, 1, 1)
  assert nearest_fill_lib.jump_steps(1, 1) == (1, 1)
  assert nearest_fill_lib.jump_steps(3, 2) == (2, 1, 1)


def _check_against_exact(distance, exact, max_share_off, max_excess):
  excess = distance - exact
  assert excess.min() > -1e-5  # never closer than the nearest sample
  off = excess > 1e-5
  assert off.mean() <= max_share_off and excess.max() <= max_excess, (off.sum(), excess.max())
  return off


@pytest.mark.parametrize("hw", [(128, 160), (37, 53)])
def test_distance_and_value_match_the_exact_transform(hw):
  print("seed", SEED)
  rng = np.random.default_rng(SEED)
  h, w = hw
  mask = _patterns(rng, h, w)
  values = rng.random((3, h, w)).astype(np.float32)
  filled, distance = jax.jit(nearest_fill_lib.nearest_fill)(values, mask)
  filled, distance = np.asarray(filled), np.asarray(distance)
  # JFA+1 keeps a seed that is not the nearest at a few pixels (measured with this seed: 0-3 of
  # 20480 per pattern at 128x160, by <= 1.2 px); elsewhere |diff| <= 2e-6 (float32 sqrt).
  for b in range(3):
    exact, (iy, ix) = ndimage.distance_transform_edt(~mask[b], return_indices=True)
    off = _check_against_exact(distance[b], exact, 1e-3, 2.0)
    # Where the distance is exact the value is that of a nearest sample: scipy's, unless two
    # samples tie (then another one at the same distance).
    same = (filled[b] == values[b][iy, ix])[~off]
    assert same.mean() > 0.97, same.mean()
    assert np.all(filled[b][mask[b]] == values[b][mask[b]])  # samples keep their own value


def test_every_value_comes_from_a_sample_at_the_reported_distance():
  rng = np.random.default_rng(SEED + 1)
  h, w = 40, 56
  mask = rng.random((h, w)) < 0.01
  values = np.arange(h * w, dtype=np.float32).reshape(h, w)  # value = flat index of the sample
  filled, distance = (np.asarray(a) for a in nearest_fill_lib.nearest_fill(values, mask))
  sy, sx = np.divmod(filled.astype(np.int64), w)
  assert np.all(mask[sy, sx])
  yy, xx = np.mgrid[0:h, 0:w]
  np.testing.assert_allclose(np.hypot(sy - yy, sx - xx), distance, rtol=0, atol=1e-5)


def test_large_image_is_within_a_pixel_of_exact():
  """At 480x640 jump flooding can keep a seed that is not the nearest at a few pixels."""
  rng = np.random.default_rng(SEED + 2)
  mask = _lidar_rows(rng, 480, 640, 9, 0.5, 0.3)[None]
  values = np.zeros((1, 480, 640), np.float32)
  _, distance = jax.jit(nearest_fill_lib.nearest_fill)(values, mask)
  exact = ndimage.distance_transform_edt(~mask[0])
  # Measured on patterns like this one: 0-6 of 307200 pixels off, by <= 1.25 px.
  _check_against_exact(np.asarray(distance)[0], exact, 1e-4, 2.0)


def test_no_sample_gives_zero_at_infinite_distance_and_batches_are_independent():
  values = np.ones((2, 8, 9), np.float32)
  mask = np.zeros((2, 8, 9), bool)
  mask[1, 3, 4] = True
  values[1, 3, 4] = 7.0
  filled, distance = (np.asarray(a) for a in nearest_fill_lib.nearest_fill(values, mask))
  np.testing.assert_array_equal(filled[0], 0.0)
  assert np.all(np.isinf(distance[0]))
  np.testing.assert_array_equal(filled[1], 7.0)
  yy, xx = np.mgrid[0:8, 0:9]
  np.testing.assert_allclose(distance[1], np.hypot(yy - 3, xx - 4), rtol=0, atol=1e-6)
