"""MVSAnywhere's cost-volume encoder: the patchifier and the CV ViT with mono fusers.

REFERENCE §6. The cost volume [B, h, w, D] (h, w = H/4, W/4; the D planes are channels)
becomes tokens on the H/16 x W/16 grid (`CostVolumePatchEmbed`, fusing mono layers 0 and 2),
then a DINOv2-block ViT with its own cls token and interpolated position embedding runs over
them (`CostVolumeViT`): before blocks 2, 5, 8, 11 it adds ReLU(Linear_m([mono cls; mono
tokens])) of mono layers 4, 5, 8, 11, and it returns the residual stream after those blocks
with no final LayerNorm.

The Triple-Cues Combiner extends `CostVolumeViT`: it keeps the param names (`cls_token`,
`pos_embed`, `blocks_{i}` = vit.Block, `fusers_{m}`) so MVSAnywhere weights load into it, and
the block loop below is written out so the extra merge steps slot in at the fuse points.

With `scan_blocks=True` each homogeneous run of blocks between fuse points (`vit.block_runs(
depth, fuse_blocks)`: [0, 2), [2, 5), [5, 8), [8, 11), [11, 12) for MVSAnywhere) is one
`nn.scan` named `blocks_scan_{start}_{stop-1}` with stacked params (see models/vit.py); the
outputs and the aux entries are the same as with `blocks_{i}`.
"""
from __future__ import annotations

from typing import Any, Dict, List, Optional, Sequence, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from drivemvs_jax.models import layers
from drivemvs_jax.models import vit

Array = jax.Array
Dtype = Any
TokenLayer = Tuple[Array, Array]  # (patch tokens [B, L, C], cls [B, C])


def tokens_to_grid(tokens: Array, grid_hw: Tuple[int, int]) -> Array:
  """[B, h*w, C] row-major tokens -> [B, h, w, C]."""
  b, l, c = tokens.shape
  h, w = grid_hw
  if l != h * w:
    raise ValueError(f"{l} tokens do not fill a {h}x{w} grid")
  return tokens.reshape(b, h, w, c)


class CostVolumePatchEmbed(nn.Module):
  """MVSAnywhere's CostVolumePatchEmbed (the cost-volume patchifier).

  ds_conv_0 (BasicBlock D -> outs[0]) at 1/4; concat [cv, ConvT4(proj_0(mono layer 0))];
  conv_0_0, conv_0_1; ds_conv_1 (stride 2) to 1/8; concat [cv, ConvT2(proj_1(mono layer 2))];
  conv_1_0, conv_1_1; ds_conv_2 (stride 2, -> embed_dim) to 1/16; flatten row-major.

  Attributes:
    embed_dim: token width (the CV ViT's width).
    num_ch_outs: BasicBlock widths at 1/4 and 1/8 (MVSAnywhere (128, 256)).
    num_ch_proj: mono projection widths (MVSAnywhere (96, 192)).
  """
  embed_dim: int = 768
  num_ch_outs: Tuple[int, int] = (128, 256)
  num_ch_proj: Tuple[int, int] = (96, 192)
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, cost_volume: Array, mono_layer0: Array, mono_layer2: Array
               ) -> Tuple[Array, Tuple[int, int]]:
    """Patchifies the cost volume.

    Args:
      cost_volume: [B, h, w, D] (h, w = H/4, W/4, multiples of 4).
      mono_layer0, mono_layer2: mono patch tokens [B, (h/4)*(w/4), Cm], row-major.

    Returns:
      (tokens [B, (h/4)*(w/4), embed_dim], grid (h/4, w/4)).
    """
    if cost_volume.ndim != 4:
      raise ValueError(f"CostVolumePatchEmbed: cost volume must be [B, h, w, D], got "
                       f"{cost_volume.shape}")
    b, h, w, _ = cost_volume.shape
    if h % 4 or w % 4:
      raise ValueError(f"CostVolumePatchEmbed: cost-volume size {(h, w)} must be multiples of 4 "
                       "(H/4 of an image whose size is a multiple of 16)")
    grid = (h // 4, w // 4)
    kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
    block = lambda f, s, name: layers.BasicBlock(f, s, name=name, **kw)

    x = block(self.num_ch_outs[0], 1, "ds_conv_0")(cost_volume)
    m = layers.Conv(self.num_ch_proj[0], 1, 1, 0, name="projects_0", **kw)(
        tokens_to_grid(mono_layer0, grid))
    m = layers.ConvTransposeKS(self.num_ch_proj[0], 4, name="resize_layers_0", **kw)(m)
    x = jnp.concatenate([x, m.astype(x.dtype)], axis=-1)
    x = block(self.num_ch_outs[0], 1, "conv_0_0")(x)
    x = block(self.num_ch_outs[0], 1, "conv_0_1")(x)

    x = block(self.num_ch_outs[1], 2, "ds_conv_1")(x)
    m = layers.Conv(self.num_ch_proj[1], 1, 1, 0, name="projects_1", **kw)(
        tokens_to_grid(mono_layer2, grid))
    m = layers.ConvTransposeKS(self.num_ch_proj[1], 2, name="resize_layers_1", **kw)(m)
    x = jnp.concatenate([x, m.astype(x.dtype)], axis=-1)
    x = block(self.num_ch_outs[1], 1, "conv_1_0")(x)
    x = block(self.num_ch_outs[1], 1, "conv_1_1")(x)

    x = block(self.embed_dim, 2, "ds_conv_2")(x)
    if x.shape[1:3] != grid:
      raise ValueError(f"CostVolumePatchEmbed: got a {x.shape[1:3]} token grid, expected {grid}")
    return x.reshape(b, grid[0] * grid[1], self.embed_dim), grid


class CostVolumeViT(nn.Module):
  """MVSAnywhere's CV-branch ViT with mono fusers (DINOv2 blocks, no patch embed, no norm).

  Attributes:
    embed_dim, depth, num_heads, mlp_ratio: ViT size.
    fuse_blocks: blocks before which fuser m adds ReLU(Linear_m(mono layer m)); m indexes
      `mono_feats` passed to __call__ (MVSAnywhere: blocks (2, 5, 8, 11) with mono layers
      4, 5, 8, 11).
    output_blocks: blocks whose outputs are returned (2, 5, 8, 11).
    scan_blocks: run each run of blocks between fuse points as one `nn.scan` (params
      `blocks_scan_{start}_{stop-1}`, stacked on a leading "layers" axis).
    remat: rematerialise every block in the backward pass (`vit.run_blocks`).
  Params: cls_token, pos_embed, blocks_{i} (vit.Block) or blocks_scan_{start}_{stop-1},
  fusers_{m} (Dense mono C -> C).
  """
  embed_dim: int = 768
  depth: int = 12
  num_heads: int = 12
  mlp_ratio: float = 4.0
  fuse_blocks: Tuple[int, ...] = (2, 5, 8, 11)
  output_blocks: Tuple[int, ...] = (2, 5, 8, 11)
  pos_grid: int = vit.POS_GRID
  interpolate_offset: float = vit.INTERPOLATE_OFFSET
  attention_impl: Optional[str] = None
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32
  scan_blocks: bool = False
  remat: bool = False

  @nn.nowrap
  def embed_tokens(self, tokens: Array, grid_hw: Tuple[int, int]) -> Tuple[Array, Array]:
    """[cls; tokens] + interpolated pos-embed: ([B, 1+L, C], pos [1, 1+L, C])."""
    b, _, c = tokens.shape
    cls_token, pos_embed = vit.declare_cls_and_pos_embed(self, c, self.pos_grid,
                                                         self.param_dtype)
    pos = vit.interpolate_pos_embed(pos_embed, grid_hw, self.interpolate_offset)
    x = jnp.concatenate([jnp.broadcast_to(cls_token.astype(tokens.dtype), (b, 1, c)), tokens],
                        axis=1)
    return x + pos.astype(x.dtype), pos

  @nn.nowrap
  def fuse(self, m: int, mono: TokenLayer) -> Array:
    """Fuser m: ReLU(Linear([mono cls; mono tokens])) -> [B, 1+L, C]."""
    patch, cls = mono
    seq = jnp.concatenate([cls[:, None, :], patch], axis=1)
    # Input axis only: naming both axes `embed` would map one mesh axis twice under FSDP.
    return nn.relu(layers.Dense(self.embed_dim, kernel_axes=(layers.EMBED, None),
                                dtype=self.dtype, param_dtype=self.param_dtype,
                                name=f"fusers_{m}")(seq))

  @nn.nowrap
  def block(self, i: int) -> vit.Block:
    return self._make_block(f"blocks_{i}")

  @nn.nowrap
  def _make_block(self, name: str) -> vit.Block:
    return vit.Block(self.embed_dim, self.num_heads, self.mlp_ratio,
                     attention_impl=self.attention_impl, dtype=self.dtype,
                     param_dtype=self.param_dtype, name=name)

  @nn.nowrap
  def block_runs(self) -> Tuple[vit.BlockRun, ...]:
    """[start, stop) runs of blocks between the fuse points."""
    return vit.block_runs(self.depth, self.fuse_blocks)

  @nn.nowrap
  def run_blocks(self, start: int, stop: int, x: Array) -> Tuple[Array, List[Array]]:
    """Blocks [start, stop) (a run of `block_runs`) on x [B, 1+L, C]: (x, per-block outputs)."""
    return vit.run_blocks(self._make_block, start, stop, x, self.scan_blocks, self.remat)

  @nn.nowrap
  def collect_outputs(self, start: int, block_outputs: Sequence[Array], aux: Dict[str, Array],
                      outputs: List[TokenLayer]) -> None:
    """Records `block_output_{i:02d}` in aux and appends the output blocks' (patch, cls)."""
    for i, y in enumerate(block_outputs, start):
      aux[f"block_output_{i:02d}"] = y
      if i in self.output_blocks:
        outputs.append((y[:, 1:], y[:, 0]))

  @nn.compact
  def __call__(self, tokens: Array, grid_hw: Tuple[int, int], mono_feats: Sequence[TokenLayer]
               ) -> Tuple[List[TokenLayer], Dict[str, Array]]:
    """Runs the CV ViT.

    Args:
      tokens: patchified cost volume [B, h*w, C].
      grid_hw: (h, w) token grid.
      mono_feats: one (patch [B, h*w, Cm], cls [B, Cm]) per fuse block, in order.

    Returns:
      (outputs, aux): outputs is one (patch [B, h*w, C], cls [B, C]) per output block, no
      final norm; aux holds `pos_embed_interpolated`, `block0_input` [B, 1+L, C],
      `fuser_out/before_block{i:02d}` and `block_output_{i:02d}`.
    """
    if tokens.ndim != 3 or tokens.shape[-1] != self.embed_dim:
      raise ValueError(f"CostVolumeViT: tokens must be [B, L, {self.embed_dim}], got "
                       f"{tokens.shape}")
    if len(mono_feats) != len(self.fuse_blocks):
      raise ValueError(f"CostVolumeViT: {len(self.fuse_blocks)} fuse blocks need as many mono "
                       f"layers, got {len(mono_feats)}")
    x, pos = self.embed_tokens(tokens, grid_hw)
    aux: Dict[str, Array] = {"pos_embed_interpolated": pos, "block0_input": x}
    fuse_at = {blk: m for m, blk in enumerate(self.fuse_blocks)}
    outputs: List[TokenLayer] = []
    for start, stop in self.block_runs():
      if start in fuse_at:
        fused = self.fuse(fuse_at[start], mono_feats[fuse_at[start]])
        aux[f"fuser_out/before_block{start:02d}"] = fused
        x = x + fused.astype(x.dtype)
      x, block_outputs = self.run_blocks(start, stop, x)
      self.collect_outputs(start, block_outputs, aux, outputs)
    return outputs, aux


class CostVolumeEncoder(nn.Module):
  """MVSAnywhere's `cost_volume_net`: patchifier + CV ViT with mono fusers.

  Attributes:
    embed_dim, depth, num_heads, mlp_ratio: CV ViT size.
    num_ch_outs, num_ch_proj: patchifier widths.
    patch_mono_layers: positions in `mono_feats` of the mono layers fed to the patchifier.
    fuse_mono_layers: positions in `mono_feats` of the layers fused before the fuse blocks.
    scan_blocks: CostVolumeViT.scan_blocks.
  Params: patch_embed (CostVolumePatchEmbed), vit (CostVolumeViT).
  """
  embed_dim: int = 768
  depth: int = 12
  num_heads: int = 12
  mlp_ratio: float = 4.0
  num_ch_outs: Tuple[int, int] = (128, 256)
  num_ch_proj: Tuple[int, int] = (96, 192)
  fuse_blocks: Tuple[int, ...] = (2, 5, 8, 11)
  output_blocks: Tuple[int, ...] = (2, 5, 8, 11)
  patch_mono_layers: Tuple[int, int] = (0, 1)
  fuse_mono_layers: Tuple[int, ...] = (2, 3, 4, 5)
  attention_impl: Optional[str] = None
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32
  scan_blocks: bool = False

  @nn.compact
  def __call__(self, cost_volume: Array, mono_feats: Sequence[TokenLayer]
               ) -> Tuple[List[TokenLayer], Dict[str, Any]]:
    """cost_volume [B, H/4, W/4, D]; mono_feats: MonoEncoder's 6 (patch, cls) layers.

    Returns:
      (outputs, aux): outputs are the 4 (patch [B, L, C], cls [B, C]) DPT inputs, L =
      (H/16)*(W/16); aux has `patch_embed_tokens`, `patch_hw` and the CostVolumeViT aux.
    """
    kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
    tokens, grid = CostVolumePatchEmbed(self.embed_dim, self.num_ch_outs, self.num_ch_proj,
                                        name="patch_embed", **kw)(
        cost_volume, mono_feats[self.patch_mono_layers[0]][0],
        mono_feats[self.patch_mono_layers[1]][0])
    cv_vit = CostVolumeViT(self.embed_dim, self.depth, self.num_heads, self.mlp_ratio,
                           self.fuse_blocks, self.output_blocks,
                           attention_impl=self.attention_impl, scan_blocks=self.scan_blocks,
                           name="vit", **kw)
    outputs, aux = cv_vit(tokens, grid, [mono_feats[j] for j in self.fuse_mono_layers])
    aux = dict(aux, patch_embed_tokens=tokens, patch_hw=grid)
    return outputs, aux
