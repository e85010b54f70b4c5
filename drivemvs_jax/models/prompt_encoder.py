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

`style="release"` is the release's `SparsePromptPatchEmbed` (RELEASE §5.4) with the same
stage / masked-pool structure: its encoding `depth_bins.normalized_log_prompt`, coordinates
`linspace(-1, 1)`, conv without bias + GroupNorm(min(8, C)) + LeakyReLU(0.2), stage widths
(64, 128, 256, 512), and a token LayerNorm before a sin-cos embedding at positions
`linspace(0, 1)`. `PromptEncoder.encode` takes the release's already-encoded 4-channel tensor.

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
# The release's `SparsePromptPatchEmbed` (RELEASE §5.4): stem and three stages, hard-coded.
RELEASE_STAGE_CHANNELS = (64, 128, 256, 512)
RELEASE_LEAKY_SLOPE = 0.2
STYLES = ("paper", "release")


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


def linspace_coordinates(height: int, width: int) -> np.ndarray:
  """[H,W,2] (Y, X) = (`torch.linspace(-1, 1, H)`, `torch.linspace(-1, 1, W)`) in float32.

  The release's coordinate channels (`SparsePromptPatchEmbed._coords`): the first and last
  pixels sit at exactly -1 and 1 (unlike `normalized_coordinates`' pixel centres).
  """
  grid_y, grid_x = np.meshgrid(torch_linspace(-1.0, 1.0, height),
                               torch_linspace(-1.0, 1.0, width), indexing="ij")
  return np.stack([grid_y, grid_x], axis=-1).astype(np.float32)


def torch_linspace(start: float, end: float, steps: int) -> np.ndarray:
  """float32 `torch.linspace(start, end, steps)`, bit-identical: the first half is
  `start + i * step`, the second `end - (steps - 1 - i) * step`, in float32."""
  if steps == 1:
    return np.array([start], np.float32)
  start32, end32 = np.float32(start), np.float32(end)
  step = (end32 - start32) / np.float32(steps - 1)
  idx = np.arange(steps)
  first = start32 + idx.astype(np.float32) * step
  second = end32 - (steps - 1 - idx).astype(np.float32) * step
  return np.where(idx < steps // 2, first, second).astype(np.float32)


def sincos_pos_embed_2d(height: int, width: int, channels: int,
                        unit_positions: bool = False) -> np.ndarray:
  """2-D sin-cos position embedding [H*W, C] (row-major tokens), MAE-style.

  The first C/2 channels encode the row, the last C/2 the column; each half is
  [sin(p * w_i), cos(p * w_i)] with w_i = 10000^(-i / (C/4)), i < C/4. C must be divisible by 4.
  Positions p are the integer indices, or with `unit_positions` (the release's
  `build_2d_sincos_pos_embed`, same frequencies) `linspace(0, 1, n)` along each axis.
  """
  if channels % 4:
    raise ValueError(f"2-D sin-cos embedding needs C divisible by 4, got C={channels}")
  omega = 1.0 / 10000.0 ** (np.arange(channels // 4, dtype=np.float64) / (channels // 4))
  if unit_positions:
    row_pos = torch_linspace(0.0, 1.0, height).astype(np.float64)
    col_pos = torch_linspace(0.0, 1.0, width).astype(np.float64)
  else:
    row_pos = np.arange(height, dtype=np.float64)
    col_pos = np.arange(width, dtype=np.float64)
  rows, cols = np.meshgrid(row_pos, col_pos, indexing="ij")

  def encode(pos):
    angles = pos.reshape(-1)[:, None] * omega[None]
    return np.concatenate([np.sin(angles), np.cos(angles)], axis=1)

  return np.concatenate([encode(rows), encode(cols)], axis=1).astype(np.float32)


def _conv(features: int, kernel: int, name: str, dtype: Any,
          use_bias: bool = True) -> layers.Conv:
  """Conv with symmetric PyTorch-style zero padding (kernel // 2) and logical axis names."""
  return layers.Conv(features, kernel, 1, kernel // 2, use_bias=use_bias, dtype=dtype,
                     name=name)


class ConvBlock(nn.Module):
  """(3x3 conv -> GroupNorm -> activation) x 2. [B,H,W,Cin] -> [B,H,W,C].

  style "paper": conv with bias, gcd(num_groups, C) groups, exact GELU. "release" (two of the
  release's `ConvGNReLU`): conv without bias, min(num_groups, C) groups, LeakyReLU(0.2).
  Sows `act0`, `act1` (after each activation) into "intermediates".
  """
  features: int
  num_groups: int = 8
  dtype: Any = jnp.float32
  style: str = "paper"

  @nn.compact
  def __call__(self, x: Array) -> Array:
    release = _check_style(self.style) == "release"
    groups = (min(self.num_groups, self.features) if release
              else math.gcd(self.num_groups, self.features))
    for i in range(2):
      x = _conv(self.features, 3, f"conv{i}", self.dtype, use_bias=not release)(x)
      x = nn.GroupNorm(num_groups=groups, epsilon=1e-5, dtype=self.dtype, name=f"norm{i}")(x)
      x = (nn.leaky_relu(x, RELEASE_LEAKY_SLOPE) if release
           else nn.gelu(x, approximate=False))
      self.sow("intermediates", f"act{i}", x)
    return x


def _check_style(style: str) -> str:
  if style not in STYLES:
    raise ValueError(f"PromptEncoder: style must be one of {STYLES}, got {style!r}")
  return style


def release_prompt_channels(prompt: Array, transferred: Array, depth_range: Array
                            ) -> tuple[Array, Array]:
  """The release's encoded prompt (`prompt_tokens_in`) and union mask, channels-last.

  Args:
    prompt, transferred: [B,H,W] metres, 0 = invalid (valid: finite and > 0, as the
      release's `valid_prompt_mask`): the reference and the merged transferred prompts.
    depth_range: [B,2] (d_min, d_max) per row.

  Returns:
    (encoded [B,H,W,4] = [logit_cur, mask_cur, logit_transfer, mask_transfer] with
     `depth_bins.normalized_log_prompt`, union_valid [B,H,W] bool = either mask), the inputs
    of `PromptEncoder(style="release").encode` (and of the release's refiner).
  """
  d_min = depth_range[:, 0, None, None].astype(jnp.float32)
  d_max = depth_range[:, 1, None, None].astype(jnp.float32)
  channels, masks = [], []
  for depth in (prompt, transferred):
    depth = depth.astype(jnp.float32)
    valid = jnp.isfinite(depth) & (depth > 0)
    mask = valid.astype(jnp.float32)
    channels += [depth_bins.normalized_log_prompt(depth, mask, d_min, d_max), mask]
    masks.append(valid)
  return jnp.stack(channels, axis=-1), masks[0] | masks[1]


class PromptEncoder(nn.Module):
  """Sparse depth prompt of each reference frame -> metric tokens and token mask.

  Two entry points:
  * `encoder(prompt, depth_range, ...)` (`__call__`): prompts in metres; it encodes them
    (paper: `depth_bins.depth_to_logit`; release: `depth_bins.normalized_log_prompt`) and
    calls `encode`.
  * `encoder.encode(encoded, valid)`: an already-encoded [B,H,W,Cp] tensor and its mask. The
    release's `SparsePromptPatchEmbed(4, C)(x, mask)` is

      enc = PromptEncoder(C, stage_channels=(64, 128, 256, 512), style="release")
      tokens, token_mask = enc.apply(variables, x_bhw4, mask_bhw, method="encode")

    with x = [logit_cur, mask_cur, logit_transfer, mask_transfer] channels-last (the release's
    `prompt_tokens_in` transposed, or `release_prompt_channels`) and mask the union mask
    [B,H,W] (bool or 0/1; nonzero = valid); inside a parent module call
    `PromptEncoder(..., name="prompt_embed").encode(x, mask)`. Weights:
    `convert.release.map_prompt_embed`.

  Attributes:
    embed_dim: combiner width C (divisible by 4 for the 2-D sin-cos embedding).
    stage_channels: widths of the four stages (each halves H and W).
    num_groups: GroupNorm groups in the ConvBlocks (paper: gcd(num_groups, width), always
      defined; release: min(num_groups, width)).
    remat: rematerialise the stages in the backward pass, one frame at a time (the
      full-resolution first stage dominates the encoder's training memory).
    dtype: compute dtype (params stay float32).
    transfer: take the source prompts transferred into the reference view
      (`geometry.prompt_transfer`) as two more input channels, [logit, mask] with the same
      mapping as the reference prompt; the input is then
      [logit_ref, mask_ref, logit_transfer, mask_transfer, Y, X] (6 channels, the release's
      order plus our coordinates) and a token is valid where either kind was. Off: 4 input
      channels, as before.
    style: "paper" (DESIGN §4.5: pixel-centre coordinates, ConvBlocks of conv+bias, GroupNorm,
      GELU; integer-position sin-cos embedding) or "release" (RELEASE §5.4,
      `SparsePromptPatchEmbed`: `linspace(-1, 1)` coordinates, ConvBlocks of conv without
      bias, GroupNorm, LeakyReLU(0.2) (stage 0 = the release's `stem`, stages 1-3 its
      `stage1[i]`, `stage2[i]`), the 1x1 `proj` then a token LayerNorm `token_ln` (eps 1e-5),
      then the sin-cos embedding at positions linspace(0, 1)). Both zero invalid tokens last.

  Intermediates (sown into "intermediates"; with remat=False): `stage{i}/act{0,1}`,
  `pooled{i}` and `pooled_valid{i}` (after stage i's masked pool), `proj_out` [B,h,w,C],
  `token_norm_out` [B,L,C] (release) and `pos_embed` [L,C].
  """
  embed_dim: int
  stage_channels: Sequence[int] = STAGE_CHANNELS
  num_groups: int = 8
  remat: bool = False
  dtype: Any = jnp.float32
  transfer: bool = False
  style: str = "paper"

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
    self._check_grid(h, w)
    if depth_range.shape != (b, 2):
      raise ValueError(f"PromptEncoder: depth_range must be [{b},2], got {depth_range.shape}")
    release = _check_style(self.style) == "release"

    d_min = depth_range[:, 0, None, None].astype(jnp.float32)
    d_max = depth_range[:, 1, None, None].astype(jnp.float32)

    def logit_of(depth: Array, valid: Array) -> Array:
      if release:
        return depth_bins.normalized_log_prompt(depth, valid, d_min, d_max)
      safe = jnp.where(valid, depth, 0.0)
      return jnp.where(valid, depth_bins.depth_to_logit(safe, d_min, d_max), 0.0)

    prompt = prompt.astype(jnp.float32)
    valid = jnp.isfinite(prompt) & (prompt > 0)
    if prompt_valid is not None:
      if prompt_valid.shape != prompt.shape:
        raise ValueError(f"PromptEncoder: prompt_valid must be {prompt.shape}, "
                         f"got {prompt_valid.shape}")
      valid = valid & prompt_valid.astype(bool)
    channels = [logit_of(prompt, valid)[..., None], valid[..., None].astype(jnp.float32)]
    if self.transfer:
      if transferred is None or transferred.shape != prompt.shape:
        raise ValueError(f"PromptEncoder(transfer=True): transferred must be {prompt.shape}, "
                         f"got {None if transferred is None else transferred.shape}")
      transferred = transferred.astype(jnp.float32)
      transferred_valid = jnp.isfinite(transferred) & (transferred > 0)
      channels += [logit_of(transferred, transferred_valid)[..., None],
                   transferred_valid[..., None].astype(jnp.float32)]
      # As the release: a token is valid where either kind of prompt was.
      valid = valid | transferred_valid
    elif transferred is not None:
      raise ValueError("PromptEncoder: transferred prompts given but transfer=False")
    return self.encode(jnp.concatenate(channels, axis=-1), valid, num_frames=num_frames)

  @nn.compact
  def encode(self, encoded: Array, valid: Array, num_frames: int = 1
             ) -> tuple[Array, Array]:
    """Tokens of an already-encoded prompt.

    Args:
      encoded: [B,H,W,Cp] prompt channels (paper: [logit, mask(, logit_t, mask_t)]; release:
        [logit_cur, mask_cur, logit_transfer, mask_transfer]); coordinates are appended here.
      valid: [B,H,W] bool or float mask (nonzero = valid); the first masked pool uses it.
      num_frames: as in `__call__`.

    Returns:
      (tokens [B,L,C], token_valid [B,L] bool), as `__call__`.
    """
    if encoded.ndim != 4:
      raise ValueError(f"PromptEncoder.encode: encoded must be [B,H,W,C], got {encoded.shape}")
    b, h, w, _ = encoded.shape
    self._check_grid(h, w)
    if valid.shape != (b, h, w):
      raise ValueError(f"PromptEncoder.encode: valid must be {(b, h, w)}, got {valid.shape}")
    release = _check_style(self.style) == "release"
    valid = valid.astype(bool)
    coords = linspace_coordinates(h, w) if release else normalized_coordinates(h, w)
    coords = jnp.broadcast_to(jnp.asarray(coords), (b, h, w, 2))
    x = jnp.concatenate([encoded.astype(jnp.float32), coords], axis=-1).astype(self.dtype)

    stage = lambda block, inputs: masked_max_pool_2x2(block(inputs[0]), inputs[1])
    for i, width in enumerate(self.stage_channels):
      block = ConvBlock(width, self.num_groups, dtype=self.dtype, style=self.style,
                        name=f"stage{i}")
      if self.remat:
        x, valid = layers.call_per_frame_remat(block, (x, valid), num_frames, stage)
      else:
        x, valid = stage(block, (x, valid))
      self.sow("intermediates", f"pooled{i}", x)
      self.sow("intermediates", f"pooled_valid{i}", valid)

    x = _conv(self.embed_dim, 1, "proj", self.dtype)(x)
    self.sow("intermediates", "proj_out", x)
    gh, gw = x.shape[1:3]
    tokens = x.reshape(b, gh * gw, self.embed_dim)
    if release:
      tokens = nn.LayerNorm(epsilon=1e-5, dtype=self.dtype, name="token_ln")(tokens)
      self.sow("intermediates", "token_norm_out", tokens)
    pos_embed = jnp.asarray(sincos_pos_embed_2d(gh, gw, self.embed_dim,
                                                unit_positions=release))
    self.sow("intermediates", "pos_embed", pos_embed)
    tokens = tokens + pos_embed.astype(tokens.dtype)
    token_valid = valid.reshape(b, gh * gw)
    tokens = jnp.where(token_valid[..., None], tokens, 0.0)
    return tokens, token_valid

  def _check_grid(self, h: int, w: int) -> None:
    factor = 2 ** len(self.stage_channels)
    if h % factor or w % factor:
      raise ValueError(f"PromptEncoder: prompt H, W must be multiples of {factor}, got {h}x{w}")
