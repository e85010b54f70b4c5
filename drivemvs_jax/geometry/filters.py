"""Image filters on the last two axes `[..., H, W]` with kornia's semantics (losses, normals).

Each filter is one XLA convolution at `Precision.HIGHEST` (a shifted-slice sum compiles 2-3x
slower under `jax.grad`, and GPUs would otherwise drop to TF32 where the losses difference
nearly equal inverse depths). Borders: "zeros", "replicate", "reflect" (PyTorch reflect: the
edge pixel is not repeated).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

Array = Any

BORDERS = ("zeros", "replicate", "reflect")


def _sobel_kernels() -> np.ndarray:
  """kornia's normalised Sobel pair as `[3, 3, 2]` (d/dx, d/dy), cross-correlation taps / 8."""
  d_dx = np.array([[-1, 0, 1], [-2, 0, 2], [-1, 0, 1]], np.float32) / 8.0
  return np.stack([d_dx, d_dx.T], axis=-1)


def gaussian_kernel1d(size: int, sigma: float) -> np.ndarray:
  """Normalised 1-D Gaussian window centred on the middle tap (kornia's definition)."""
  x = np.arange(size, dtype=np.float64) - size // 2
  if size % 2 == 0:
    x = x + 0.5
  g = np.exp(-(x ** 2) / (2.0 * sigma ** 2))
  return (g / g.sum()).astype(np.float32)


def _gaussian_kernel(size: int, sigma: float) -> np.ndarray:
  """kornia's `get_gaussian_kernel2d` (outer product of the 1-D window), `[k, k, 1]`."""
  g = gaussian_kernel1d(size, sigma).astype(np.float64)
  return np.outer(g, g).astype(np.float32)[..., None]


_PASCAL = (np.outer([1.0, 2.0, 1.0], [1.0, 2.0, 1.0]) / 16.0).astype(np.float32)[..., None]


def _border_index(n: int, pad: int, border: str) -> np.ndarray:
  """Source index of each padded position `-pad .. n + pad - 1` ("replicate" or "reflect")."""
  i = np.arange(-pad, n + pad)
  if border == "replicate":
    return np.clip(i, 0, n - 1)
  if n <= pad:
    raise ValueError(f"reflect padding of {pad} needs more than {pad} pixels, got {n}")
  i = np.abs(i)
  return np.where(i > n - 1, 2 * (n - 1) - i, i)


def pad_hw(x: jax.Array, pad: int, border: str, constant=0) -> jax.Array:
  """Pads the last two axes by `pad` with `border` ("zeros": `constant`, "replicate",
  "reflect" = PyTorch reflect, the edge pixel not repeated).

  Replicate and reflect are written as slices and one concatenate per axis: about half the
  graph of `jnp.pad(mode="edge"/"reflect")` under `jax.grad`.
  """
  if border not in BORDERS:
    raise ValueError(f"unknown border {border!r} (expected one of {sorted(BORDERS)})")
  if pad == 0:
    return x
  if border == "zeros":
    widths = [(0, 0)] * (x.ndim - 2) + [(pad, pad), (pad, pad)]
    return jnp.pad(x, widths, constant_values=constant)
  for axis in (x.ndim - 2, x.ndim - 1):
    n = x.shape[axis]
    src = _border_index(n, pad, border)
    parts = [jax.lax.slice_in_dim(x, int(i), int(i) + 1, axis=axis) for i in src[:pad]]
    parts.append(x)
    parts += [jax.lax.slice_in_dim(x, int(i), int(i) + 1, axis=axis) for i in src[-pad:]]
    x = jnp.concatenate(parts, axis=axis)
  return x


def filter2d(x: Array, kernel: np.ndarray, border: str, stride: int = 1) -> jax.Array:
  """Cross-correlation of the last two axes of `x [..., H, W]` with `kernel [k, k, C_out]`.

  One XLA convolution (a shifted-slice sum compiles 2-3x slower under `jax.grad`), at
  `Precision.HIGHEST` so that GPUs do not drop to TF32: the losses difference nearly equal
  inverse depths. Padding (k // 2 each side) by `border` ("zeros", "replicate", "reflect" =
  PyTorch reflect), then `stride`. Returns `[..., H_out, W_out, C_out]`.
  """
  x = jnp.asarray(x, jnp.float32)
  lead, (height, width) = x.shape[:-2], x.shape[-2:]
  padded = pad_hw(x.reshape((-1, height, width)), kernel.shape[0] // 2, border)
  out = jax.lax.conv_general_dilated(
      padded[..., None], jnp.asarray(kernel[:, :, None, :]), (stride, stride), "VALID",
      dimension_numbers=("NHWC", "HWIO", "NHWC"), precision=jax.lax.Precision.HIGHEST)
  return out.reshape(lead + out.shape[1:])


def sobel(x: Array) -> tuple[jax.Array, jax.Array]:
  """kornia `spatial_gradient`: Sobel (d/dx, d/dy) / 8 with replicate border, `[..., H, W]`."""
  out = filter2d(x, _sobel_kernels(), "replicate")
  return out[..., 0], out[..., 1]


def gaussian_blur(x: Array, size: int = 5, sigma: float = 2.0) -> jax.Array:
  """kornia `gaussian_blur2d((size, size), (sigma, sigma))` with its reflect border."""
  return filter2d(x, _gaussian_kernel(size, sigma), "reflect")[..., 0]


def blur_pool2d(x: Array) -> jax.Array:
  """kornia `blur_pool2d(x, 3)`: Pascal 3x3 / 16, stride 2, zero padding 1, on `[..., H, W]`.

  Output `[..., ceil(H/2), ceil(W/2)]`; output pixel o sees input pixels 2o-1, 2o, 2o+1.
  """
  return filter2d(x, _PASCAL, "zeros", stride=2)[..., 0]
