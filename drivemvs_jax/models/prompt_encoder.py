"""Sparsity-aware prompt encoder: sparse LiDAR depth -> metric tokens on the H/16 x W/16 grid.

DESIGN §4.5 (paper supplement, "Sparsity-aware Prompt Encoder"). Per reference frame the input
is `[logit prompt, mask, Y, X]`: the prompt mapped to logit space with the clip's depth range
(`depth_bins.depth_to_logit`, 0 where invalid), its validity, and the pixel-centre coordinates
normalised to [-1, 1]. Four stages, each a ConvBlock (two of 3x3 conv, GroupNorm, GELU)
followed by a masked 2x2 max-pool, with 32, 64, 128, 256 channels, bring it to 1/16; a 1x1 conv
maps to the combiner width, a 2-D sin-cos position embedding is added, invalid tokens are
zeroed, and a boolean token mask says which tokens saw at least one valid prompt pixel.

Masked max-pool: invalid positions are set to -inf before the max, so a single valid pixel in a
window survives the downsampling intact (a strided conv or average pool would dilute it with
zeros); the mask is max-pooled; a window with no valid input gives 0, never -inf.

The ConvBlocks themselves are ordinary convolutions: their 3x3 support lets valid features leak
into neighbouring invalid pixels, which the pool then ignores, and GroupNorm statistics span all
pixels. Values at invalid prompt pixels never enter (the logit is forced to 0 there), so the
output depends on the prompt only through its valid pixels.

With `transfer=True` (`model.transfer_source_prompts`) the source prompts transferred into
the reference view (`geometry.prompt_transfer`) enter as two more channels, mapped the same
way, and a token is valid where a reference or a transferred prompt pixel was (the release's
`max(cur_mask, transfer_mask)`): a frame without its own prompt still gets metric tokens.

H and W must be multiples of 16 (the grid is H/16 x W/16, the same as the cost-volume tokens).
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from drivemvs_jax.geometry import depth_bins
from drivemvs_jax.models import layers

Array = jax.Array

# Stage widths of the four ConvBlock + masked-pool stages (DESIGN §4.5).
STAGE_CHANNELS = (32, 64, 128, 256)


def masked_max_pool_2x2(features: Array, valid: Array) -> tuple[Array, Array]:
  """Masked 2x2 max-pool, stride 2.

  Args:
    features: [B,H,W,C] with H, W even.
    valid: [B,H,W] bool.

  Returns:
    (pooled [B,H/2,W/2,C]: the max over the window's valid positions, 0 where none is valid;
     pooled_valid [B,H/2,W/2] bool: any position of the window valid).
  """
  b, h, w, c = features.shape
  if h % 2 or w % 2:
    raise ValueError(f"masked_max_pool_2x2 needs even H and W, got {h}x{w}")
  # [B, H/2, W/2, 4 window positions, C].
  blocks = features.reshape(b, h // 2, 2, w // 2, 2, c).transpose(0, 1, 3, 2, 4, 5)
  blocks = blocks.reshape(b, h // 2, w // 2, 4, c)
  block_valid = valid.reshape(b, h // 2, 2, w // 2, 2).transpose(0, 1, 3, 2, 4)
  block_valid = block_valid.reshape(b, h // 2, w // 2, 4)
  masked = jnp.where(block_valid[..., None], blocks, -jnp.inf)
  # The maximum is selected at its argmax (the first on ties, as PyTorch's max-pool), so the
  # gradient goes to exactly one position. `jnp.max`'s gradient finds the position again by
  # `input == max`, which fails under jit when XLA recomputes the input in another fusion with
  # other rounding (exact erf-GELU): it lost a tenth of this encoder's gradient. A one-hot
  # select rather than a gather: the gather's gradient is a scatter-add with five int32
  # indices per element (0.3 GB at 640x480, T=4 for stage 0 alone).
  first_max = jnp.argmax(masked, axis=3, keepdims=True) == jnp.arange(4)[:, None]
  pooled = jnp.sum(jnp.where(first_max, masked, 0.0), axis=3)
  pooled_valid = jnp.any(block_valid, axis=-1)
  pooled = jnp.where(pooled_valid[..., None], pooled, 0.0)
  return pooled.astype(features.dtype), pooled_valid


def normalized_coordinates(height: int, width: int) -> np.ndarray:
  """[H,W,2] (Y, X) of pixel centres normalised to [-1, 1]: 2 * (i + 0.5) / H - 1."""
  ys = 2.0 * (np.arange(height, dtype=np.float32) + 0.5) / height - 1.0
  xs = 2.0 * (np.arange(width, dtype=np.float32) + 0.5) / width - 1.0
  grid_y, grid_x = np.meshgrid(ys, xs, indexing="ij")
  return np.stack([grid_y, grid_x], axis=-1).astype(np.float32)


def sincos_pos_embed_2d(height: int, width: int, channels: int) -> np.ndarray:
  """2-D sin-cos position embedding [H*W, C] (row-major tokens), MAE-style.

  The first C/2 channels encode the row index, the last C/2 the column index; each half is
  [sin(p * w_i), cos(p * w_i)] with w_i = 10000^(-i / (C/4)), i < C/4. C must be divisible by 4.
  """
  if channels % 4:
    raise ValueError(f"2-D sin-cos embedding needs C divisible by 4, got C={channels}")
  omega = 1.0 / 10000.0 ** (np.arange(channels // 4, dtype=np.float64) / (channels // 4))
  rows, cols = np.meshgrid(np.arange(height, dtype=np.float64),
                           np.arange(width, dtype=np.float64), indexing="ij")

  def encode(pos):
    angles = pos.reshape(-1)[:, None] * omega[None]
    return np.concatenate([np.sin(angles), np.cos(angles)], axis=1)

  return np.concatenate([encode(rows), encode(cols)], axis=1).astype(np.float32)


def _conv(features: int, kernel: int, name: str, dtype: Any) -> layers.Conv:
  """Conv with symmetric PyTorch-style zero padding (kernel // 2) and logical axis names."""
  return layers.Conv(features, kernel, 1, kernel // 2, dtype=dtype, name=name)


class ConvBlock(nn.Module):
  """(3x3 conv -> GroupNorm -> GELU) x 2. [B,H,W,Cin] -> [B,H,W,C]."""
  features: int
  num_groups: int = 8
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: Array) -> Array:
    for i in range(2):
      x = _conv(self.features, 3, f"conv{i}", self.dtype)(x)
      x = nn.GroupNorm(num_groups=math.gcd(self.num_groups, self.features), epsilon=1e-5,
                       dtype=self.dtype, name=f"norm{i}")(x)
      x = nn.gelu(x, approximate=False)
    return x


class PromptEncoder(nn.Module):
  """Sparse depth prompt of each reference frame -> metric tokens and token mask.

  Attributes:
    embed_dim: combiner width C (divisible by 4 for the 2-D sin-cos embedding).
    stage_channels: widths of the four stages (each halves H and W).
    num_groups: GroupNorm groups in the ConvBlocks (gcd(num_groups, width): always defined).
    remat: rematerialise the stages in the backward pass, one frame at a time (the
      full-resolution first stage dominates the encoder's training memory).
    dtype: compute dtype (params stay float32).
    transfer: take the source prompts transferred into the reference view
      (`geometry.prompt_transfer`) as two more input channels, [logit, mask] with the same
      mapping as the reference prompt; the input is then
      [logit_ref, mask_ref, logit_transfer, mask_transfer, Y, X] (6 channels, the release's
      order plus our coordinates) and a token is valid where either kind was. Off: 4 input
      channels, as before.
  """
  embed_dim: int
  stage_channels: Sequence[int] = STAGE_CHANNELS
  num_groups: int = 8
  remat: bool = False
  dtype: Any = jnp.float32
  transfer: bool = False

  @nn.compact
  def __call__(self, prompt: Array, depth_range: Array,
               prompt_valid: Array | None = None, num_frames: int = 1,
               transferred: Array | None = None) -> tuple[Array, Array]:
    """Encodes prompts.

    Args:
      prompt: [B,H,W] float32 metres, 0 = invalid (B is batch x frames for clips).
      depth_range: [B,2] float32 (d_min, d_max) per row of `prompt`.
      prompt_valid: optional [B,H,W] bool; default `prompt > 0`. Pixels are used only where
        it is True and the prompt is finite and positive.
      num_frames: T when the rows are B*T frames of clips (b-major): with `remat` the stages
        run one frame index at a time (`layers.call_per_frame_remat`). Results do not depend
        on it.
      transferred: [B,H,W] float32 metres, 0 = invalid: the transferred source prompts;
        required with `transfer`, not accepted without.

    Returns:
      tokens [B,L,C] with L = (H/16)*(W/16) row-major (zero where the mask is False), and
      token_valid [B,L] bool.
    """
    if prompt.ndim != 3:
      raise ValueError(f"PromptEncoder: prompt must be [B,H,W], got shape {prompt.shape}")
    b, h, w = prompt.shape
    factor = 2 ** len(self.stage_channels)
    if h % factor or w % factor:
      raise ValueError(f"PromptEncoder: prompt H, W must be multiples of {factor}, got {h}x{w}")
    if depth_range.shape != (b, 2):
      raise ValueError(f"PromptEncoder: depth_range must be [{b},2], got {depth_range.shape}")

    prompt = prompt.astype(jnp.float32)
    valid = jnp.isfinite(prompt) & (prompt > 0)
    if prompt_valid is not None:
      if prompt_valid.shape != prompt.shape:
        raise ValueError(f"PromptEncoder: prompt_valid must be {prompt.shape}, "
                         f"got {prompt_valid.shape}")
      valid = valid & prompt_valid.astype(bool)
    safe_prompt = jnp.where(valid, prompt, 0.0)
    d_min = depth_range[:, 0, None, None].astype(jnp.float32)
    d_max = depth_range[:, 1, None, None].astype(jnp.float32)
    logit = jnp.where(valid, depth_bins.depth_to_logit(safe_prompt, d_min, d_max), 0.0)
    channels = [logit[..., None], valid[..., None].astype(jnp.float32)]
    if self.transfer:
      if transferred is None or transferred.shape != prompt.shape:
        raise ValueError(f"PromptEncoder(transfer=True): transferred must be {prompt.shape}, "
                         f"got {None if transferred is None else transferred.shape}")
      transferred = transferred.astype(jnp.float32)
      transferred_valid = jnp.isfinite(transferred) & (transferred > 0)
      safe_transferred = jnp.where(transferred_valid, transferred, 0.0)
      transferred_logit = jnp.where(
          transferred_valid, depth_bins.depth_to_logit(safe_transferred, d_min, d_max), 0.0)
      channels += [transferred_logit[..., None],
                   transferred_valid[..., None].astype(jnp.float32)]
      # As the release: a token is valid where either kind of prompt was.
      valid = valid | transferred_valid
    elif transferred is not None:
      raise ValueError("PromptEncoder: transferred prompts given but transfer=False")
    coords = jnp.broadcast_to(jnp.asarray(normalized_coordinates(h, w)), (b, h, w, 2))
    x = jnp.concatenate(channels + [coords], axis=-1).astype(self.dtype)

    stage = lambda block, inputs: masked_max_pool_2x2(block(inputs[0]), inputs[1])
    for i, width in enumerate(self.stage_channels):
      block = ConvBlock(width, self.num_groups, dtype=self.dtype, name=f"stage{i}")
      if self.remat:
        x, valid = layers.call_per_frame_remat(block, (x, valid), num_frames, stage)
      else:
        x, valid = stage(block, (x, valid))

    x = _conv(self.embed_dim, 1, "proj", self.dtype)(x)
    gh, gw = h // factor, w // factor
    tokens = x.reshape(b, gh * gw, self.embed_dim)
    tokens = tokens + jnp.asarray(sincos_pos_embed_2d(gh, gw, self.embed_dim), tokens.dtype)
    token_valid = valid.reshape(b, gh * gw)
    tokens = jnp.where(token_valid[..., None], tokens, 0.0)
    return tokens, token_valid
