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


# The release's test-time range (RELEASE §6, `DepthModel.estimate_depth_range`, modes auto /
# prompt): static-clip guards on the pose heuristic, then prompt quantiles per clip.
STATIC_MAX_DEPTH = 1e-3  # a frame is static when d_max is non-finite or <= this,
STATIC_MIN_RATIO = 1.5   # or when d_max <= 1.5 d_min;
NEAR_PLANE_DIVISOR = 1000.0  # d_min is raised to d_max / 1000.
RELEASE_FALLBACK = (0.5, 150.0)  # `fallback_{min,max}_depth` of static frames
RELEASE_PROMPT_QUANTILE = 0.002  # near = q(0.002), far = q(1 - 0.002) of the clip's prompts
RELEASE_PROMPT_MARGINS = (0.5, 2.0)  # `prompt_range_{near,far}_scale`


def torch_nanquantile(values: Array, valid: Array, q: float) -> jax.Array:
  """Per row, the q-quantile of the valid entries with `torch.nanquantile`'s arithmetic.

  Linear interpolation between the sorted valid values at floor / ceil of the float32 rank
  `q * (n - 1)`, with torch's `lerp` (`a + w (b - a)` for w < 0.5, else `b - (b - a)(1 - w)`).

  Args:
    values: [B, M] float32.
    valid: [B, M] bool.
    q: the quantile in [0, 1].

  Returns:
    [B] float32; NaN for rows without a valid entry.
  """
  f32 = jnp.float32
  values = jnp.asarray(values, f32)
  ordered = jnp.sort(jnp.where(valid, values, jnp.inf), axis=1)  # valid first, ascending
  count = jnp.sum(valid, axis=1)
  rank = jnp.maximum(jnp.asarray(q, f32) * (count - 1).astype(f32), 0.0)
  below = jnp.floor(rank)
  weight = rank - below
  take = lambda idx: jnp.take_along_axis(ordered, idx.astype(jnp.int32)[:, None], axis=1)[:, 0]
  lo, hi = take(below), take(jnp.ceil(rank))
  out = jnp.where(weight < 0.5, lo + weight * (hi - lo), hi - (hi - lo) * (1.0 - weight))
  return jnp.where(count > 0, out, jnp.nan)


def release_depth_range(src_T_ref: Array, src_fx: Array, image_width: int, prompt: Array,
                        transferred: Array | None, num_frames: int,
                        view_valid: Array | None = None,
                        fallback: tuple[float, float] = RELEASE_FALLBACK,
                        quantile: float = RELEASE_PROMPT_QUANTILE,
                        margins: tuple[float, float] = RELEASE_PROMPT_MARGINS
                        ) -> tuple[jax.Array, jax.Array, dict[str, jax.Array]]:
  """The release's in-graph range rule, one range per clip (RELEASE §6, vectors R.9.5).

  1. `heuristic_depth_range` per frame; a frame is static when d_max is non-finite, <= 1e-3
     or <= 1.5 d_min; d_min is raised to d_max / 1000; static frames take `fallback`.
  2. Clip sharing: min over the clip's frames of d_min, max of d_max.
  3. A clip with any valid prompt (finite and > 0) in its reference or transferred prompts
     takes (0.5 q(0.002), 2 q(0.998)) of all of them instead (`torch_nanquantile`, not
     clamped: the release does not clamp it).

  Args:
    src_T_ref: [B*T, N, 4, 4] reference -> source transforms (frames of a clip contiguous).
    src_fx: [B*T] focal length of the first source at `image_width`.
    image_width: W.
    prompt: [B*T, H, W] reference prompts, metres, 0 = none.
    transferred: [B*T, H, W] source prompts transferred into the reference view, or None.
    num_frames: T.
    view_valid: optional [B*T, N] bool (the release has no padded views).

  Returns:
    (d_min [B*T], d_max [B*T], aux) with aux `heuristic_min_per_frame`,
    `heuristic_max_per_frame` [B*T] (the raw heuristic, before the guards),
    `prompt_min_per_clip`, `prompt_max_per_clip` [B] (NaN without prompts) and
    `has_prompt_per_clip` [B] bool.
  """
  raw_min, raw_max = heuristic_depth_range(src_T_ref, src_fx, image_width, view_valid)
  static = (~jnp.isfinite(raw_max) | (raw_max <= STATIC_MAX_DEPTH)
            | (raw_max <= raw_min * STATIC_MIN_RATIO))
  d_min = jnp.maximum(raw_min, raw_max / NEAR_PLANE_DIVISOR)
  d_min = jnp.where(static, fallback[0], d_min).astype(jnp.float32)
  d_max = jnp.where(static, fallback[1], raw_max).astype(jnp.float32)
  clip_min = jnp.min(d_min.reshape(-1, num_frames), axis=1)
  clip_max = jnp.max(d_max.reshape(-1, num_frames), axis=1)

  kinds = [prompt] if transferred is None else [prompt, transferred]
  pooled = jnp.stack([jnp.asarray(p, jnp.float32) for p in kinds], axis=1)  # [B*T, k, H, W]
  pooled = pooled.reshape(clip_min.shape[0], -1)  # every value of a clip in one row
  valid = jnp.isfinite(pooled) & (pooled > 0)
  has_prompt = jnp.any(valid, axis=1)
  prompt_min = torch_nanquantile(pooled, valid, quantile) * margins[0]
  prompt_max = torch_nanquantile(pooled, valid, 1.0 - quantile) * margins[1]
  clip_min = jnp.where(has_prompt, prompt_min, clip_min)
  clip_max = jnp.where(has_prompt, prompt_max, clip_max)
  aux = {"heuristic_min_per_frame": raw_min, "heuristic_max_per_frame": raw_max,
         "prompt_min_per_clip": prompt_min, "prompt_max_per_clip": prompt_max,
         "has_prompt_per_clip": has_prompt}
  return (jnp.repeat(clip_min, num_frames), jnp.repeat(clip_max, num_frames), aux)
