"""DINOv2 vision transformer (patch 14, cls token, LayerScale) and MVSAnywhere's mono encoder.

Numerics follow the facebookresearch/dinov2 code MVSAnywhere loads (REFERENCE §5, §11):
fused qkv, softmax(q k^T / sqrt(hd)) v, exact GELU, LayerNorm eps 1e-6, LayerScale, and the
position-embedding resize by PyTorch bicubic (A = -0.75) with scale (n + 0.1) / 37.

`Block` is shared with the Triple-Cues Combiner; its attention takes an optional boolean mask
and goes through `jax.nn.dot_product_attention`, so a fused kernel is used where the backend has
one (on CPU, long unmasked attention runs in query blocks: `dot_product_attention`).

Parameter names (`cls_token`, `pos_embed`, `patch_embed/proj`, `blocks_{i}/{norm1, attn/qkv,
attn/proj, ls1, norm2, mlp/fc1, mlp/fc2, ls2}`, `norm`) mirror the PyTorch state dict, see
`drivemvs_jax/convert/vit_dpt.py`.

Scanned blocks (`scan_blocks=True`): a run of consecutive blocks [start, stop) is one
`nn.scan` over a single `Block` whose params are stacked along a leading axis of length
stop - start, logical axis name "layers" (`LAYERS`); the run is named
`blocks_scan_{start}_{stop-1}` (so `blocks_scan_0_11` for a plain 12-block ViT) and its leaves
are the `blocks_{i}` leaves stacked in block order. XLA then compiles one block body per run
instead of one per block (the compile time of the backward drops about 4x for 12 blocks); the
outputs are the same. `stack_scanned_blocks` / `unstack_scanned_blocks` convert between the
two layouts (the converters write the per-block one), `block_runs` says where runs break.
"""
from __future__ import annotations

import contextlib
import math
import re
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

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
# Logical axis name of the stacked-block axis of scanned runs (sharding rule: ("layers", None)).
LAYERS = "layers"


# On the CPU backend, unmasked attention with more queries than this runs in query blocks of
# this many rows (`_query_blocked_attention`); 128 / 256 / 384 measured, 256 fastest.
CPU_QUERY_BLOCK = 256
_cpu_query_blocks = True  # read at trace time; `cpu_query_blocks` switches it


@contextlib.contextmanager
def cpu_query_blocks(enabled: bool):
  """Within the block, programs traced on CPU use (or not) the query-blocked attention.

  bench.train_memory compiles the train step on CPU to say what an accelerator must hold; it
  turns the blocks off so that it compiles the accelerator's program (one attention call).
  """
  global _cpu_query_blocks
  previous, _cpu_query_blocks = _cpu_query_blocks, enabled
  try:
    yield
  finally:
    _cpu_query_blocks = previous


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

  On the CPU backend, with no mask, no explicit implementation and Lq > `CPU_QUERY_BLOCK`, the
  queries run in blocks (same result up to float rounding); every other case is one
  `jax.nn.dot_product_attention` call, so GPU and TPU keep their fused kernels.
  """
  if (_cpu_query_blocks and mask is None and implementation is None
      and q.shape[1] > CPU_QUERY_BLOCK and jax.default_backend() == "cpu"):
    return _query_blocked_attention(q, k, v, CPU_QUERY_BLOCK)
  out = jax.nn.dot_product_attention(q, k, v, mask=mask, implementation=implementation)
  if mask is not None:
    mask = jnp.broadcast_to(mask, (q.shape[0], q.shape[2], q.shape[1], k.shape[1]))
    any_key = jnp.any(mask, axis=-1)  # [B, heads, Lq]
    out = jnp.where(jnp.transpose(any_key, (0, 2, 1))[..., None], out, jnp.zeros_like(out))
  return out


def split_rows(x: Array, axis: int, block: int) -> Array:
  """x with L rows on `axis` -> [ceil(L / block), ...] blocks of `block` rows (leading axis),
  the last one zero-padded (False for bool)."""
  n = -(-x.shape[axis] // block)
  pad = [(0, 0)] * x.ndim
  pad[axis] = (0, n * block - x.shape[axis])
  x = jnp.pad(x, pad)
  return jnp.moveaxis(x.reshape(x.shape[:axis] + (n, block) + x.shape[axis + 1:]), axis, 0)


def merge_rows(blocks: Array, axis: int, length: int) -> Array:
  """Inverse of `split_rows` for `lax.map`'s outputs [n, ..., block, ...]: the first `length`
  rows on `axis` (an axis of one block)."""
  x = jnp.moveaxis(blocks, 0, axis)
  return jax.lax.slice_in_dim(x.reshape(x.shape[:axis] + (-1,) + x.shape[axis + 2:]), 0,
                              length, axis=axis)


def _query_blocked_attention(q: Array, k: Array, v: Array, block: int) -> Array:
  """Unmasked attention with the queries in blocks of `block` rows, one after the other.

  Why: XLA:CPU computes q k^T, the softmax and the product with v over the whole
  [B, heads, Lq, Lk] logits, which at Lq = Lk = 1201 (640x480, 12 heads) is 69 MB and leaves
  the caches on every pass; per block of 256 queries it is 15 MB. Measured on a stack of 4
  ViT-B blocks at L = 1201: 1.27 s vs 1.67 s (docs/DECISIONS.md). q [B, Lq, heads, hd],
  k / v [B, Lk, heads, hd] -> [B, Lq, heads, hd]. Padded query rows are dropped.
  """
  out = jax.lax.map(lambda qb: jax.nn.dot_product_attention(qb, k, v), split_rows(q, 1, block))
  return merge_rows(out, 1, q.shape[1])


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
    gamma = layers.declare_param(self, "gamma", layers.partitioned(init, (layers.EMBED,)),
                                 (self.dim,), self.param_dtype)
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


# --------------------------------------------------------------------------------------------
# Runs of blocks, plain or under nn.scan, and the two parameter layouts.
# --------------------------------------------------------------------------------------------

_BLOCK_NAME = re.compile(r"blocks_(\d+)")
_SCANNED_NAME = re.compile(r"blocks_scan_(\d+)_(\d+)")
BlockRun = Tuple[int, int]  # [start, stop)


def scanned_run_name(start: int, stop: int) -> str:
  """Name of the scanned run of blocks [start, stop): `blocks_scan_{start}_{stop-1}`."""
  return f"blocks_scan_{start}_{stop - 1}"


def block_runs(depth: int, split_before: Sequence[int] = ()) -> Tuple[BlockRun, ...]:
  """Homogeneous runs [start, stop) of `depth` blocks, broken before each of `split_before`.

  E.g. block_runs(12, (2, 5, 8, 11)) = ((0, 2), (2, 5), (5, 8), (8, 11), (11, 12)): the runs
  between the fuse points of the CV ViT / combiner.
  """
  if depth < 1:
    raise ValueError(f"block_runs: depth must be >= 1, got {depth}")
  bad = [b for b in split_before if not 0 <= int(b) < depth]
  if bad:
    raise ValueError(f"block_runs: split points {bad} outside [0, {depth})")
  cuts = sorted({0, depth} | {int(b) for b in split_before})
  return tuple(zip(cuts[:-1], cuts[1:]))


def _scan_step(block: nn.Module, x: Array, _: Any) -> Tuple[Array, Array]:
  y = block(x)
  return y, y  # carry, per-step output (the block output)


def run_blocks(make_block: Callable[[str], nn.Module], start: int, stop: int, x: Array,
               scan: bool, remat: bool = False) -> Tuple[Array, List[Array]]:
  """Runs blocks [start, stop) on x, one module per block or one scanned module.

  Call inside a compact method (or a nowrap helper of one): the blocks become children of
  the calling module.

  Args:
    make_block: name -> a Block (same hyper-parameters for every block of the run).
    start, stop: the run.
    x: [B, L, C] residual stream.
    scan: False: blocks `blocks_{i}`; True: one `nn.scan` named `scanned_run_name(start,
      stop)` with params stacked on a leading "layers" axis.
    remat: rematerialise each block in the backward pass (only its input is kept).

  Returns:
    (x after the run, [each block's output [B, L, C], in block order]).
  """
  if stop <= start:
    raise ValueError(f"run_blocks: empty run [{start}, {stop})")
  if not scan:
    outputs = []
    for i in range(start, stop):
      x = layers.call_remat(remat, make_block(f"blocks_{i}"), x)
      outputs.append(x)
    return x, outputs
  # Inside a scan the loop already keeps the recomputation apart: CSE protection not needed.
  step = nn.remat(_scan_step, prevent_cse=False) if remat else _scan_step
  scanned = nn.scan(step, variable_axes={"params": 0}, split_rngs={"params": True},
                    length=stop - start, metadata_params={nn.PARTITION_NAME: LAYERS})
  x, per_block = scanned(make_block(scanned_run_name(start, stop)), x, None)
  return x, [per_block[j] for j in range(stop - start)]


def _is_box(x: Any) -> bool:
  return isinstance(x, nn.LogicallyPartitioned)


def _stack_leaves(leaves: Sequence[Any], where: str) -> Any:
  """Stacks per-block leaves (arrays, ShapeDtypeStructs or boxed) on a new leading axis."""
  first = leaves[0]
  if _is_box(first):
    if any(not _is_box(l) or tuple(l.names) != tuple(first.names) for l in leaves):
      raise ValueError(f"stack_scanned_blocks: {where}: blocks disagree on logical axes")
    value = _stack_leaves([l.value for l in leaves], where)
    return first.replace(value=value, names=(LAYERS,) + tuple(first.names))
  shapes = {tuple(l.shape) for l in leaves}
  dtypes = {l.dtype for l in leaves}
  if len(shapes) != 1 or len(dtypes) != 1:
    raise ValueError(f"stack_scanned_blocks: {where}: blocks differ in shape/dtype: "
                     f"{sorted(shapes)} {sorted(map(str, dtypes))}")
  if isinstance(first, jax.ShapeDtypeStruct):
    return jax.ShapeDtypeStruct((len(leaves),) + tuple(first.shape), first.dtype)
  if isinstance(first, jax.Array):
    return jnp.stack(leaves)
  return np.stack([np.asarray(l) for l in leaves])


def _unstack_leaf(leaf: Any, n: int, where: str) -> List[Any]:
  if _is_box(leaf):
    if not leaf.names or leaf.names[0] != LAYERS:
      raise ValueError(f"unstack_scanned_blocks: {where}: leading logical axis is "
                       f"{leaf.names[:1]}, expected ('{LAYERS}',)")
    return [leaf.replace(value=v, names=tuple(leaf.names[1:]))
            for v in _unstack_leaf(leaf.value, n, where)]
  if not leaf.shape or leaf.shape[0] != n:
    raise ValueError(f"unstack_scanned_blocks: {where}: leading axis {tuple(leaf.shape)[:1]} "
                     f"is not the run length {n}")
  if isinstance(leaf, jax.ShapeDtypeStruct):
    return [jax.ShapeDtypeStruct(tuple(leaf.shape[1:]), leaf.dtype)] * n
  return [leaf[j] for j in range(n)]


def stack_scanned_blocks(params: Mapping[str, Any], runs: Sequence[BlockRun]
                         ) -> Dict[str, Any]:
  """Per-block layout -> scanned layout, for one module's params (a ViT, CV ViT, combiner).

  Args:
    params: the module's params dict holding `blocks_{i}` (plus anything else, kept as is).
      Leaves may be numpy / jax arrays, ShapeDtypeStructs or LogicallyPartitioned boxes
      (which get the leading "layers" name).
    runs: [start, stop) runs to stack (see `block_runs`); every `blocks_{i}` of params must lie
      in exactly one run.

  Returns:
    A new dict with `blocks_scan_{start}_{stop-1}` (leaves stacked on axis 0) in place of
    the runs' `blocks_{i}`.

  Raises:
    KeyError: a run's block is missing, naming it; ValueError: a block outside every run or
    blocks that do not stack (different shapes).
  """
  out = dict(params)
  for start, stop in runs:
    names = [f"blocks_{i}" for i in range(start, stop)]
    missing = [n for n in names if n not in params]
    if missing:
      raise KeyError(f"stack_scanned_blocks: run [{start}, {stop}) needs {missing}; the params "
                     f"have {sorted(params)}")
    trees = [params[n] for n in names]
    structure = jax.tree.structure(trees[0], is_leaf=_is_box)
    for n, t in zip(names, trees):
      if jax.tree.structure(t, is_leaf=_is_box) != structure:
        raise ValueError(f"stack_scanned_blocks: '{n}' has other leaves than '{names[0]}'")
    leaves = [jax.tree.leaves(t, is_leaf=_is_box) for t in trees]
    paths = [jax.tree_util.keystr(p) for p, _ in
             jax.tree_util.tree_flatten_with_path(trees[0], is_leaf=_is_box)[0]]
    stacked = [_stack_leaves([l[k] for l in leaves], f"{scanned_run_name(start, stop)}{paths[k]}")
               for k in range(len(paths))]
    for n in names:
      del out[n]
    out[scanned_run_name(start, stop)] = jax.tree.unflatten(structure, stacked)
  left = sorted(k for k in out if _BLOCK_NAME.fullmatch(k))
  if left:
    raise ValueError(f"stack_scanned_blocks: {left} are in no run of {list(runs)}")
  return out


def scanned_runs(params: Mapping[str, Any]) -> Tuple[BlockRun, ...]:
  """The [start, stop) runs of the `blocks_scan_*` entries of one module's params, sorted."""
  runs = []
  for k in params:
    m = _SCANNED_NAME.fullmatch(k)
    if m:
      runs.append((int(m.group(1)), int(m.group(2)) + 1))
  return tuple(sorted(runs))


def unstack_scanned_blocks(params: Mapping[str, Any]) -> Dict[str, Any]:
  """Scanned layout -> per-block layout, for one module's params (inverse of stack)."""
  out = dict(params)
  for start, stop in scanned_runs(params):
    name = scanned_run_name(start, stop)
    tree = out.pop(name)
    n = stop - start
    flat, structure = jax.tree_util.tree_flatten_with_path(tree, is_leaf=_is_box)
    split = [_unstack_leaf(leaf, n, f"{name}{jax.tree_util.keystr(p)}") for p, leaf in flat]
    for j in range(n):
      block = f"blocks_{start + j}"
      if block in out:
        raise ValueError(f"unstack_scanned_blocks: '{block}' exists besides '{name}'")
      out[block] = jax.tree.unflatten(structure, [s[j] for s in split])
  return out


def declare_cls_and_pos_embed(module: nn.Module, embed_dim: int, pos_grid: int,
                              param_dtype: Any) -> Tuple[Array, Array]:
  """A ViT's `cls_token` [1, 1, C] and `pos_embed` [1, 1 + pos_grid**2, C] parameters of
  `module` (DINOv2's initialisers; the embedding axis FSDP-partitioned)."""
  cls_token = layers.declare_param(module, "cls_token",
                                   layers.partitioned(nn.initializers.normal(1e-6),
                                                      (None, None, layers.EMBED)),
                                   (1, 1, embed_dim), param_dtype)
  pos_embed = layers.declare_param(module, "pos_embed",
                                   layers.partitioned(nn.initializers.truncated_normal(0.02),
                                                      (None, None, layers.EMBED)),
                                   (1, 1 + pos_grid ** 2, embed_dim), param_dtype)
  return cls_token, pos_embed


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
    scan_blocks: run the blocks as one `nn.scan` (params `blocks_scan_0_{depth-1}`, stacked
      on a leading "layers" axis) instead of `blocks_{i}`; same outputs, faster compile.
    remat: rematerialise every block in the backward pass (see `run_blocks`).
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
  scan_blocks: bool = False
  remat: bool = False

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

    cls_token, pos_embed = declare_cls_and_pos_embed(self, c, self.pos_grid, self.param_dtype)
    x = PatchEmbed(c, p, name="patch_embed", **kw)(images)  # [B, h*w, C]
    aux: Dict[str, Any] = {"patch_embed": x, "patch_hw": (gh, gw)}
    pos = interpolate_pos_embed(pos_embed, (gh, gw), self.interpolate_offset)
    aux["pos_embed_interpolated"] = pos
    x = jnp.concatenate([jnp.broadcast_to(cls_token.astype(x.dtype), (b, 1, c)), x], axis=1)
    x = x + pos.astype(x.dtype)
    aux["block_input_0"] = x

    final_norm = layer_norm("norm", **kw)
    outputs = []
    make_block = lambda name: Block(c, self.num_heads, self.mlp_ratio,
                                    layerscale_init=self.layerscale_init,
                                    attention_impl=self.attention_impl, name=name, **kw)
    x, block_outputs = run_blocks(make_block, 0, self.depth, x, self.scan_blocks, self.remat)
    for i, out in enumerate(block_outputs):
      aux[f"block_output_{i:02d}"] = out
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
    scan_blocks, remat: VisionTransformer.scan_blocks, .remat.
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
  scan_blocks: bool = False
  remat: bool = False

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
                            param_dtype=self.param_dtype, scan_blocks=self.scan_blocks,
                            remat=self.remat, name="vit")
    feats, aux = vit(x, self.layer_indices, norm=True)
    aux["resized_image"] = x
    return feats, aux
