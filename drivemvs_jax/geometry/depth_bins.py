"""Depth hypotheses and the depth <-> normalised <-> logit transforms (pure jnp).

Depth is represented inside the network by a logit `x` with
`depth = exp(log d_min + log(d_max / d_min) * sigmoid(x))` (MVSAnywhere's output mapping), so
the normalised value `n = (log d - log d_min) / (log d_max - log d_min)` is `sigmoid(x)`.
Prompts go the other way; their normalised value is clipped to [eps, 1 - eps] before the logit
so that prompts at or beyond the range stay finite (the paper gives no epsilon; DESIGN §2).
`d_min` and `d_max` broadcast against the depth arrays (pass `[B, 1, 1]` for maps `[B, H, W]`).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from drivemvs_jax import conventions

Array = Any


def linear_ramp(num_planes: int) -> np.ndarray:
  """float32 `linspace(0, 1, D)` computed as `torch.linspace` does (bit-identical planes).

  PyTorch fills the first half as `start + i * step` and the second half as
  `end - (D - 1 - i) * step`, in float32.
  """
  if num_planes < 2:
    raise ValueError(f"num_planes must be >= 2, got {num_planes}")
  step = np.float32(1.0) / np.float32(num_planes - 1)
  idx = np.arange(num_planes)
  halfway = num_planes // 2
  first = np.float32(0.0) + idx.astype(np.float32) * step
  second = np.float32(1.0) - (num_planes - 1 - idx).astype(np.float32) * step
  return np.where(idx < halfway, first, second).astype(np.float32)


def log_depth_planes(d_min: Array, d_max: Array, num_planes: int) -> jax.Array:
  """Fronto-parallel plane depths uniform in log depth, nearest first.

  Args:
    d_min, d_max: `[B]` depth range per sample (metres).
    num_planes: D.

  Returns:
    `[B, D]` with `d_k = exp(log d_min + log(d_max / d_min) * k / (D - 1))`.
  """
  ramp = jnp.asarray(linear_ramp(num_planes))
  d_min = jnp.asarray(d_min, jnp.float32)[..., None]
  d_max = jnp.asarray(d_max, jnp.float32)[..., None]
  return jnp.exp(jnp.log(d_min) + jnp.log(d_max / d_min) * ramp)


def depth_to_normalized(depth: Array, d_min: Array, d_max: Array) -> jax.Array:
  """Normalised log depth `(log d - log d_min) / (log d_max - log d_min)` (not clipped)."""
  safe = jnp.where(depth > 0, depth, 1.0)
  return (jnp.log(safe) - jnp.log(d_min)) / (jnp.log(d_max) - jnp.log(d_min))


def normalized_to_depth(normalized: Array, d_min: Array, d_max: Array) -> jax.Array:
  """Inverse of `depth_to_normalized`."""
  return jnp.exp(jnp.log(d_min) + (jnp.log(d_max) - jnp.log(d_min)) * normalized)


def depth_to_logit(depth: Array, d_min: Array, d_max: Array,
                   eps: float = conventions.LOGIT_CLIP_EPS) -> jax.Array:
  """Logit of the clipped normalised log depth; 0 where `depth <= 0` (invalid).

  Pair the result with the mask `depth > 0`: a logit of 0 is also a valid value (the middle of
  the range), so the mask, not the value, says what is valid.
  """
  valid = depth > 0
  n = jnp.clip(depth_to_normalized(depth, d_min, d_max), eps, 1.0 - eps)
  logit = jnp.log(n) - jnp.log1p(-n)
  return jnp.where(valid, logit, 0.0)


# The release's clip of the normalised value before the logit (`prompt_utils.
# normalized_log_prompt`, default eps); ours is conventions.LOGIT_CLIP_EPS.
RELEASE_LOGIT_CLIP_EPS = 1e-6


def normalized_log_prompt(depth: Array, mask: Array, d_min: Array, d_max: Array,
                          eps: float = RELEASE_LOGIT_CLIP_EPS) -> jax.Array:
  """The release's prompt encoding (RELEASE §5.2): the logit of the prompt, 0 where masked.

  depth is clamped to [d_min, d_max] first, then `p = (log d - log d_min) / (log d_max -
  log d_min)` and `logit(clip(p, eps, 1 - eps))` computed as log(p / (1 - p)) (torch.logit);
  0 where `mask <= 0.5`. Unlike `depth_to_logit` the validity comes from `mask`, not from
  `depth > 0`. The release stacks [logit, mask] as its two channels; this returns the logit.

  Args:
    depth: [...] metres (values where the mask is off are never used, also not in gradients).
    mask: [...] float or bool validity.
    d_min, d_max: broadcastable depth range.
  """
  d_min = jnp.asarray(d_min, jnp.float32)
  d_max = jnp.asarray(d_max, jnp.float32)
  valid = jnp.asarray(mask, jnp.float32) > 0.5
  depth = jnp.where(valid, jnp.asarray(depth, jnp.float32), d_min)
  depth = jnp.minimum(jnp.maximum(depth, d_min), d_max)
  p = (jnp.log(depth) - jnp.log(d_min)) / (jnp.log(d_max) - jnp.log(d_min))
  p = jnp.clip(p, eps, 1.0 - eps)
  return jnp.where(valid, jnp.log(p / (1.0 - p)), 0.0)


def logits_to_log_depth(logits: Array, d_min: Array, d_max: Array) -> jax.Array:
  """`log d_min + log(d_max / d_min) * sigmoid(x)` in float32 (MVSAnywhere's output map)."""
  logits = jnp.asarray(logits, jnp.float32)
  d_min = jnp.asarray(d_min, jnp.float32)
  d_max = jnp.asarray(d_max, jnp.float32)
  return jnp.log(d_min) + jnp.log(d_max / d_min) * jax.nn.sigmoid(logits)


def logits_to_depth(logits: Array, d_min: Array, d_max: Array) -> jax.Array:
  """Metric depth from network logits: `exp(logits_to_log_depth(...))`."""
  return jnp.exp(logits_to_log_depth(logits, d_min, d_max))
