"""Shared building blocks with PyTorch-exact numerics, channels-last.

What lives here:
* resizes that reproduce `torch.nn.functional.interpolate` exactly (bilinear with
  align_corners=True to a size or by a scale factor; bilinear align_corners=False by a scale
  factor or to a size; bicubic A=-0.75 by a scale factor with border clamp, as DINOv2's
  pos-embed resize) and `avg_pool_ceil` (avg_pool2d with ceil_mode=True);
* `Conv` (explicit symmetric PyTorch padding, padding modes zeros/reflect/replicate) and
  `ConvTransposeKS` (transposed conv with kernel == stride, PyTorch orientation);
* MVSAnywhere's `BasicBlock`, DPT's `ResidualConvUnit` and `FeatureFusionBlock`, `MLPStack`
  (MVSAnywhere's MLP class);
* the logical axis names carried by every kernel (one place, mapped to mesh axes by the
  sharding rules in the config).

Resizes are separable gathers plus weighted sums (not interpolation matrices), so the result does
not depend on a backend's matmul precision. Index and weight tables are computed on the host from
static shapes, in float32 exactly as PyTorch's CPU kernels do; the data path stays float32 (or the
compute dtype).
"""
from __future__ import annotations

import math
from typing import Any, Callable, Optional, Sequence, Tuple, Union

from flax import errors as flax_errors
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array
Dtype = Any
Initializer = Callable[..., Array]

# ----------------------------------------------------------------------------------------------
# Logical axis names (DESIGN §7). Kernels are boxed with these via `nn.with_logical_partitioning`;
# `nn.meta.unbox` strips the boxes before Optax / Orbax. Names absent from the rules replicate.
# ----------------------------------------------------------------------------------------------
EMBED = "embed"  # transformer width
MLP = "mlp"  # transformer MLP hidden width
HEADS = "heads"  # attention output (heads * head_dim) of q/k/v or the input of the out-projection
QKV = "qkv"  # fused q|k|v output axis (3 * width)
CONV_IN = "conv_in"  # conv / dense input channels outside the transformers
CONV_OUT = "conv_out"  # conv / dense output channels outside the transformers

CONV_KERNEL_AXES = (None, None, CONV_IN, CONV_OUT)
DENSE_KERNEL_AXES = (CONV_IN, CONV_OUT)

PaddingLike = Union[int, Tuple[int, int], Sequence[Tuple[int, int]]]


def call_remat(enabled: bool, module: nn.Module, *args: Any, **static_kwargs: Any) -> Any:
  """`module(*args, **static_kwargs)`, rematerialised in the backward pass when `enabled`.

  With `enabled`, only the inputs are kept for the gradient and the module's activations are
  recomputed (`nn.remat`, i.e. `jax.checkpoint`): memory for compute. `args` are pytrees of
  arrays (None allowed); `static_kwargs` are closed over, so Python values (sizes, flags) stay
  static. Parameter names are those of the plain call.
  """
  if not enabled:
    return module(*args, **static_kwargs)
  return nn.remat(lambda mdl, *a: mdl(*a, **static_kwargs))(module, *args)


def call_per_frame_remat(module: nn.Module, x: Any, num_frames: int,
                         fn: Optional[Callable[[nn.Module, Any], Any]] = None) -> Any:
  """`fn(module, x)` (default `module(x)`) for x `[B*T, ...]` (a pytree), one frame index at a
  time, each rematerialised.

  For per-image computations (no interaction across B or T) with large activations: `nn.scan`
  over T with the parameters broadcast, so only one frame's activations are live, forward or
  backward (the full-resolution output heads: 0.3 GB per frame and tensor at 640x480). B, the
  axis batches are sharded over, stays whole in every step. Same parameters and outputs as
  `fn(module, x)`.
  """
  fn = fn or (lambda mdl, inputs: mdl(inputs))
  bt = jax.tree.leaves(x)[0].shape[0]
  if num_frames <= 1:
    return nn.remat(fn)(module, x)
  if bt % num_frames:
    raise ValueError(f"call_per_frame_remat: leading axis {bt} is not B*T with T={num_frames}")
  frames = jax.tree.map(lambda a: a.reshape((bt // num_frames, num_frames) + a.shape[1:]), x)
  step = lambda mdl, carry, xt: (carry, fn(mdl, xt))
  scan = nn.scan(nn.remat(step), variable_broadcast="params", split_rngs={"params": False},
                 in_axes=1, out_axes=1, length=num_frames)
  _, ys = scan(module, None, frames)
  return jax.tree.map(lambda y: y.reshape((bt,) + y.shape[2:]), ys)


def partitioned(init: Initializer, axes: Optional[Sequence[Optional[str]]]) -> Initializer:
  """Wraps `init` so its parameter carries logical axis names (no-op when axes is None)."""
  if axes is None:
    return init
  return nn.with_logical_partitioning(init, tuple(axes))


def matmul_last_axis(x: Array, kernel: Array) -> Array:
  """x [..., I] @ kernel [I, O] -> [..., O]: one `dot_general` over x's last axis.

  What `jnp.einsum("...i,io->...o", ...)` lowers to, without einsum's per-call contraction-path
  search while tracing (~3 ms a call, a few hundred calls in the full model).
  """
  return jax.lax.dot_general(x, kernel, (((x.ndim - 1,), (0,)), ((), ())))


def declare_param(module: nn.Module, name: str, init_fn: Initializer, shape: Sequence[int],
                  dtype: Dtype) -> Array:
  """`module.param(name, init_fn, shape, dtype)`, but an existing parameter is read directly.

  When the parameter exists (apply), Flax's `param` re-checks its shape by tracing `init_fn`
  under `jax.eval_shape` on every call: a few ms of tracing per parameter (a truncated-normal
  initialiser is dozens of ops), about 40% of tracing a forward (docs/DECISIONS.md).
  Here the stored shape is compared with `shape` directly (the same check, the same error).
  Creating a parameter (init, or a mutable "params" collection without it) is Flax's `param`.
  """
  shape = tuple(int(s) for s in shape)
  if not module.has_variable("params", name):
    return module.param(name, init_fn, shape, dtype)
  value = nn.meta.unbox(module.get_variable("params", name))
  if np.shape(value) != shape:
    raise flax_errors.ScopeParamShapeError(name, module.scope.path_text, np.shape(value), shape)
  return value


# ----------------------------------------------------------------------------------------------
# Resizes (PyTorch-exact), channels-last: x is [..., H, W, C].
# ----------------------------------------------------------------------------------------------


# Tap tables reproduce PyTorch's CPU kernels, which compute source coordinates and weights in
# float32 (opmath of a float tensor): scale = float(1 / scale_factor) or float(in / out),
# src = scale * (dst + 0.5) - 0.5. Emulating that float32 arithmetic (rather than using exact
# float64 coordinates) matters: at a 140-pixel row the float32 coordinate is off by ~1e-5 px,
# which moves the result by ~3e-5 on a textured image.
_F32 = np.float32


def _linear_taps_align_corners(in_size: int, out_size: int):
  """Tap tables of bilinear align_corners=True: src = dst * (in-1)/(out-1), 0 when out == 1."""
  scale = _F32(in_size - 1) / _F32(out_size - 1) if out_size > 1 else _F32(0.0)
  src = _F32(scale) * np.arange(out_size, dtype=_F32)
  return _linear_taps_from_src(src, in_size)


def _linear_taps_half_pixel(in_size: int, out_size: int, scale_factor: float):
  """Tap tables of bilinear align_corners=False with PyTorch's rule for an explicit scale.

  src = (dst + 0.5) / scale_factor - 0.5, clamped at 0 (linear modes only); the last tap is
  clamped to the last pixel.
  """
  scale = _F32(1.0 / scale_factor)
  src = scale * (np.arange(out_size, dtype=_F32) + _F32(0.5)) - _F32(0.5)
  src = np.maximum(src, _F32(0.0))
  return _linear_taps_from_src(src, in_size)


def _linear_taps_from_src(src: np.ndarray, in_size: int):
  src = src.astype(_F32)
  idx0 = np.minimum(np.floor(src).astype(np.int64), in_size - 1)
  lam = np.clip(src - idx0.astype(_F32), _F32(0.0), _F32(1.0)).astype(_F32)
  idx1 = np.where(idx0 < in_size - 1, idx0 + 1, idx0)
  idx = np.stack([idx0, idx1], axis=-1).astype(np.int32)  # [out, 2]
  w = np.stack([_F32(1.0) - lam, lam], axis=-1)  # [out, 2]
  return idx, w


def _cubic_taps(in_size: int, out_size: int, scale_factor: float, a: float = -0.75):
  """Tap tables of PyTorch bicubic (align_corners=False) with an explicit scale factor.

  src = (dst + 0.5) / scale_factor - 0.5 (no clamp for cubic), t = src - floor(src), four taps
  floor(src) - 1 .. floor(src) + 2 clamped to the border, Keys' kernel with A = a.
  """
  scale = _F32(1.0 / scale_factor)
  src = scale * (np.arange(out_size, dtype=_F32) + _F32(0.5)) - _F32(0.5)
  base = np.minimum(np.floor(src).astype(np.int64), in_size - 1)
  t = np.clip(src - base.astype(_F32), _F32(0.0), _F32(1.0)).astype(_F32)
  a = _F32(a)
  one, two = _F32(1.0), _F32(2.0)

  def cc1(x):  # |x| <= 1
    return ((a + two) * x - (a + _F32(3.0))) * x * x + one

  def cc2(x):  # 1 < |x| < 2
    return ((a * x - _F32(5.0) * a) * x + _F32(8.0) * a) * x - _F32(4.0) * a

  w = np.stack([cc2(t + one), cc1(t), cc1(one - t), cc2(two - t)], axis=-1)  # [out, 4]
  idx = base[:, None] + np.arange(-1, 3)[None, :]
  idx = np.clip(idx, 0, in_size - 1).astype(np.int32)  # [out, 4]
  return idx, w.astype(_F32)


def _apply_taps(x: Array, axis: int, idx: np.ndarray, w: np.ndarray) -> Array:
  """Gathers `idx` [out, n] along `axis` and sums the taps weighted by `w` [out, n]."""
  axis = axis % x.ndim
  out = None
  shape = [1] * x.ndim
  shape[axis] = idx.shape[0]
  for k in range(idx.shape[1]):
    tap = jnp.take(x, jnp.asarray(idx[:, k]), axis=axis)
    term = tap * jnp.asarray(w[:, k].reshape(shape), dtype=x.dtype)
    out = term if out is None else out + term
  return out


def _check_hwc(x: Array, name: str) -> None:
  if x.ndim < 3:
    raise ValueError(f"{name}: expected [..., H, W, C], got shape {x.shape}")


def resize_bilinear_align_corners(x: Array, out_hw: Tuple[int, int]) -> Array:
  """`F.interpolate(mode='bilinear', align_corners=True, size=out_hw)`, channels-last.

  Args:
    x: [..., H, W, C].
    out_hw: output (H', W'); a size of 1 samples index 0, as PyTorch.

  Returns:
    [..., H', W', C].
  """
  _check_hwc(x, "resize_bilinear_align_corners")
  in_h, in_w = x.shape[-3], x.shape[-2]
  out_h, out_w = int(out_hw[0]), int(out_hw[1])
  if out_h < 1 or out_w < 1:
    raise ValueError(f"resize_bilinear_align_corners: output size {out_hw} must be >= 1")
  if (out_h, out_w) == (in_h, in_w):
    return x  # (in-1)/(out-1) == 1: PyTorch copies the input.
  idx, w = _linear_taps_align_corners(in_h, out_h)
  x = _apply_taps(x, -3, idx, w)
  idx, w = _linear_taps_align_corners(in_w, out_w)
  return _apply_taps(x, -2, idx, w)


def scaled_size(size: int, scale_factor: float) -> int:
  """PyTorch's output size for a scale factor: floor(size * scale) in double precision."""
  return int(math.floor(float(size) * float(scale_factor)))


def resize_bilinear_align_corners_by_scale(x: Array, scale_factor: float) -> Array:
  """`nn.Upsample(scale_factor=s, mode='bilinear', align_corners=True)`: floor sizes.

  With align_corners=True PyTorch samples with (in-1)/(out-1) whatever the factor.
  """
  _check_hwc(x, "resize_bilinear_align_corners_by_scale")
  out_hw = (scaled_size(x.shape[-3], scale_factor), scaled_size(x.shape[-2], scale_factor))
  if min(out_hw) < 1:
    raise ValueError(
        f"resize_bilinear_align_corners_by_scale: scale {scale_factor} on {x.shape[-3:-1]} "
        f"gives an empty output {out_hw}")
  return resize_bilinear_align_corners(x, out_hw)


def resize_bilinear_by_scale(x: Array, scale_factor: Union[float, Tuple[float, float]]) -> Array:
  """`F.interpolate(mode='bilinear', align_corners=False, scale_factor=s)`, no antialias.

  Output size floor(in * s); sampling uses the given scale (src = (dst+0.5)/s - 0.5, clamped
  at 0), as PyTorch does when a scale factor is passed (the DINOv2 wrapper's 14/16 resize).

  Args:
    x: [..., H, W, C].
    scale_factor: one factor or (rows, cols).

  Returns:
    [..., floor(H*s_h), floor(W*s_w), C].
  """
  _check_hwc(x, "resize_bilinear_by_scale")
  sh, sw = (scale_factor, scale_factor) if np.isscalar(scale_factor) else scale_factor
  in_h, in_w = x.shape[-3], x.shape[-2]
  out_h, out_w = scaled_size(in_h, sh), scaled_size(in_w, sw)
  if out_h < 1 or out_w < 1:
    raise ValueError(f"resize_bilinear_by_scale: scale {scale_factor} on {(in_h, in_w)} "
                     f"gives an empty output {(out_h, out_w)}")
  idx, w = _linear_taps_half_pixel(in_h, out_h, sh)
  x = _apply_taps(x, -3, idx, w)
  idx, w = _linear_taps_half_pixel(in_w, out_w, sw)
  return _apply_taps(x, -2, idx, w)


def _linear_taps_half_pixel_to_size(in_size: int, out_size: int):
  """Tap tables of bilinear align_corners=False to a size: scale = float32(in) / float32(out)
  (PyTorch divides in float32 when no scale factor is given), src as `_linear_taps_half_pixel`.
  """
  scale = _F32(in_size) / _F32(out_size)
  src = scale * (np.arange(out_size, dtype=_F32) + _F32(0.5)) - _F32(0.5)
  return _linear_taps_from_src(np.maximum(src, _F32(0.0)), in_size)


def resize_bilinear_to_size(x: Array, out_hw: Tuple[int, int]) -> Array:
  """`F.interpolate(mode='bilinear', align_corners=False, size=out_hw)`, no antialias.

  Args:
    x: [..., H, W, C].
    out_hw: output (H', W').

  Returns:
    [..., H', W', C]; the input itself when the size is unchanged (PyTorch's taps are then
    the identity).
  """
  _check_hwc(x, "resize_bilinear_to_size")
  in_h, in_w = x.shape[-3], x.shape[-2]
  out_h, out_w = int(out_hw[0]), int(out_hw[1])
  if out_h < 1 or out_w < 1:
    raise ValueError(f"resize_bilinear_to_size: output size {out_hw} must be >= 1")
  if (out_h, out_w) == (in_h, in_w):
    return x
  idx, w = _linear_taps_half_pixel_to_size(in_h, out_h)
  x = _apply_taps(x, -3, idx, w)
  idx, w = _linear_taps_half_pixel_to_size(in_w, out_w)
  return _apply_taps(x, -2, idx, w)


def avg_pool_ceil(x: Array, cell: int) -> Array:
  """`F.avg_pool2d(x, cell, stride=cell, ceil_mode=True)` (padding 0), channels-last.

  The pooled grid is ceil(H/cell) x ceil(W/cell); a window that overhangs the border is
  averaged over its in-bounds pixels only (PyTorch's divisor for padding 0).

  Args:
    x: [..., H, W, C].
    cell: window size and stride.

  Returns:
    [..., ceil(H/cell), ceil(W/cell), C].
  """
  _check_hwc(x, "avg_pool_ceil")
  if cell < 1:
    raise ValueError(f"avg_pool_ceil: cell must be >= 1, got {cell}")
  h, w, c = x.shape[-3:]
  oh, ow = -(-h // cell), -(-w // cell)
  x = pad_hw(x, ((0, oh * cell - h), (0, ow * cell - w)))
  x = x.reshape(x.shape[:-3] + (oh, cell, ow, cell, c)).sum(axis=(-4, -2))
  rows = np.minimum(cell, h - cell * np.arange(oh))
  cols = np.minimum(cell, w - cell * np.arange(ow))
  count = (rows[:, None] * cols[None, :]).astype(np.float32)[..., None]  # [oh, ow, 1]
  return x / jnp.asarray(count, x.dtype)


def resize_bicubic_by_scale(x: Array, scale_factor: Tuple[float, float],
                            a: float = -0.75) -> Array:
  """`F.interpolate(mode='bicubic', align_corners=False, scale_factor=s)`, no antialias.

  PyTorch semantics: output size floor(in * s); source coordinate (dst+0.5)/s - 0.5 with the
  given s (not the size ratio); taps clamped to the border; Keys' cubic with A = a (-0.75).
  This is DINOv2's position-embedding resize (s = (n + 0.1) / 37).

  Args:
    x: [..., H, W, C].
    scale_factor: (rows, cols).
    a: the cubic kernel's A.

  Returns:
    [..., floor(H*s_h), floor(W*s_w), C].
  """
  _check_hwc(x, "resize_bicubic_by_scale")
  sh, sw = scale_factor
  in_h, in_w = x.shape[-3], x.shape[-2]
  out_h, out_w = scaled_size(in_h, sh), scaled_size(in_w, sw)
  if out_h < 1 or out_w < 1:
    raise ValueError(f"resize_bicubic_by_scale: scale {scale_factor} on {(in_h, in_w)} "
                     f"gives an empty output {(out_h, out_w)}")
  idx, w = _cubic_taps(in_h, out_h, sh, a)
  x = _apply_taps(x, -3, idx, w)
  idx, w = _cubic_taps(in_w, out_w, sw, a)
  return _apply_taps(x, -2, idx, w)


def resize_bicubic_to_size(x: Array, out_hw: Tuple[int, int], a: float = -0.75) -> Array:
  """`F.interpolate(mode='bicubic', align_corners=False, size=out_hw)`: scale = in/out."""
  _check_hwc(x, "resize_bicubic_to_size")
  in_h, in_w = x.shape[-3], x.shape[-2]
  out_h, out_w = int(out_hw[0]), int(out_hw[1])
  idx, w = _cubic_taps(in_h, out_h, out_h / in_h, a)
  x = _apply_taps(x, -3, idx, w)
  idx, w = _cubic_taps(in_w, out_w, out_w / in_w, a)
  return _apply_taps(x, -2, idx, w)


# ----------------------------------------------------------------------------------------------
# Convolutions.
# ----------------------------------------------------------------------------------------------


def _normalize_padding(padding: PaddingLike) -> Tuple[Tuple[int, int], Tuple[int, int]]:
  """int p -> ((p,p),(p,p)); (ph, pw) -> ((ph,ph),(pw,pw)); ((t,b),(l,r)) as is."""
  if isinstance(padding, int):
    return ((padding, padding), (padding, padding))
  padding = tuple(padding)
  if len(padding) == 2 and all(isinstance(p, int) for p in padding):
    return ((padding[0], padding[0]), (padding[1], padding[1]))
  if len(padding) == 2 and all(len(p) == 2 for p in padding):
    return (tuple(padding[0]), tuple(padding[1]))  # type: ignore[return-value]
  raise ValueError("padding must be int, (ph, pw) or ((top, bottom), (left, right)); "
                   f"got {padding}")


_PAD_MODES = {"zeros": None, "reflect": "reflect", "replicate": "edge"}


def pad_hw(x: Array, padding: PaddingLike, mode: str = "zeros") -> Array:
  """Pads the H and W axes of [..., H, W, C] like PyTorch's padding modes.

  'zeros' pads with 0, 'reflect' mirrors without repeating the edge (torch 'reflect'),
  'replicate' repeats the edge pixel.
  """
  if mode not in _PAD_MODES:
    raise ValueError(f"padding mode must be one of {sorted(_PAD_MODES)}, got {mode!r}")
  (t, b), (l, r) = _normalize_padding(padding)
  widths = [(0, 0)] * (x.ndim - 3) + [(t, b), (l, r), (0, 0)]
  if mode == "zeros":
    return jnp.pad(x, widths)
  return jnp.pad(x, widths, mode=_PAD_MODES[mode])


class Conv(nn.Module):
  """2-D convolution with PyTorch's explicit symmetric padding and padding modes.

  Attributes:
    features: output channels.
    kernel_size: (kh, kw) or an int.
    strides: stride, int or (sh, sw).
    dilation: kernel dilation, int or (dh, dw) (PyTorch `dilation`).
    padding: int, (ph, pw) or ((top, bottom), (left, right)); never 'SAME' (Flax's SAME pads
      stride-2 convs asymmetrically, PyTorch does not).
    padding_mode: 'zeros' | 'reflect' | 'replicate'.
    use_bias: add a bias.
    kernel_axes: logical axis names of the [kh, kw, in, out] kernel (None: unboxed).
    dtype: compute dtype; param_dtype: parameter dtype.

  Params: `kernel` [kh, kw, in, out] (PyTorch (out, in, kh, kw) transposed (2, 3, 1, 0)),
  `bias` [out].
  """
  features: int
  kernel_size: Union[int, Tuple[int, int]] = 3
  strides: Union[int, Tuple[int, int]] = 1
  padding: PaddingLike = 0
  padding_mode: str = "zeros"
  dilation: Union[int, Tuple[int, int]] = 1
  use_bias: bool = True
  kernel_init: Initializer = nn.initializers.lecun_normal()
  bias_init: Initializer = nn.initializers.zeros_init()
  kernel_axes: Optional[Tuple[Optional[str], ...]] = CONV_KERNEL_AXES
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x: Array) -> Array:
    """x: [..., H, W, Cin] -> [..., H', W', features]."""
    _check_hwc(x, f"Conv {self.name}")
    kh, kw = ((self.kernel_size, self.kernel_size) if isinstance(self.kernel_size, int)
              else tuple(self.kernel_size))
    sh, sw = (self.strides, self.strides) if isinstance(self.strides, int) else tuple(self.strides)
    in_ch = x.shape[-1]
    kernel = declare_param(self, "kernel", partitioned(self.kernel_init, self.kernel_axes),
                           (kh, kw, in_ch, self.features), self.param_dtype)
    lead = x.shape[:-3]
    x = x.reshape((-1,) + x.shape[-3:]).astype(self.dtype)
    pads = _normalize_padding(self.padding)
    if self.padding_mode != "zeros":
      x = pad_hw(x, pads, self.padding_mode)
      pads = ((0, 0), (0, 0))
    y = jax.lax.conv_general_dilated(
        x, kernel.astype(self.dtype), window_strides=(sh, sw), padding=pads,
        rhs_dilation=((self.dilation, self.dilation) if isinstance(self.dilation, int)
                      else tuple(self.dilation)),
        dimension_numbers=("NHWC", "HWIO", "NHWC"))
    if self.use_bias:
      axes = None if self.kernel_axes is None else (self.kernel_axes[-1],)
      bias = declare_param(self, "bias", partitioned(self.bias_init, axes), (self.features,),
                           self.param_dtype)
      y = y + bias.astype(self.dtype)
    return y.reshape(lead + y.shape[1:])


class ConvTransposeKS(nn.Module):
  """Transposed conv with kernel == stride and no padding (non-overlapping), PyTorch orientation.

  y[b, s*Y + i, s*X + j, o] = bias[o] + sum_c x[b, Y, X, c] * kernel[i, j, c, o]

  which is PyTorch's ConvTranspose2d(k=s, stride=s, padding=0) with its weight (in, out, i, j)
  transposed (2, 3, 0, 1): no kernel flip.

  Attributes:
    features: output channels.
    stride: kernel size and stride s.
  Params: `kernel` [s, s, in, out], `bias` [out].
  """
  features: int
  stride: int
  use_bias: bool = True
  kernel_init: Initializer = nn.initializers.lecun_normal()
  bias_init: Initializer = nn.initializers.zeros_init()
  kernel_axes: Optional[Tuple[Optional[str], ...]] = CONV_KERNEL_AXES
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x: Array) -> Array:
    """x: [..., H, W, Cin] -> [..., s*H, s*W, features]."""
    _check_hwc(x, f"ConvTransposeKS {self.name}")
    s = self.stride
    kernel = declare_param(self, "kernel", partitioned(self.kernel_init, self.kernel_axes),
                           (s, s, x.shape[-1], self.features), self.param_dtype)
    x = x.astype(self.dtype)
    y = jnp.einsum("...hwc,ijco->...hiwjo", x, kernel.astype(self.dtype))
    h, w = x.shape[-3], x.shape[-2]
    y = y.reshape(x.shape[:-3] + (h * s, w * s, self.features))
    if self.use_bias:
      axes = None if self.kernel_axes is None else (self.kernel_axes[-1],)
      bias = declare_param(self, "bias", partitioned(self.bias_init, axes), (self.features,),
                           self.param_dtype)
      y = y + bias.astype(self.dtype)
    return y


class Dense(nn.Module):
  """Linear layer y = x @ kernel + bias with logical axis names on its params.

  Params: `kernel` [in, out] (PyTorch Linear weight (out, in) transposed), `bias` [out].
  """
  features: int
  use_bias: bool = True
  kernel_init: Initializer = nn.initializers.lecun_normal()
  bias_init: Initializer = nn.initializers.zeros_init()
  kernel_axes: Optional[Tuple[Optional[str], Optional[str]]] = DENSE_KERNEL_AXES
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x: Array) -> Array:
    """x: [..., Cin] -> [..., features]."""
    kernel = declare_param(self, "kernel", partitioned(self.kernel_init, self.kernel_axes),
                           (x.shape[-1], self.features), self.param_dtype)
    y = matmul_last_axis(x.astype(self.dtype), kernel.astype(self.dtype))
    if self.use_bias:
      axes = None if self.kernel_axes is None else (self.kernel_axes[-1],)
      bias = declare_param(self, "bias", partitioned(self.bias_init, axes), (self.features,),
                           self.param_dtype)
      y = y + bias.astype(self.dtype)
    return y


# ----------------------------------------------------------------------------------------------
# Blocks.
# ----------------------------------------------------------------------------------------------


class BasicBlock(nn.Module):
  """MVSAnywhere's BasicBlock (modules/layers.py): no norm, biased convs, LeakyReLU(0.2).

  out = lrelu(conv2(lrelu(conv1(x))) + downsample(x)), conv1 3x3 stride s pad 1, conv2 3x3 pad 1;
  downsample (when in != out or s != 1) is a 1x1 conv at stride 1 and a 3x3 stride-s pad-1 conv
  otherwise.

  Params: conv1, conv2, [downsample] (PyTorch `downsample.0`).
  """
  features: int
  stride: int = 1
  negative_slope: float = 0.2
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x: Array) -> Array:
    """x: [B, H, W, Cin] -> [B, ceil(H/s), ceil(W/s), features]."""
    kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
    act = lambda v: nn.leaky_relu(v, self.negative_slope)
    out = act(Conv(self.features, 3, self.stride, 1, name="conv1", **kw)(x))
    out = Conv(self.features, 3, 1, 1, name="conv2", **kw)(out)
    identity = x
    if x.shape[-1] != self.features or self.stride != 1:
      if self.stride == 1:
        identity = Conv(self.features, 1, 1, 0, name="downsample", **kw)(x)
      else:
        identity = Conv(self.features, 3, self.stride, 1, name="downsample", **kw)(x)
    return act(out + identity.astype(out.dtype))


class ResidualConvUnit(nn.Module):
  """DPT's residual conv unit (no BN): x + conv2(relu(conv1(relu(x)))), 3x3 convs with bias."""
  features: int
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x: Array) -> Array:
    """x: [B, H, W, F] -> [B, H, W, F]."""
    kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
    out = Conv(self.features, 3, 1, 1, name="conv1", **kw)(nn.relu(x))
    out = Conv(self.features, 3, 1, 1, name="conv2", **kw)(nn.relu(out))
    return out + x.astype(out.dtype)


class FeatureFusionBlock(nn.Module):
  """DPT's FeatureFusionBlock (no BN, no deconv, no expand, align_corners=True).

  out = x0 (+ RCU1(x1) with a skip input) -> RCU2 -> bilinear align_corners=True resize to
  `size` (x2 when None) -> 1x1 `out_conv` with bias.

  Params: resConfUnit1 (only created when a skip is passed), resConfUnit2, out_conv.
  """
  features: int
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x: Array, skip: Optional[Array] = None,
               size: Optional[Tuple[int, int]] = None) -> Array:
    """x, skip: [B, h, w, F]; returns [B, size..., F] (or [B, 2h, 2w, F])."""
    kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
    out = x
    if skip is not None:
      out = out + ResidualConvUnit(self.features, name="resConfUnit1", **kw)(skip)
    out = ResidualConvUnit(self.features, name="resConfUnit2", **kw)(out)
    if size is None:
      size = (2 * out.shape[-3], 2 * out.shape[-2])
    out = resize_bilinear_align_corners(out, size)
    return Conv(self.features, 1, 1, 0, name="out_conv", **kw)(out)


def _chain_short_axis(x: Array, axis: int, combine: Callable[[Array, Array], Array]) -> Array:
  """Folds `combine` over the entries of `axis`, in index order."""
  axis = axis % x.ndim
  out = jax.lax.index_in_dim(x, 0, axis, keepdims=False)
  for i in range(1, x.shape[axis]):
    out = combine(out, jax.lax.index_in_dim(x, i, axis, keepdims=False))
  return out


def sum_short_axis(x: Array, axis: int = -1) -> Array:
  """Sum over a short axis (a few to a few tens of entries) written as a chain of adds.

  The same value as `jnp.sum(x, axis)` up to float rounding (the adds run in index order).
  Why not `jnp.sum`: XLA:CPU hands such reductions to its YNNPACK library fusion, which on a
  short minor axis ran about 10x slower than the elementwise adds XLA fuses into the producer
  (the cost volume's 16-channel dot product at N=7: 0.97 s of a 3.9 s volume; measured in
  bench, docs/DECISIONS.md). On GPU and TPU the chain fuses into one loop like the reduction.
  """
  return _chain_short_axis(x, axis, jnp.add)


def max_short_axis(x: Array, axis: int = -1) -> Array:
  """`jnp.max(x, axis)` over a short axis as a chain of maximums (see `sum_short_axis`)."""
  return _chain_short_axis(x, axis, jnp.maximum)


def leaky_relu_001(x: Array) -> Array:
  """LeakyReLU with PyTorch's default slope 0.01 (MVSAnywhere's MLP class)."""
  return nn.leaky_relu(x, 0.01)


class MLPStack(nn.Module):
  """Stack of Dense layers with an activation between them (MVSAnywhere's `MLP`).

  features = [c1, ..., cn] gives Dense(c1) act Dense(c2) ... Dense(cn), with the activation
  after the last layer only when `final_activation`. Layer i is named `dense_{i}` (PyTorch
  `net.{2*i}` in MVSAnywhere's Sequential).
  """
  features: Sequence[int]
  activation: Callable[[Array], Array] = leaky_relu_001
  final_activation: bool = False
  kernel_axes: Optional[Tuple[Optional[str], Optional[str]]] = DENSE_KERNEL_AXES
  dtype: Dtype = jnp.float32
  param_dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x: Array) -> Array:
    """x: [..., Cin] -> [..., features[-1]]."""
    n = len(self.features)
    for i, f in enumerate(self.features):
      x = Dense(f, kernel_axes=self.kernel_axes, dtype=self.dtype, param_dtype=self.param_dtype,
                name=f"dense_{i}")(x)
      if i < n - 1 or self.final_activation:
        x = self.activation(x)
    return x
