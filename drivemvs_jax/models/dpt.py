"""MVSAnywhere's DPT head (REFERENCE §7), with an optional temporal hook for the STD.

tokens (4 layers) -> reassemble (projects 1x1; resize: ConvT k4s4 / ConvT k2s2 / identity /
conv 3x3 s2 p1) -> scratch.layer{1..4}_rn (3x3, no bias) -> refinenets 4..1 (bilinear
align_corners=True to the next level's size, x2 for refinenet1) -> 4 depth heads and 4 sky
heads on path_1..path_4 with upsampling scale (16 * prediction_scale / 2^i) / 8 (2, 1, 0.5,
0.25: outputs at 1, 1/4, 1/16, ~1/64 of the input, floor sizes). No final activation: the heads
return raw logits. The DriveMVS release (RELEASE §5.6, vectors R.7) upsamples all four heads by
16 * prediction_scale / 8 = 2 instead (outputs at 1, 1/2, 1/4, 1/8 of the input):
`head_scales="release"`.

Temporal hook (DESIGN §4.7, REFERENCE §15.1): with `temporal_layer` set, the head calls
`x = temporal_layer(name=f"temporal_{i}")(x, temporal_ctx)` at VDA's four low-resolution
points: i=0 on layer_3 after reassemble (before layer3_rn, C = out_channels[2]); i=1 on
layer_4 after its stride-2 conv (C = out_channels[3]); i=2 on path_4 after refinenet4 and i=3
on path_3 after refinenet3 (C = features). x is [B*T, h, w, C] and the layer must return the
same shape; `temporal_ctx` is passed through untouched. With temporal_layer=None the head is
MVSAnywhere's exactly. With `TemporalLayer(use_motion=False)` and `head_scales="release"` it is
the release's `DPTHeadTemporal` (Video-Depth-Anything's motion modules at the same four points).
"""
from __future__ import annotations

from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Union

import flax.linen as nn
import jax
import jax.numpy as jnp

from drivemvs_jax.models import layers

Array = jax.Array
Dtype = Any

# Output-head upsampling rules: MVSAnywhere's (16 * prediction_scale / 2^i) / 8 per head i, or
# the DriveMVS release's 16 * prediction_scale / 8 for every head.
HEAD_SCALES = ("mvsanywhere", "release")

# DPT widths per DINOv2 size (REFERENCE §7): in_channels, features, out_channels.
DPT_CONFIGS: Dict[str, Dict[str, Any]] = {
    "vits14": dict(in_channels=384, features=64, out_channels=(48, 96, 192, 384)),
    "vitb14": dict(in_channels=768, features=128, out_channels=(96, 192, 384, 768)),
    "vitl14": dict(in_channels=1024, features=256, out_channels=(256, 512, 1024, 1024)),
}


class OutputHead(nn.Module):
  """MVSAnywhere output/sky head: conv3x3 F->F/2, upsample, conv3x3 ->hidden, ReLU, conv1x1 ->1.

  The upsample is bilinear align_corners=True by `scale_factor` (floor sizes). Params conv1,
  conv2, conv3 (PyTorch Sequential indices 0, 2, 4).
  """
  features: int
  scale_factor: float
  hidden: int = 32
  num_classes: int = 1
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x: Array) -> Tuple[Array, Array]:
    """x: [B, h, w, F] -> (logits [B, h', w', num_classes], upsampled [B, h', w', F/2])."""
    kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
    x = layers.Conv(self.features // 2, 3, 1, 1, name="conv1", **kw)(x)
    up = layers.resize_bilinear_align_corners_by_scale(x, self.scale_factor)
    x = nn.relu(layers.Conv(self.hidden, 3, 1, 1, name="conv2", **kw)(up))
    x = layers.Conv(self.num_classes, 1, 1, 0, name="conv3", **kw)(x)
    return x, up


class DPTHead(nn.Module):
  """MVSAnywhere's DPTHead (use_clstoken=False, use_bn=False).

  Attributes:
    features: fusion width F (DPT `features`).
    out_channels: the four reassemble widths.
    head_hidden: hidden width of the output heads (head_features_2, 32).
    prediction_scale: output scale (1.0: the s0 head is at 16x the patch grid).
    sky_heads: build the 4 sky heads.
    temporal_layer: optional factory; see the module docstring.
    in_channels: token width C; None accepts any (it is read from the tokens).
    remat: rematerialise the temporal layers, fusion blocks and output heads in the backward
      pass, the output heads one frame at a time (`temporal_ctx.num_frames`): their
      full-resolution activations dominate the decoder's training memory.
    head_scales: upsampling of the output/sky heads (HEAD_SCALES): "mvsanywhere" (2, 1, 0.5,
      0.25 for heads 0..3) or "release" (2 for every head, the DriveMVS release).
  Params: projects_{0..3}, resize_layers_{0,1,3}, layer{1..4}_rn, refinenet{1..4},
    output_convs_{0..3}, sky_convs_{0..3} [, temporal_{0..3}].
  """
  features: int = 128
  out_channels: Tuple[int, int, int, int] = (96, 192, 384, 768)
  head_hidden: int = 32
  prediction_scale: float = 1.0
  sky_heads: bool = True
  temporal_layer: Optional[Callable[..., nn.Module]] = None
  in_channels: Optional[int] = None
  remat: bool = False
  head_scales: str = "mvsanywhere"
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  def head_scale(self, i: int) -> float:
    """Upsampling factor of output head i: (16 * prediction_scale / 2^i) / 8 (MVSAnywhere), or
    16 * prediction_scale / 8 for every head (the release)."""
    if self.head_scales == "release":
      return 16.0 * self.prediction_scale / 8.0
    if self.head_scales == "mvsanywhere":
      return (16.0 * self.prediction_scale / 2 ** i) / 8.0
    raise ValueError(f"DPTHead.head_scales: unknown rule {self.head_scales!r}; expected one of "
                     f"{HEAD_SCALES}")

  @nn.compact
  def __call__(self, feats: Sequence[Union[Array, Tuple[Array, Array]]],
               patch_hw: Tuple[int, int], temporal_ctx: Any = None
               ) -> Tuple[Dict[str, List[Array]], Dict[str, Array]]:
    """Decodes four token layers into depth (and sky) logits.

    Args:
      feats: 4 layers, each tokens [B, ph*pw, C] (row-major) or a (tokens, cls) pair (the cls
        token is ignored).
      patch_hw: (ph, pw), Python ints.
      temporal_ctx: opaque context for `temporal_layer` (ignored when it is None).

    Returns:
      (out, aux). out['depth_logits'] and out['sky_logits'] (when sky_heads): lists of 4
      [B, h_i, w_i] raw logits, finest first, h_0 = 16*ph*prediction_scale,
      h_1 = 4*ph*prediction_scale, ... (floor; "release" head scales: h_i = 16*ph*
      prediction_scale / 2^i). aux: projected_{i}, layer_{1..4}, layer_{1..4}_rn, path_{1..4},
      output_convs_{i}_upsampled, all channels-last. With a temporal_layer, layer_3, layer_4,
      path_4 and path_3 are the features entering it and layer_3_temporal, layer_4_temporal,
      path_4_temporal, path_3_temporal what it returns (the release vectors' names).
    """
    if len(feats) != 4:
      raise ValueError(f"DPTHead: expected 4 feature layers, got {len(feats)}")
    ph, pw = int(patch_hw[0]), int(patch_hw[1])
    kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
    aux: Dict[str, Array] = {}

    self.head_scale(0)  # an unknown head_scales rule raises before any work

    def temporal(i: int, x: Array, name: str) -> Array:
      if self.temporal_layer is None:
        return x
      y = layers.call_remat(self.remat, self.temporal_layer(name=f"temporal_{i}"), x,
                            temporal_ctx)
      if y.shape != x.shape:
        raise ValueError(f"DPTHead temporal_{i}: returned {y.shape}, expected {x.shape}")
      aux[f"{name}_temporal"] = y
      return y

    # Reassemble.
    reassembled = []
    for i, f in enumerate(feats):
      tokens = f[0] if isinstance(f, (tuple, list)) else f
      if tokens.ndim != 3 or tokens.shape[1] != ph * pw:
        raise ValueError(f"DPTHead: layer {i} tokens {tokens.shape} do not match the patch grid "
                         f"{(ph, pw)} ([B, ph*pw, C] expected)")
      if self.in_channels is not None and tokens.shape[2] != self.in_channels:
        raise ValueError(f"DPTHead: layer {i} tokens have width {tokens.shape[2]}, expected "
                         f"in_channels={self.in_channels}")
      x = tokens.reshape(tokens.shape[0], ph, pw, tokens.shape[2])
      x = layers.Conv(self.out_channels[i], 1, 1, 0, name=f"projects_{i}", **kw)(x)
      aux[f"projected_{i}"] = x
      if i == 0:
        x = layers.ConvTransposeKS(self.out_channels[0], 4, name="resize_layers_0", **kw)(x)
      elif i == 1:
        x = layers.ConvTransposeKS(self.out_channels[1], 2, name="resize_layers_1", **kw)(x)
      elif i == 3:
        x = layers.Conv(self.out_channels[3], 3, 2, 1, name="resize_layers_3", **kw)(x)
      reassembled.append(x)
    layer_1, layer_2, layer_3, layer_4 = reassembled
    for i, x in enumerate((layer_1, layer_2, layer_3, layer_4), start=1):
      aux[f"layer_{i}"] = x
    layer_3 = temporal(0, layer_3, "layer_3")
    layer_4 = temporal(1, layer_4, "layer_4")

    rn = []
    for i, x in enumerate((layer_1, layer_2, layer_3, layer_4), start=1):
      x = layers.Conv(self.features, 3, 1, 1, use_bias=False, name=f"layer{i}_rn", **kw)(x)
      aux[f"layer_{i}_rn"] = x
      rn.append(x)
    layer_1_rn, layer_2_rn, layer_3_rn, layer_4_rn = rn

    # Fusion, coarsest first.
    def fusion(i, *inputs, size=None):
      block = layers.FeatureFusionBlock(self.features, name=f"refinenet{i}", **kw)
      return layers.call_remat(self.remat, block, *inputs, size=size)

    path_4 = fusion(4, layer_4_rn, size=layer_3_rn.shape[1:3])
    aux["path_4"] = path_4
    path_4 = temporal(2, path_4, "path_4")
    path_3 = fusion(3, path_4, layer_3_rn, size=layer_2_rn.shape[1:3])
    aux["path_3"] = path_3
    path_3 = temporal(3, path_3, "path_3")
    path_2 = fusion(2, path_3, layer_2_rn, size=layer_1_rn.shape[1:3])
    path_1 = fusion(1, path_2, layer_1_rn)
    paths = (path_1, path_2, path_3, path_4)
    aux["path_2"], aux["path_1"] = path_2, path_1

    # Heads. With remat they run one frame at a time: their full-resolution activations are
    # the decoder's largest training memory.
    num_frames = getattr(temporal_ctx, "num_frames", 1)

    def run_head(module, x):
      if not self.remat:
        return module(x)
      return layers.call_per_frame_remat(module, x, num_frames)

    out: Dict[str, List[Array]] = {"depth_logits": []}
    if self.sky_heads:
      out["sky_logits"] = []
    for i, x in enumerate(paths):
      head = lambda name: OutputHead(self.features, self.head_scale(i), self.head_hidden,
                                     name=name, **kw)
      logits, up = run_head(head(f"output_convs_{i}"), x)
      aux[f"output_convs_{i}_upsampled"] = up
      out["depth_logits"].append(logits[..., 0])
      if self.sky_heads:
        sky, _ = run_head(head(f"sky_convs_{i}"), x)
        out["sky_logits"].append(sky[..., 0])
    return out, aux
