"""The output-space prompt refiner of the DriveMVS release (RELEASE.md §5.7), channels-last.

The preliminary finest depth logit is corrected from the residuals between the prompts and
that prediction, in the same logit space:

1. per prompt kind k (0 = the reference view's prompt, 1 = the prompt transferred from the
   source views), residual r_k = clip((v_k - prediction) * m_k, -max_residual, max_residual);
2. a residual pyramid (normalised convolution): for cells of 2^l px, l = 0..levels-1, the mean
   of the valid residuals in each cell and the cell's share of valid samples (ceil-mode average
   pools, a window overhanging the border averaging over its in-bounds pixels), bilinearly
   upsampled back to H x W (align_corners=False, PyTorch's float32 coordinates); the density
   enters as its square root;
3. a small CNN (stem, 4 residual blocks with dilations 1, 2, 4, 1, GroupNorm + exact GELU)
   over [projected decoder features, clip(prediction, -10, 10), input_gain * means, densities]
   predicts per pixel K*L blend logits, a "keep" logit and a free term;
4. blend logits are masked (-1e4) where a level's upsampled density is 0 (no sample near the
   pixel), softmax over [blends, keep], correction = sum(weights * means) + free term,
   refined = prediction + correction.

Our extension, off by default (`nearest_fill`, not in the release; docs/DECISIONS.md "The
refiner's nearest-fill map"): one more map, the residual to the nearest prompt sample (the
reference view's return where it has one, else the transferred one; `geometry.nearest_fill`,
Euclidean in pixels) with density 1 wherever the image has a prompt, and the CNN also sees
log1p(distance to that sample) / log1p(max(H, W)) (1 without prompts). With its blend weight
near 1 a pixel takes the nearest return's depth, which is what `densify_nearest` does above
the LiDAR's top beam, where the pyramid's coarse means only carry an offset of the prediction.
Its head bias starts at 0, as the keep logit.

Init (the release's): the head conv's kernel is 0 and its bias is clip(linspace(-3, 3, L),
max=1) per kind, keep 0, free 0. Without prompts every mean is 0 and every blend is masked, so
at init the refined logit equals the prediction exactly; after training the free term still acts
without prompts (as in the release).

The whole module computes in float32 by default, as the release (autocast off); `dtype` only
sets the CNN's compute dtype, the pyramid and the blend stay float32.
"""

from __future__ import annotations

from typing import Any, Dict, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from drivemvs_jax.geometry import nearest_fill as nearest_fill_lib
from drivemvs_jax.models import layers

Array = Any
Dtype = Any

BLEND_MASK_LOGIT = -1e4  # the release's masked_fill value for levels without samples
DENSITY_EPS = 1e-6  # the release's clamp_min on the pooled density before the division
PREDICTION_CLIP = 10.0  # the prediction enters the CNN clipped to [-10, 10]


def residual_pyramid(residual: Array, mask: Array, levels: int) -> Tuple[Array, Array]:
  """Multi-scale normalised convolution of sparse residuals (the release's `residual_pyramid`).

  Args:
    residual: [B,H,W] float32, 0 where invalid.
    mask: [B,H,W] float32 validity (0/1).
    levels: level l pools cells of 2^l px.

  Returns:
    (means, densities), each [B,H,W,L]: per level the mean residual of the valid samples of the
    pixel's cell (0 for an empty cell) and the square root of the cell's valid share, both
    bilinearly upsampled to H x W (level 0: residual * mask and mask).
  """
  height, width = residual.shape[-2:]
  weighted = (residual * mask)[..., None]
  mask = mask[..., None]
  means, densities = [], []
  for level in range(levels):
    cell = 2 ** level
    if cell == 1:
      mean, density = weighted, mask
    else:
      density = layers.avg_pool_ceil(mask, cell)
      mean = layers.avg_pool_ceil(weighted, cell) / jnp.maximum(density, DENSITY_EPS)
      mean = jnp.where(density > 0, mean, 0.0)
      mean = layers.resize_bilinear_to_size(mean, (height, width))
      density = layers.resize_bilinear_to_size(density, (height, width))
    means.append(mean)
    densities.append(jnp.sqrt(density))
  return jnp.concatenate(means, -1), jnp.concatenate(densities, -1)


def head_bias_init(levels: int, kinds: int, fill_maps: int = 0) -> np.ndarray:
  """The release's head bias: clip(linspace(-3, 3, L), max=1) per kind, then 0 per nearest-fill
  map (ours), keep 0, free 0."""
  level_bias = np.minimum(np.linspace(-3.0, 3.0, levels, dtype=np.float32), 1.0)
  return np.concatenate([np.tile(level_bias, kinds),
                         np.zeros(fill_maps + 2, np.float32)]).astype(np.float32)


class ResidualBlock(nn.Module):
  """out = x + conv2(GELU(GN2(conv1(GELU(GN1(x)))))), conv1 3x3 with dilation d (padding d).

  Params: norm1, conv1, norm2, conv2 (the release's names).
  """
  features: int
  dilation: int = 1
  groups: int = 8
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x: Array) -> Array:
    """x: [B,H,W,C] -> [B,H,W,C]."""
    norm = lambda name: nn.GroupNorm(num_groups=self.groups, epsilon=1e-5, dtype=self.dtype,
                                     use_fast_variance=False, name=name)
    gelu = lambda v: nn.gelu(v, approximate=False)
    y = layers.Conv(self.features, 3, 1, self.dilation, dilation=self.dilation, name="conv1",
                    dtype=self.dtype)(gelu(norm("norm1")(x)))
    y = layers.Conv(self.features, 3, 1, 1, name="conv2", dtype=self.dtype)(
        gelu(norm("norm2")(y)))
    return x + y


class PromptRefiner(nn.Module):
  """Corrects the finest depth logit with prompt residuals (see the module docstring).

  Attributes:
    hidden: CNN width (release 64; the reference vectors use 32).
    levels: pyramid levels L (cells 1 .. 2^(L-1) px).
    kinds: prompt kinds K (0 reference, 1 transferred).
    feature_proj: width of the 1x1 projection of the decoder features.
    max_residual: residual clip (logit units).
    input_gain: factor on the means before the CNN (residuals are ~0.1 in logit space).
    groups: GroupNorm groups (hidden must be a multiple).
    nearest_fill: add the nearest-prompt map and the distance input (ours, module docstring).
    dtype: the CNN's compute dtype.
  Params: feature_proj, stem, blocks_{0..3} (norm1, conv1, norm2, conv2), head_norm, head_conv.
  """
  hidden: int = 64
  levels: int = 7
  kinds: int = 2
  feature_proj: int = 32
  max_residual: float = 8.0
  input_gain: float = 10.0
  groups: int = 8
  nearest_fill: bool = False
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, prediction: Array, features: Array, prompt_logits: Array,
               prompt_masks: Array) -> Tuple[Array, Dict[str, Array]]:
    """Refines the prediction.

    Args:
      prediction: [B,H,W] raw depth logits (the decoder's finest scale).
      features: [B,h,w,F] decoder features (path_1), any resolution.
      prompt_logits: [B,H,W,K] prompts mapped to logits like the prediction (any value where
        the mask is 0).
      prompt_masks: [B,H,W,K] validity, 0/1.

    Returns:
      (refined [B,H,W] float32, aux) with aux `residuals [B,H,W,K]`, `pyramid_means` and
      `pyramid_densities` [B,H,W,M] (M = K*L, kind-major, √density; with `nearest_fill` M =
      K*L+1, the last map the nearest-prompt residual and its 0/1 density),
      `feature_proj [B,h,w,P]` (before the resize), `stem_input [B,H,W,P+1+2M(+1)]` (the
      distance feature last with `nearest_fill`), `stem_out`, `block_{i}_out` [B,H,W,hidden],
      `head_out [B,H,W,M+2]`, `blend_weights [B,H,W,M+1]` (last = keep), `correction [B,H,W]`;
      with `nearest_fill` also `fill_logit`, `fill_distance [B,H,W]` (px, inf without
      prompts).
    """
    if self.hidden % self.groups:
      raise ValueError(f"prompt_refiner.hidden={self.hidden}: expected a multiple of the "
                       f"GroupNorm groups ({self.groups})")
    b, h, w = prediction.shape
    k = self.kinds
    if prompt_logits.shape != (b, h, w, k) or prompt_masks.shape != (b, h, w, k):
      raise ValueError(f"PromptRefiner: prompt_logits {prompt_logits.shape} and prompt_masks "
                       f"{prompt_masks.shape} must be [B,H,W,K] = {(b, h, w, k)}")
    fill_maps = 1 if self.nearest_fill else 0
    num_maps = k * self.levels + fill_maps
    prediction = prediction.astype(jnp.float32)
    aux: Dict[str, Array] = {}

    means, densities, residuals = [], [], []
    for kind in range(k):
      mask = prompt_masks[..., kind].astype(jnp.float32)
      value = prompt_logits[..., kind].astype(jnp.float32)
      residual = jnp.clip((value - prediction) * mask, -self.max_residual, self.max_residual)
      mean, density = residual_pyramid(residual, mask, self.levels)
      residuals.append(residual)
      means.append(mean)
      densities.append(density)
    extra_inputs = []
    if self.nearest_fill:
      # One prompt: the reference's own return where it has one, else the transferred one.
      masks = prompt_masks.astype(jnp.float32) > 0
      merged_mask = jnp.any(masks, -1)
      merged = prompt_logits[..., k - 1].astype(jnp.float32)
      for kind in range(k - 2, -1, -1):
        merged = jnp.where(masks[..., kind], prompt_logits[..., kind].astype(jnp.float32), merged)
      fill, distance = nearest_fill_lib.nearest_fill(merged, merged_mask)
      has_fill = jnp.isfinite(distance)
      fill_residual = jnp.where(has_fill, jnp.clip(fill - prediction, -self.max_residual,
                                                   self.max_residual), 0.0)
      means.append(fill_residual[..., None])
      densities.append(has_fill.astype(jnp.float32)[..., None])
      extra_inputs.append(jnp.where(has_fill, jnp.log1p(distance) / np.log1p(max(h, w)),
                                    1.0)[..., None])
      aux.update(fill_logit=fill, fill_distance=distance)
    means = jnp.concatenate(means, -1)  # [B,H,W,M]
    densities = jnp.concatenate(densities, -1)
    aux.update(residuals=jnp.stack(residuals, -1), pyramid_means=means,
               pyramid_densities=densities)

    feats = layers.Conv(self.feature_proj, 1, 1, 0, name="feature_proj", dtype=self.dtype)(
        features)
    aux["feature_proj"] = feats
    feats = layers.resize_bilinear_to_size(feats.astype(jnp.float32), (h, w))
    x = jnp.concatenate([feats, jnp.clip(prediction, -PREDICTION_CLIP, PREDICTION_CLIP)[..., None],
                         means * self.input_gain, densities] + extra_inputs, -1)
    aux["stem_input"] = x
    x = layers.Conv(self.hidden, 3, 1, 1, name="stem", dtype=self.dtype)(x)
    aux["stem_out"] = x
    for i, dilation in enumerate((1, 2, 4, 1)):
      x = ResidualBlock(self.hidden, dilation, self.groups, self.dtype, name=f"blocks_{i}")(x)
      aux[f"block_{i}_out"] = x
    x = nn.GroupNorm(num_groups=self.groups, epsilon=1e-5, dtype=self.dtype,
                     use_fast_variance=False, name="head_norm")(x)
    bias = head_bias_init(self.levels, k, fill_maps)
    out = layers.Conv(num_maps + 2, 3, 1, 1, name="head_conv", dtype=self.dtype,
                      kernel_init=nn.initializers.zeros_init(),
                      bias_init=lambda *_: jnp.asarray(bias))(nn.gelu(x, approximate=False))
    out = out.astype(jnp.float32)
    aux["head_out"] = out

    blend_logits = jnp.where(densities <= 0, BLEND_MASK_LOGIT, out[..., :num_maps])
    weights = jax.nn.softmax(jnp.concatenate([blend_logits, out[..., num_maps:num_maps + 1]], -1),
                             axis=-1)
    correction = jnp.sum(weights[..., :num_maps] * means, -1) + out[..., num_maps + 1]
    aux.update(blend_weights=weights, correction=correction)
    return prediction + correction, aux

