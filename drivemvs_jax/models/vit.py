"""DINOv2 vision transformer (patch 14, cls token, LayerScale) and MVSAnywhere's mono encoder.

Numerics follow the facebookresearch/dinov2 code MVSAnywhere loads (REFERENCE §5, §11):
fused qkv, softmax(q k^T / sqrt(hd)) v, exact GELU, LayerNorm eps 1e-6, LayerScale, and the
position-embedding resize by PyTorch bicubic (A = -0.75) with scale (n + 0.1) / 37.

`Block` is shared with the Triple-Cues Combiner; its attention takes an optional boolean mask
and goes through `jax.nn.dot_product_attention`, so a fused kernel is used where the backend has
one.

Parameter names (`cls_token`, `pos_embed`, `patch_embed/proj`, `blocks_{i}/{norm1, attn/qkv,
attn/proj, ls1, norm2, mlp/fc1, mlp/fc2, ls2}`, `norm`) mirror the PyTorch state dict, see
`drivemvs_jax/convert/vit_dpt.py`.
"""
from __future__ import annotations

import math
from typing import Any, Dict, List, Optional, Sequence, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from drivemvs_jax.models import layers

Array = jax.Array
Dtype = Any

# DINOv2 sizes (REFERENCE §11.1): embed dim, depth, heads.
VIT_CONFIGS: Dict[str, Dict[str, int]] = {
    "vits14": dict(embed_dim=384, depth=12, num_heads=6),
    "vitb14": dict(embed_dim=768, depth=12, num_heads=12),
    "vitl14": dict(embed_dim=1024, depth=24, num_heads=16),
}
# Mono layers MVSAnywhere takes per size (REFERENCE §5). ViT-L gives only 4, so the CV encoder
# (which needs 2 + 4) can only use S and B.
MONO_LAYERS: Dict[str, Tuple[int, ...]] = {
    "vits14": (0, 2, 4, 5, 8, 11),
    "vitb14": (0, 2, 4, 5, 8, 11),
    "vitl14": (4, 11, 17, 23),
}

LN_EPS = 1e-6
PATCH_SIZE = 14
POS_GRID = 37  # img_size 518 / patch 14
INTERPOLATE_OFFSET = 0.1


def dot_product_attention(q: Array, k: Array, v: Array, mask: Optional[Array] = None,
                          implementation: Optional[str] = None) -> Array:
  """softmax(q k^T / sqrt(hd)) v with an optional boolean key mask.

  Args:
    q: [B, Lq, heads, hd].
    k, v: [B, Lk, heads, hd].
    mask: optional bool, broadcastable to [B, heads, Lq, Lk]; True = attend.
    implementation: passed to `jax.nn.dot_product_attention` (None lets JAX choose).

  Returns:
    [B, Lq, heads, hd]. A query row whose keys are all masked returns exactly 0 (never NaN and
    never the uniform average that a large-negative fill would give).
  """
  out = jax.nn.dot_product_attention(q, k, v, mask=mask, implementation=implementation)
  if mask is not None:
    mask = jnp.broadcast_to(mask, (q.shape[0], q.shape[2], q.shape[1], k.shape[1]))
    any_key = jnp.any(mask, axis=-1)  # [B, heads, Lq]
    out = jnp.where(jnp.transpose(any_key, (0, 2, 1))[..., None], out, jnp.zeros_like(out))
  return out


def layer_norm(name: str, dtype: Dtype, param_dtype: Dtype) -> nn.LayerNorm:
  """DINOv2's LayerNorm: eps 1e-6, two-pass variance (as PyTorch)."""
  return nn.LayerNorm(
      epsilon=LN_EPS, dtype=dtype, param_dtype=param_dtype, use_fast_variance=False,
      scale_init=layers.partitioned(nn.initializers.ones, (layers.EMBED,)),
      bias_init=layers.partitioned(nn.initializers.zeros, (layers.EMBED,)), name=name)


_VIT_DENSE_INIT = nn.initializers.truncated_normal(0.02)


class Attention(nn.Module):
  """Multi-head self-attention with a fused qkv projection (DINOv2 `attn`).

  qkv output rows [0, C) are q, [C, 2C) k, [2C, 3C) v; inside each, head h owns
  [h*hd, (h+1)*hd) (the PyTorch layout, kept so that converted weights need no permutation).
  Params: `qkv` (Dense C -> 3C), `proj` (Dense C -> C).
  """
  dim: int
  num_heads: int
  qkv_bias: bool = True
  attention_impl: Optional[str] = None
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x: Array, mask: Optional[Array] = None) -> Array:
    """x: [B, L, C]; mask: bool broadcastable to [B, heads, L, L] -> [B, L, C]."""
    b, l, c = x.shape
    if c != self.dim or self.dim % self.num_heads:
      raise ValueError(f"Attention {self.name}: width {c} vs dim {self.dim} / "
                       f"{self.num_heads} heads")
    hd = self.dim // self.num_heads
    kw = dict(dtype=self.dtype, param_dtype=self.param_dtype, kernel_init=_VIT_DENSE_INIT)
    qkv = layers.Dense(3 * self.dim, use_bias=self.qkv_bias,
                       kernel_axes=(layers.EMBED, layers.QKV), name="qkv", **kw)(x)
    qkv = qkv.reshape(b, l, 3, self.num_heads, hd)
    q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]  # [B, L, heads, hd]
    out = dot_product_attention(q, k, v, mask=mask, implementation=self.attention_impl)
    out = out.reshape(b, l, self.dim)
    return layers.Dense(self.dim, kernel_axes=(layers.HEADS, layers.EMBED), name="proj",
                        **kw)(out)


class Mlp(nn.Module):
  """fc1 -> exact GELU -> fc2 (DINOv2 `mlp`)."""
  dim: int
  hidden_dim: int
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x: Array) -> Array:
    """x: [..., C] -> [..., C]."""
    kw = dict(dtype=self.dtype, param_dtype=self.param_dtype, kernel_init=_VIT_DENSE_INIT)
    x = layers.Dense(self.hidden_dim, kernel_axes=(layers.EMBED, layers.MLP), name="fc1", **kw)(x)
    x = nn.gelu(x, approximate=False)
    return layers.Dense(self.dim, kernel_axes=(layers.MLP, layers.EMBED), name="fc2", **kw)(x)


class LayerScale(nn.Module):
  """Per-channel scale `gamma` (DINOv2 `ls1` / `ls2`)."""
  dim: int
  init_value: float = 1.0
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x: Array) -> Array:
    init = lambda key, shape, dtype: jnp.full(shape, self.init_value, dtype)
    gamma = self.param("gamma", layers.partitioned(init, (layers.EMBED,)), (self.dim,),
                       self.param_dtype)
    return x * gamma.astype(x.dtype)


class Block(nn.Module):
  """DINOv2 transformer block: x += ls1(attn(norm1(x))); x += ls2(mlp(norm2(x))).

  Attributes:
    dim: width C.
    num_heads: attention heads (C divisible by it).
    mlp_ratio: MLP hidden = int(C * mlp_ratio).
    qkv_bias: bias on the fused qkv.
    layerscale_init: LayerScale init value; None drops LayerScale (no `ls1`/`ls2` params).
    attention_impl: `jax.nn.dot_product_attention` implementation (None: JAX's choice).
  """
  dim: int
  num_heads: int
  mlp_ratio: float = 4.0
  qkv_bias: bool = True
  layerscale_init: Optional[float] = 1.0
  attention_impl: Optional[str] = None
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x: Array, mask: Optional[Array] = None) -> Array:
    """x: [B, L, C]; mask: optional bool broadcastable to [B, heads, L, L] -> [B, L, C]."""
    kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
    h = layer_norm("norm1", **kw)(x)
    h = Attention(self.dim, self.num_heads, self.qkv_bias, self.attention_impl, name="attn",
                  **kw)(h, mask)
    if self.layerscale_init is not None:
      h = LayerScale(self.dim, self.layerscale_init, self.param_dtype, name="ls1")(h)
    x = x + h
    h = layer_norm("norm2", **kw)(x)
    h = Mlp(self.dim, int(self.dim * self.mlp_ratio), name="mlp", **kw)(h)
    if self.layerscale_init is not None:
      h = LayerScale(self.dim, self.layerscale_init, self.param_dtype, name="ls2")(h)
    return x + h


def interpolate_pos_embed(pos_embed: Array, grid_hw: Tuple[int, int],
                          offset: float = INTERPOLATE_OFFSET) -> Array:
  """DINOv2's `interpolate_pos_encoding` for a patch grid of (h, w).

  Args:
    pos_embed: [1, 1 + M*M, C]: row 0 the cls position, rows 1.. the M x M grid, row-major.
    grid_hw: target patch grid (h, w).
    offset: DINOv2's interpolate_offset (0.1): bicubic scale factors ((h+offset)/M,
      (w+offset)/M), used by PyTorch for the source coordinates; 0 resizes to the size.

  Returns:
    [1, 1 + h*w, C]; unchanged when (h, w) == (M, M).
  """
  n = pos_embed.shape[1] - 1
  m = int(round(math.sqrt(n)))
  if m * m != n:
    raise ValueError(f"pos_embed has {n} patch positions, not a square grid")
  h, w = int(grid_hw[0]), int(grid_hw[1])
  if (h, w) == (m, m):
    return pos_embed
  grid = pos_embed[0, 1:].reshape(m, m, -1)
  if offset:
    scales = ((h + offset) / m, (w + offset) / m)
    out = layers.resize_bicubic_by_scale(grid, scales)
  else:
    out = layers.resize_bicubic_to_size(grid, (h, w))
  if out.shape[:2] != (h, w):
    raise ValueError(f"pos-embed resize gave {out.shape[:2]}, expected {(h, w)}")
  return jnp.concatenate([pos_embed[:, :1], out.reshape(1, h * w, -1)], axis=1)


class VisionTransformer(nn.Module):
  """DINOv2 ViT (no registers), returning normed intermediate layers.

  Attributes:
    embed_dim, depth, num_heads, mlp_ratio: architecture (see VIT_CONFIGS).
    patch_size: 14.
    pos_grid: side M of the learned position grid (37 for img_size 518).
    interpolate_offset: 0.1 as DINOv2.
  """
  embed_dim: int = 768
  depth: int = 12
  num_heads: int = 12
  mlp_ratio: float = 4.0
  patch_size: int = PATCH_SIZE
  pos_grid: int = POS_GRID
  interpolate_offset: float = INTERPOLATE_OFFSET
  layerscale_init: Optional[float] = 1.0
  attention_impl: Optional[str] = None
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, images: Array, indices: Sequence[int],
               norm: bool = True) -> Tuple[List[Tuple[Array, Array]], Dict[str, Array]]:
    """Runs the ViT and returns the outputs of blocks `indices`.

    Args:
      images: [B, H, W, 3] (already normalised), H and W multiples of patch_size.
      indices: block indices to return, e.g. (0, 2, 4, 5, 8, 11).
      norm: apply the final LayerNorm to each returned layer (DINOv2 default).

    Returns:
      (layers, aux): layers is a list over `indices` of (patch tokens [B, h*w, C] row-major,
      cls [B, C]); aux holds `patch_embed` [B, h*w, C], `pos_embed_interpolated`
      [1, 1+h*w, C], `block_input_0` [B, 1+h*w, C], `block_output_{i:02d}` [B, 1+h*w, C] and
      `patch_hw` (h, w) as Python ints.
    """
    if images.ndim != 4 or images.shape[-1] != 3:
      raise ValueError(f"VisionTransformer: images must be [B, H, W, 3], got {images.shape}")
    b, hh, ww, _ = images.shape
    p = self.patch_size
    if hh % p or ww % p:
      raise ValueError(f"VisionTransformer: image size {(hh, ww)} is not a multiple of the "
                       f"patch size {p}")
    indices = [int(i) for i in indices]
    if any(i < 0 or i >= self.depth for i in indices):
      raise ValueError(f"VisionTransformer: layer indices {indices} outside [0, {self.depth})")
    gh, gw = hh // p, ww // p
    c = self.embed_dim
    kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)

    cls_token = self.param("cls_token",
                           layers.partitioned(nn.initializers.normal(1e-6),
                                              (None, None, layers.EMBED)),
                           (1, 1, c), self.param_dtype)
    pos_embed = self.param("pos_embed",
                           layers.partitioned(nn.initializers.truncated_normal(0.02),
                                              (None, None, layers.EMBED)),
                           (1, 1 + self.pos_grid ** 2, c), self.param_dtype)
    x = PatchEmbed(c, p, name="patch_embed", **kw)(images)  # [B, h*w, C]
    aux: Dict[str, Any] = {"patch_embed": x, "patch_hw": (gh, gw)}
    pos = interpolate_pos_embed(pos_embed, (gh, gw), self.interpolate_offset)
    aux["pos_embed_interpolated"] = pos
    x = jnp.concatenate([jnp.broadcast_to(cls_token.astype(x.dtype), (b, 1, c)), x], axis=1)
    x = x + pos.astype(x.dtype)
    aux["block_input_0"] = x

    final_norm = layer_norm("norm", **kw)
    outputs = []
    for i in range(self.depth):
      x = Block(c, self.num_heads, self.mlp_ratio, layerscale_init=self.layerscale_init,
                attention_impl=self.attention_impl, name=f"blocks_{i}", **kw)(x)
      aux[f"block_output_{i:02d}"] = x
    for i in indices:
      out = aux[f"block_output_{i:02d}"]
      if norm:
        out = final_norm(out)
      outputs.append((out[:, 1:], out[:, 0]))
    if not norm:
      final_norm(x)  # keeps `norm` in the param tree whatever `norm` is
    return outputs, aux

  def intermediate_layers(self, images: Array, indices: Sequence[int], norm: bool = True):
    """DINOv2's get_intermediate_layers(x, n=indices, return_class_token=True, norm=norm)."""
    return self(images, indices, norm)


class PatchEmbed(nn.Module):
  """14x14 stride-14 conv (`proj`), flattened row-major: [B, H, W, 3] -> [B, (H/14)*(W/14), C]."""
  embed_dim: int
  patch_size: int = PATCH_SIZE
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, images: Array) -> Array:
    p = self.patch_size
    x = layers.Conv(self.embed_dim, p, p, 0, kernel_axes=(None, None, None, layers.EMBED),
                    dtype=self.dtype, param_dtype=self.param_dtype, name="proj")(images)
    b, h, w, c = x.shape
    return x.reshape(b, h * w, c)


class MonoEncoder(nn.Module):
  """MVSAnywhere's `DINOv2` wrapper: resize by 14/16, then the normed ViT layers.

  The image is resized by bilinear interpolation with scale 14/16 (align_corners=False, no
  antialias), so the patch grid is (H/16, W/16), the grid of the cost-volume tokens.

  Attributes:
    embed_dim, depth, num_heads, mlp_ratio: ViT size (VIT_CONFIGS).
    layer_indices: returned layers, MVSAnywhere's (0, 2, 4, 5, 8, 11) for S and B.
  Params: `vit` (a VisionTransformer).
  """
  embed_dim: int = 768
  depth: int = 12
  num_heads: int = 12
  mlp_ratio: float = 4.0
  layer_indices: Tuple[int, ...] = (0, 2, 4, 5, 8, 11)
  attention_impl: Optional[str] = None
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, images: Array) -> Tuple[List[Tuple[Array, Array]], Dict[str, Array]]:
    """images: [B, H, W, 3] ImageNet-normalised, H and W multiples of 16.

    Returns:
      (layers, aux): one (patch tokens [B, (H/16)*(W/16), C], cls [B, C]) per layer index;
      aux as VisionTransformer plus `resized_image` [B, 14H/16, 14W/16, 3].
    """
    if images.ndim != 4 or images.shape[-1] != 3:
      raise ValueError(f"MonoEncoder: images must be [B, H, W, 3], got {images.shape}")
    h, w = images.shape[1:3]
    if h % 16 or w % 16:
      raise ValueError(f"MonoEncoder: image size {(h, w)} must be multiples of 16 (the 14/16 "
                       "resize must give whole 14-pixel patches on the H/16 grid)")
    x = layers.resize_bilinear_by_scale(images, 14.0 / 16.0)
    vit = VisionTransformer(self.embed_dim, self.depth, self.num_heads, self.mlp_ratio,
                            attention_impl=self.attention_impl, dtype=self.dtype,
                            param_dtype=self.param_dtype, name="vit")
    feats, aux = vit(x, self.layer_indices, norm=True)
    aux["resized_image"] = x
    return feats, aux
