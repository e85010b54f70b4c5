"""Nearest-sample fill of sparse maps in the graph (jump flooding), for the prompt refiner.

`nearest_fill(values, mask)` gives every pixel the value of the nearest valid sample
(Euclidean distance between pixel centres) and that distance, the in-graph counterpart of
`baselines.densify_nearest` (`scipy.ndimage.distance_transform_edt` indices on the host).
It is what the refiner's `nearest_fill` map extrapolates with above the LiDAR's top beam and
between beam lines (docs/DECISIONS.md "The refiner's nearest-fill map").

Why jump flooding (Rong & Tan 2006) and not an exact transform: an exact EDT is a sequential
scan (no XLA primitive); jump flooding is log2(max(H, W)) + 1 passes (a loop) of 8 shifted
lookups and elementwise minima, the same program on every backend, with no gradient needed (sample
positions are integers). The "+1" pass (JFA+1) removes most of the rare pixels where plain JFA
keeps a seed that is not the nearest; the remaining ones are at most a few in ten thousand
pixels on random and LiDAR-like patterns, each within 2 px of the true distance
(tests/geometry/test_nearest_fill.py measures both against scipy).
"""

from __future__ import annotations

from typing import Any, Tuple

import jax
import jax.numpy as jnp

Array = Any

# Coordinate of "no seed yet": far enough that its squared distance never wins, small enough
# that the square of a difference stays inside int32 (2 * (2^14)^2 < 2^31).
_NO_SEED = -(2 ** 14)


def jump_steps(height: int, width: int) -> tuple[int, ...]:
  """The JFA+1 step lengths: max(H,W)/2 rounded up to a power of 2, halving to 1, then 1."""
  size = max(int(height), int(width), 1)
  step = 1
  while step * 2 < size:
    step *= 2
  steps = []
  while step >= 1:
    steps.append(step)
    step //= 2
  return tuple(steps) + (1,)


def nearest_fill(values: Array, mask: Array) -> Tuple[Array, Array]:
  """Fills every pixel with its nearest valid sample.

  Args:
    values: [..., H, W] sample values (anything where mask is 0).
    mask: [..., H, W] validity (bool or 0/1).

  Returns:
    (filled [..., H, W] values.dtype, distance [..., H, W] float32 px to the chosen sample).
    An image without any valid sample is filled with 0 at distance +inf.
  """
  values = jnp.asarray(values)
  mask = jnp.asarray(mask) > 0
  h, w = values.shape[-2:]
  yy = jax.lax.broadcasted_iota(jnp.int32, mask.shape, mask.ndim - 2)
  xx = jax.lax.broadcasted_iota(jnp.int32, mask.shape, mask.ndim - 1)
  seed_y = jnp.where(mask, yy, _NO_SEED)
  seed_x = jnp.where(mask, xx, _NO_SEED)

  def dist2(sy, sx):
    return (sy - yy) ** 2 + (sx - xx) ** 2

  steps = jump_steps(h, w)

  def one_pass(i, seeds):
    # One pass as a loop body (the step is traced): a small program whatever the image size.
    seed_y, seed_x = seeds
    step = jnp.maximum(jnp.right_shift(jnp.int32(steps[0]), i), 1)
    best_y, best_x, best_d = seed_y, seed_x, dist2(seed_y, seed_x)
    for dy in (-1, 0, 1):
      for dx in (-1, 0, 1):
        if dy == 0 and dx == 0:
          continue
        # The seed of pixel (i + dy*step, j + dx*step); rolled in from the far side when that
        # pixel is outside the image, so those candidates are dropped.
        oy, ox = dy * step, dx * step
        cand_y = jnp.roll(seed_y, (-oy, -ox), axis=(-2, -1))
        cand_x = jnp.roll(seed_x, (-oy, -ox), axis=(-2, -1))
        inside = (yy + oy >= 0) & (yy + oy < h) & (xx + ox >= 0) & (xx + ox < w)
        d = dist2(cand_y, cand_x)
        better = inside & (cand_y >= 0) & (d < best_d)
        best_y = jnp.where(better, cand_y, best_y)
        best_x = jnp.where(better, cand_x, best_x)
        best_d = jnp.where(better, d, best_d)
    return best_y, best_x

  seed_y, seed_x = jax.lax.fori_loop(0, len(steps), one_pass, (seed_y, seed_x))

  found = seed_y >= 0
  flat_index = jnp.where(found, seed_y * w + seed_x, 0)
  lead = values.shape[:-2]
  flat_values = values.reshape(lead + (h * w,))
  filled = jnp.take_along_axis(flat_values, flat_index.reshape(lead + (h * w,)), axis=-1)
  filled = jnp.where(found, filled.reshape(values.shape), jnp.zeros((), values.dtype))
  distance = jnp.where(found, jnp.sqrt(dist2(seed_y, seed_x).astype(jnp.float32)), jnp.inf)
  return filled, distance
