"""Depth ranges at test time: MVSAnywhere's pose heuristic and refinement, and prompt ranges.

All functions are pure jnp on per-sample arrays (one row per reference frame), so they run
inside the jitted forward.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from drivemvs_jax import conventions

Array = Any

# MVSAnywhere: d_min is the depth of a disparity of the whole image width, d_max of 1% of it.
HEURISTIC_MAX_DISPARITY_FRACTION = 1.0
HEURISTIC_MIN_DISPARITY_FRACTION = 0.01
# Refinement: quantiles and margins of the first prediction, and the "hit the bound" rule.
REFINE_QUANTILES = (0.05, 0.95)
REFINE_MARGINS = (0.75, 1.25)
REFINE_NEAR_BOUND = (1.05, 0.95)
REFINE_BOUND_FRACTION = 0.05


def heuristic_depth_range(src_T_ref: Array, src_fx: Array, image_width: int,
                          view_valid: Array | None = None) -> tuple[jax.Array, jax.Array]:
  """MVSAnywhere's pose-based range: camera baselines turned into disparity bounds.

  `d_min = min_j |t_j| f / W` (a disparity of the whole image width) and
  `d_max = max_j |t_j| f / (0.01 W)` (1% of it), with t_j the translation of source j relative
  to the reference and f the first source's focal length at full resolution. With every view
  valid this is MVSAnywhere's range exactly; padded views (`view_valid` False) are left out of
  the min and max. It degenerates for an ego-static clip (t = 0): use prompt or fixed ranges
  there.

  Args:
    src_T_ref: [B, N, 4, 4] reference -> source transforms.
    src_fx: [B] focal length (pixels at `image_width`) of the first source.
    image_width: W of the full-resolution image.
    view_valid: optional [B, N] bool (default: all valid). A sample must have a valid source.

  Returns:
    (d_min [B], d_max [B]) in metres.
  """
  dist = jnp.linalg.norm(src_T_ref[..., :3, 3], axis=-1)  # [B, N]
  if view_valid is None:
    lo, hi = jnp.min(dist, axis=1), jnp.max(dist, axis=1)
  else:
    view_valid = jnp.asarray(view_valid, bool)
    lo = jnp.min(jnp.where(view_valid, dist, jnp.inf), axis=1)
    hi = jnp.max(jnp.where(view_valid, dist, -jnp.inf), axis=1)
  d_min = lo * src_fx / (HEURISTIC_MAX_DISPARITY_FRACTION * image_width)
  d_max = hi * src_fx / (HEURISTIC_MIN_DISPARITY_FRACTION * image_width)
  return d_min, d_max


def refine_depth_range(pred_depth: Array, d_min: Array, d_max: Array
                       ) -> tuple[jax.Array, jax.Array]:
  """MVSAnywhere's one-step refinement of the range from a first prediction.

  `new_min = max(d_min, 0.75 q05(pred))`, `new_max = min(d_max, 1.25 q95(pred))`; if more than
  5% of pixels are above 0.95 d_max the range was too short: `new_max = 2 d_max`; if more than
  5% are below 1.05 d_min: `new_min = 0.5 d_min`.

  Args:
    pred_depth: [B, H, W] first-pass depth.
    d_min, d_max: [B] the first pass's range.

  Returns:
    (new_min [B], new_max [B]).
  """
  b = pred_depth.shape[0]
  flat = pred_depth.reshape(b, -1)
  q_lo, q_hi = (jnp.quantile(flat, q, axis=1) for q in REFINE_QUANTILES)
  new_min = jnp.maximum(d_min, q_lo * REFINE_MARGINS[0])
  new_max = jnp.minimum(d_max, q_hi * REFINE_MARGINS[1])
  near_max = jnp.mean(flat > d_max[:, None] * REFINE_NEAR_BOUND[1], axis=1)
  near_min = jnp.mean(flat < d_min[:, None] * REFINE_NEAR_BOUND[0], axis=1)
  new_max = jnp.where(near_max > REFINE_BOUND_FRACTION, 2.0 * d_max, new_max)
  new_min = jnp.where(near_min > REFINE_BOUND_FRACTION, 0.5 * d_min, new_min)
  return new_min, new_max


def prompt_depth_range(prompt: Array, fixed: tuple[float, float],
                       clamp: tuple[float, float] = conventions.PROMPT_RANGE_CLAMP,
                       quantiles: tuple[float, float] = (0.02, 0.98),
                       margins: tuple[float, float] = (0.5, 2.0)) -> jax.Array:
  """Test-time range from the prompts (DESIGN §6): (0.5 q02, 2 q98) clamped, else `fixed`.

  Args:
    prompt: [B, ...] sparse depth (0 invalid) of each sample, all views and frames.
    fixed: range used for samples without any valid prompt.

  Returns:
    [B, 2] (d_min, d_max) with d_min < d_max.
  """
  b = prompt.shape[0]
  flat = prompt.reshape(b, -1)
  valid = flat > 0
  # NaN-aware quantiles over the valid entries only (static shapes).
  masked = jnp.where(valid, flat, jnp.nan)
  lo = jnp.nanquantile(masked, quantiles[0], axis=1) * margins[0]
  hi = jnp.nanquantile(masked, quantiles[1], axis=1) * margins[1]
  lo = jnp.clip(lo, *clamp)
  hi = jnp.clip(hi, *clamp)
  hi = jnp.maximum(hi, lo * 1.01)
  has = jnp.any(valid, axis=1)
  lo = jnp.where(has, lo, fixed[0])
  hi = jnp.where(has, hi, fixed[1])
  return jnp.stack([lo, hi], axis=-1)
