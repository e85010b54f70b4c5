"""Triple-Cues Combiner (TCC): the CV ViT with mono and metric cues merged at its fuse points.

DESIGN §4.6, paper §3.3. `TripleCuesCombiner` extends MVSAnywhere's `CostVolumeViT`
(models/cv_encoder.py) and keeps its parameter names (`cls_token`, `pos_embed`, `blocks_{i}`,
`fusers_{m}`; with `scan_blocks=True` the runs of blocks between fuse points become
`blocks_scan_{start}_{stop-1}` with stacked params, see models/cv_encoder.py), so MVSAnywhere /
DINOv2 weights load into it unchanged. Before each fuse block
(2, 5, 8, 11; merge m = 0..3) it runs:

1. mono refine    F'mono = F_mono + SA_m(F_mono)           on [mono cls; mono tokens];
2. metric refine  F'met  = F_met + MaskSA_m(F_met)         keys: valid prompt tokens of the
                                                             same frame; the metric stream is
                                                             carried from merge to merge;
3. merge          Z      = F_cv + ReLU(Linear_m(F'mono))    (MVSAnywhere's fuser, `fusers_{m}`)
                  F_cv   = Z + CA_m(Q=Z, K=V=F'met)         keys: valid metric tokens of frames
                                                             t' with |t - t'| <= temporal_radius
                                                             and tokens within spatial_radius
                                                             (Chebyshev, on the token grid) of
                                                             the query's grid position.

SA_m, MaskSA_m and CA_m are pre-LayerNorm attentions whose output projections are initialised
to zero, so at initialisation the combiner is exactly the MVSAnywhere CV ViT; with
`use_mono_refine=False, use_metric=False` it *is* that ViT (same code path, same parameters).
The cls token takes no part in the cross-attention (it has no grid position): its CA output is 0.

The DriveMVS release fuses its prompt tokens additively instead (RELEASE §5.5,
`prompt_fusion="additive"`, normally with `use_mono_refine=False, use_metric=False`): right
after the mono fuser m, F_cv[:, 1:] += PromptFuser_m(F_met) * valid, with PromptFuser_m =
Linear, exact GELU, zero-initialised Linear; the same prompt tokens feed every fuse point and the
cls token is unchanged.

Layout: tokens of a clip arrive as [B*T, L, C] with frames contiguous (row b*T + t, the layout of
the DPT head and the temporal layers); `num_frames` (static) says T. L = h*w row-major.

Masked attention never gathers: a query row with no valid key would make softmax undefined, so
the attention runs with a safe mask (such rows attend to every key) and its result is replaced
by exactly 0 there. Gradients stay finite when all prompts are missing.

Memory: the neighbourhood is factorised as a static [L, L] spatial mask (numpy constant,
L^2 bytes: 1.4 MB for L = 1200 at 640x480) and a static [T, T] frame mask, combined with the
[B, T, L] key validity inside the computation into the [B*T, 1, L, T*L] bool attention mask
(23 MB per clip for L = 1200, T = 4). Without a fused attention kernel the
cross-attention logits are [B*T, heads, L, T*L] floats per merge point: 1.1 GB in float32 for
B=1, T=4, 12 heads, L=1200 (half in bfloat16), and they are kept for the backward pass unless
`remat` is set: then SA_m, MaskSA_m, CA_m and every block keep only their inputs and recompute
the rest in the backward pass.
"""
from __future__ import annotations

from typing import Any, Dict, List, Optional, Sequence, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from drivemvs_jax.models import cv_encoder
from drivemvs_jax.models import layers
from drivemvs_jax.models import vit

Array = jax.Array
Dtype = Any
TokenLayer = Tuple[Array, Array]  # (patch tokens [B, L, C], cls [B, C])
# How prompt tokens enter the CV stream besides the metric cross-attention: not at all, or the
# release's masked additive fusion.
PROMPT_FUSIONS = ("none", "additive")


def spatial_neighbourhood(grid_hw: Tuple[int, int], radius: int) -> np.ndarray:
  """[L, L] bool: token j lies within `radius` of token i in Chebyshev distance (row-major)."""
  h, w = grid_hw
  rows, cols = np.divmod(np.arange(h * w), w)
  dist = np.maximum(np.abs(rows[:, None] - rows[None, :]), np.abs(cols[:, None] - cols[None, :]))
  return dist <= radius


def temporal_neighbourhood(num_frames: int, radius: int) -> np.ndarray:
  """[T, T] bool: |t - t'| <= radius."""
  t = np.arange(num_frames)
  return np.abs(t[:, None] - t[None, :]) <= radius


def masked_attention(q: Array, k: Array, v: Array, mask: Array,
                     implementation: Optional[str] = None,
                     query_chunk: Optional[int] = None) -> Array:
  """softmax(q k^T / sqrt(hd)) v over the keys `mask` allows; exactly 0 for rows with none.

  Args:
    q: [B, Lq, heads, hd].
    k, v: [B, Lk, heads, hd].
    mask: bool broadcastable to [B, 1|heads, Lq, Lk]; True = attend.
    implementation: passed to `jax.nn.dot_product_attention`.
    query_chunk: with Lq > query_chunk, the queries run in chunks of this many rows, one after
      the other (`lax.map`) and each chunk rematerialised: the [B, heads, chunk, Lk] logits of
      one chunk are all that is ever live, forward or backward (XLA's CPU scheduler otherwise
      keeps every attention's logits until the backward pass). Same result as one pass.

  Returns:
    [B, Lq, heads, hd].
  """
  b, lq = q.shape[:2]
  mask = jnp.broadcast_to(mask, (b, mask.shape[1], lq, k.shape[1]))
  if not query_chunk or lq <= query_chunk:
    return _masked_attention(q, k, v, mask, implementation)
  # Padded query rows have no key (mask padded with False): their output is 0, dropped.
  q_chunks = vit.split_rows(q, 1, query_chunk)
  mask_chunks = vit.split_rows(mask, 2, query_chunk)
  chunk = jax.checkpoint(lambda qm: _masked_attention(qm[0], k, v, qm[1], implementation))
  out = jax.lax.map(chunk, (q_chunks, mask_chunks))  # [n, B, chunk, heads, hd]
  return vit.merge_rows(out, 1, lq)


def _masked_attention(q: Array, k: Array, v: Array, mask: Array,
                      implementation: Optional[str]) -> Array:
  """masked_attention in one pass; mask [B, 1|heads, Lq, Lk]."""
  any_key = jnp.any(mask, axis=-1, keepdims=True)  # [B, 1|heads, Lq, 1]
  safe_mask = mask | ~any_key  # every row has a key: softmax is defined everywhere
  out = vit.dot_product_attention(q, k, v, mask=safe_mask, implementation=implementation)
  any_key = jnp.transpose(any_key[..., 0], (0, 2, 1))[..., None]  # [B, Lq, 1|heads, 1]
  return jnp.where(any_key, out, jnp.zeros_like(out))


def _ln(name: str, dtype: Dtype, param_dtype: Dtype) -> nn.LayerNorm:
  return vit.layer_norm(name, dtype, param_dtype)


class RefineSelfAttention(nn.Module):
  """Pre-LN multi-head self-attention with a zero-initialised output projection (SA / MaskSA).

  Returns only the attention branch (the caller adds the residual); with a key mask, a sample
  with no valid key gets exactly 0.
  Params: norm, qkv (Dense C -> 3C), proj (Dense C -> C, zero-init).
  `query_chunk`: see `masked_attention`.
  """
  num_heads: int
  attention_impl: Optional[str] = None
  query_chunk: Optional[int] = None
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x: Array, key_valid: Optional[Array] = None) -> Array:
    """x: [B, L, C]; key_valid: optional [B, L] bool -> [B, L, C]."""
    b, l, c = x.shape
    if c % self.num_heads:
      raise ValueError(f"{self.name}: width {c} not divisible by {self.num_heads} heads")
    kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
    h = _ln("norm", **kw)(x)
    qkv = layers.Dense(3 * c, kernel_axes=(layers.EMBED, layers.QKV), name="qkv", **kw)(h)
    qkv = qkv.reshape(b, l, 3, self.num_heads, c // self.num_heads)
    q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
    if key_valid is None and not self.query_chunk:
      out = vit.dot_product_attention(q, k, v, implementation=self.attention_impl)
    else:
      keys = jnp.ones((b, l), bool) if key_valid is None else key_valid
      out = masked_attention(q, k, v, keys[:, None, None, :], self.attention_impl,
                             self.query_chunk)
    out = layers.Dense(c, kernel_init=nn.initializers.zeros_init(),
                       kernel_axes=(layers.HEADS, layers.EMBED), name="proj", **kw)(
                           out.reshape(b, l, c))
    if key_valid is not None:
      # No valid key at all: the branch gives exactly 0 (not the projection's bias).
      out = jnp.where(jnp.any(key_valid, axis=-1)[:, None, None], out, jnp.zeros_like(out))
    return out


class RefineCrossAttention(nn.Module):
  """Pre-LN multi-head cross-attention with a zero-initialised output projection (CA).

  Params: norm_q, norm_kv, q (Dense C -> C), kv (Dense C -> 2C), proj (Dense C -> C, zero-init).
  `query_chunk`: see `masked_attention`.
  """
  num_heads: int
  attention_impl: Optional[str] = None
  query_chunk: Optional[int] = None
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, queries: Array, keys: Array, mask: Array) -> Array:
    """Cross-attends.

    Args:
      queries: [Bq, Lq, C].
      keys: [Bk, Lk, C] with Bq a multiple of Bk: query rows [g*r, (g+1)*r) (r = Bq/Bk) share
        key set g (the frames of one clip share the clip's metric tokens).
      mask: bool [Bq, 1, Lq, Lk] (shared by the heads).

    Returns:
      [Bq, Lq, C]; exactly 0 for queries whose mask row is all False.
    """
    bq, lq, c = queries.shape
    bk, lk, _ = keys.shape
    if c % self.num_heads or bq % bk:
      raise ValueError(f"{self.name}: width {c} / {self.num_heads} heads, query batch {bq} vs "
                       f"key batch {bk}")
    hd = c // self.num_heads
    kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
    q = layers.Dense(c, kernel_axes=(layers.EMBED, layers.HEADS), name="q", **kw)(
        _ln("norm_q", **kw)(queries)).reshape(bq, lq, self.num_heads, hd)
    kv = layers.Dense(2 * c, kernel_axes=(layers.EMBED, layers.QKV), name="kv", **kw)(
        _ln("norm_kv", **kw)(keys)).reshape(bk, 1, lk, 2, self.num_heads, hd)
    kv = jnp.broadcast_to(kv, (bk, bq // bk) + kv.shape[2:]).reshape(bq, lk, 2, self.num_heads,
                                                                     hd)
    out = masked_attention(q, kv[:, :, 0], kv[:, :, 1], mask, self.attention_impl,
                           self.query_chunk)
    out = layers.Dense(c, kernel_init=nn.initializers.zeros_init(),
                       kernel_axes=(layers.HEADS, layers.EMBED), name="proj", **kw)(
                           out.reshape(bq, lq, c))
    # A query with no valid key gets exactly 0 (not the projection's bias).
    query_has_key = jnp.any(mask[:, 0], axis=-1)  # [Bq, Lq]
    return jnp.where(query_has_key[..., None], out, jnp.zeros_like(out))


class PromptFuser(nn.Module):
  """The release's prompt fuser: Linear(C, C), exact GELU, Linear(C, C) zero-initialised.

  Params: fc1, fc2 (PyTorch `prompt_feat_fusers.{m}.0`, `.2`).
  """
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x: Array) -> Array:
    """x: [B, L, C] -> [B, L, C]."""
    c = x.shape[-1]
    # Input axis only, as MVSAnywhere's fusers (cv_encoder.CostVolumeViT.fuse).
    kw = dict(kernel_axes=(layers.EMBED, None), dtype=self.dtype, param_dtype=self.param_dtype)
    x = nn.gelu(layers.Dense(c, name="fc1", **kw)(x), approximate=False)
    return layers.Dense(c, kernel_init=nn.initializers.zeros_init(), name="fc2", **kw)(x)


class TripleCuesCombiner(cv_encoder.CostVolumeViT):
  """The TCC: `CostVolumeViT` plus mono refinement and neighbourhood-restricted metric cues.

  Attributes (beyond CostVolumeViT's):
    temporal_radius: metric keys come from frames with |t - t'| <= temporal_radius.
    spatial_radius: and from tokens within this Chebyshev distance on the token grid.
    use_mono_refine: add SA_m on the mono tokens before each fuser.
    use_metric: add MaskSA_m on the metric stream and CA_m into the CV stream.
    query_chunk: run SA_m, MaskSA_m and CA_m over chunks of this many queries
      (`masked_attention`); None: all at once.
    prompt_fusion: PROMPT_FUSIONS; "additive" adds PromptFuser_m(metric_tokens) * metric_valid
      to the patch tokens after fuser m (the release). Without metric_tokens it adds exactly 0
      (the release skips the fusers then; the params exist either way).
  Params (new): mono_sa_{m}, metric_sa_{m} (RefineSelfAttention), metric_ca_{m}
  (RefineCrossAttention), all with zero-initialised `proj`; prompt_fusers_{m} (PromptFuser,
  zero-initialised `fc2`) with prompt_fusion="additive".
  """
  temporal_radius: int = 1
  spatial_radius: int = 2
  use_mono_refine: bool = True
  use_metric: bool = True
  query_chunk: Optional[int] = None
  prompt_fusion: str = "none"

  @nn.compact
  def __call__(self, tokens: Array, grid_hw: Tuple[int, int], mono_feats: Sequence[TokenLayer],
               metric_tokens: Optional[Array] = None, metric_valid: Optional[Array] = None,
               *, num_frames: int = 1) -> Tuple[List[TokenLayer], Dict[str, Array]]:
    """Runs the combiner.

    Args:
      tokens: patchified cost volume [B*T, L, C] (frames of a clip contiguous), L = h*w.
      grid_hw: (h, w) token grid.
      mono_feats: one (patch [B*T, L, Cm], cls [B*T, Cm]) per fuse block, in order (mono
        layers 4, 5, 8, 11).
      metric_tokens: prompt-encoder tokens [B*T, L, C] (zero where invalid), or None for no
        prompts (then the CA contributes exactly 0).
      metric_valid: [B*T, L] bool token mask (required with metric_tokens).
      num_frames: T (static).

    Returns:
      (outputs, aux): one (patch [B*T, L, C], cls [B*T, C]) per output block, no final norm;
      aux holds the CostVolumeViT entries plus `metric_ca/before_block{i:02d}` (CA output,
      [B*T, 1+L, C]) when use_metric, and with prompt_fusion="additive"
      `prompt_fuser_out/before_block{i:02d}` (fuser output before the mask, [B*T, L, C]) and
      `fused_tokens/before_block{i:02d}` (the stream entering block i, [B*T, 1+L, C]).
    """
    bt, l, c = tokens.shape
    if c != self.embed_dim:
      raise ValueError(f"TripleCuesCombiner: tokens must be [B*T, L, {self.embed_dim}], got "
                       f"{tokens.shape}")
    if l != grid_hw[0] * grid_hw[1]:
      raise ValueError(f"TripleCuesCombiner: {l} tokens do not fill the grid {grid_hw}")
    if bt % num_frames:
      raise ValueError(f"TripleCuesCombiner: leading axis {bt} is not a multiple of "
                       f"num_frames={num_frames} (expected [B*T, L, C])")
    if len(mono_feats) != len(self.fuse_blocks):
      raise ValueError(f"TripleCuesCombiner: {len(self.fuse_blocks)} fuse blocks need as many "
                       f"mono layers, got {len(mono_feats)}")
    if self.prompt_fusion not in PROMPT_FUSIONS:
      raise ValueError(f"TripleCuesCombiner.prompt_fusion: unknown {self.prompt_fusion!r}; "
                       f"expected one of {PROMPT_FUSIONS}")
    kw = dict(attention_impl=self.attention_impl, dtype=self.dtype,
              param_dtype=self.param_dtype)
    sa_kw = dict(kw, query_chunk=self.query_chunk)
    if self.prompt_fusion == "additive":
      prompt_tokens, prompt_weight = self._prompt_fusion_inputs(tokens, metric_tokens,
                                                                metric_valid)

    if self.use_metric:
      if metric_tokens is None:
        metric_tokens = jnp.zeros_like(tokens)
        metric_valid = jnp.zeros((bt, l), bool)
      if metric_tokens.shape != tokens.shape:
        raise ValueError(f"TripleCuesCombiner: metric_tokens must be {tokens.shape}, got "
                         f"{metric_tokens.shape}")
      if metric_valid is None or metric_valid.shape != (bt, l):
        raise ValueError(f"TripleCuesCombiner: metric_valid must be bool [{bt}, {l}], got "
                         f"{None if metric_valid is None else metric_valid.shape}")
      metric_valid = metric_valid.astype(bool)
      metric = jnp.where(metric_valid[..., None], metric_tokens, 0.0).astype(tokens.dtype)
      ca_mask = self._cross_attention_mask(metric_valid, grid_hw, num_frames)

    x, pos = self.embed_tokens(tokens, grid_hw)
    aux: Dict[str, Array] = {"pos_embed_interpolated": pos, "block0_input": x}
    fuse_at = {blk: m for m, blk in enumerate(self.fuse_blocks)}
    outputs: List[TokenLayer] = []
    for i, stop in self.block_runs():  # runs start at 0 and at each fuse block
      if i in fuse_at:
        m = fuse_at[i]
        mono_patch, mono_cls = mono_feats[m]
        if self.use_mono_refine:
          seq = jnp.concatenate([mono_cls[:, None, :], mono_patch], axis=1)
          seq = seq + layers.call_remat(
              self.remat, RefineSelfAttention(self.num_heads, name=f"mono_sa_{m}", **sa_kw), seq)
          mono_patch, mono_cls = seq[:, 1:], seq[:, 0]
        fused = self.fuse(m, (mono_patch, mono_cls))
        aux[f"fuser_out/before_block{i:02d}"] = fused
        x = x + fused.astype(x.dtype)
        if self.prompt_fusion == "additive":
          prompt_fused = PromptFuser(dtype=self.dtype, param_dtype=self.param_dtype,
                                     name=f"prompt_fusers_{m}")(prompt_tokens)
          aux[f"prompt_fuser_out/before_block{i:02d}"] = prompt_fused
          x = jnp.concatenate(
              [x[:, :1], x[:, 1:] + (prompt_fused * prompt_weight).astype(x.dtype)], axis=1)
        if self.use_metric:
          metric = metric + layers.call_remat(
              self.remat, RefineSelfAttention(self.num_heads, name=f"metric_sa_{m}", **sa_kw),
              metric, metric_valid)
          metric = jnp.where(metric_valid[..., None], metric, 0.0)
          ca = self._cross_attend(m, x[:, 1:], metric, ca_mask, num_frames, kw)
          ca = jnp.concatenate([jnp.zeros_like(ca[:, :1]), ca], axis=1)  # cls: no CA
          aux[f"metric_ca/before_block{i:02d}"] = ca
          x = x + ca.astype(x.dtype)
        if self.prompt_fusion == "additive":
          aux[f"fused_tokens/before_block{i:02d}"] = x
      x, block_outputs = self.run_blocks(i, stop, x)
      self.collect_outputs(i, block_outputs, aux, outputs)
    return outputs, aux

  @nn.nowrap
  def _prompt_fusion_inputs(self, tokens: Array, metric_tokens: Optional[Array],
                            metric_valid: Optional[Array]) -> Tuple[Array, Array]:
    """(prompt tokens [B*T, L, C], weight [B*T, L, 1]) for the additive fusion: zeros without
    prompts, so the fusers add exactly 0."""
    bt, l, _ = tokens.shape
    if metric_tokens is None:
      return jnp.zeros_like(tokens), jnp.zeros((bt, l, 1), tokens.dtype)
    if metric_tokens.shape != tokens.shape:
      raise ValueError(f"TripleCuesCombiner: metric_tokens must be {tokens.shape}, got "
                       f"{metric_tokens.shape}")
    if metric_valid is None or metric_valid.shape != (bt, l):
      raise ValueError(f"TripleCuesCombiner: metric_valid must be [{bt}, {l}], got "
                       f"{None if metric_valid is None else metric_valid.shape}")
    return metric_tokens.astype(tokens.dtype), metric_valid.astype(tokens.dtype)[..., None]

  @nn.nowrap
  def _cross_attention_mask(self, metric_valid: Array, grid_hw: Tuple[int, int],
                            num_frames: int) -> Array:
    """[B*T, 1, L, T*L] bool: neighbourhood (static) & key validity."""
    bt, l = metric_valid.shape
    b = bt // num_frames
    spatial = jnp.asarray(spatial_neighbourhood(grid_hw, self.spatial_radius))  # [L, L]
    frames = jnp.asarray(temporal_neighbourhood(num_frames, self.temporal_radius))  # [T, T]
    valid = metric_valid.reshape(b, 1, 1, num_frames, l)  # key frame t', key token
    mask = (frames[None, :, None, :, None] & spatial[None, None, :, None, :]) & valid
    return mask.reshape(bt, 1, l, num_frames * l)  # [B*T, 1, Lq, T*Lk]

  @nn.nowrap
  def _cross_attend(self, m: int, queries: Array, metric: Array, mask: Array, num_frames: int,
                    kw: Dict[str, Any]) -> Array:
    """CA_m: queries [B*T, L, C] attend to the clip's metric tokens [B*T, L, C] -> [B*T, L, C]."""
    bt, l, c = metric.shape
    keys = metric.reshape(bt // num_frames, num_frames * l, c)  # the clip's T*L metric tokens
    # Rematerialised, the [B*T, heads, L, T*L] logits live only while this CA runs.
    return layers.call_remat(
        self.remat, RefineCrossAttention(self.num_heads, query_chunk=self.query_chunk,
                                         name=f"metric_ca_{m}", **kw), queries, keys, mask)
