"""Surface normals from depth and intrinsics, as MVSAnywhere's normals loss computes them.

Recipe (REFERENCE §8): Gaussian blur of the depth (5x5, sigma 2, reflect border), back-project
every pixel centre, Sobel derivatives (normalised by 1/8, replicate border) of the X, Y, Z maps,
and the normalised cross product `d/dx x d/dy`. For a fronto-parallel plane this gives +z.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from drivemvs_jax.geometry import warp

Array = Any


def gaussian_kernel1d(size: int, sigma: float) -> np.ndarray:
  """Normalised 1-D Gaussian window centred on the middle tap (kornia's definition)."""
  x = np.arange(size, dtype=np.float64) - size // 2
  if size % 2 == 0:
    x = x + 0.5
  g = np.exp(-(x ** 2) / (2.0 * sigma ** 2))
  return (g / g.sum()).astype(np.float32)


def _filter_separable(x: jax.Array, kx: np.ndarray, ky: np.ndarray, pad_mode: str) -> jax.Array:
  """Cross-correlates the last two axes of `x [..., H, W]` with `ky (rows) x kx (cols)`."""
  rx, ry = len(kx) // 2, len(ky) // 2
  pad = [(0, 0)] * (x.ndim - 2) + [(ry, ry), (rx, rx)]
  xp = jnp.pad(x, pad, mode=pad_mode)
  height, width = x.shape[-2:]
  rows = sum(float(ky[i]) * xp[..., i:i + height, :] for i in range(len(ky)))
  return sum(float(kx[j]) * rows[..., :, j:j + width] for j in range(len(kx)))


def gaussian_blur(x: Array, size: int = 5, sigma: float = 2.0) -> jax.Array:
  """Gaussian blur of `[..., H, W]` with reflect padding (mirror without repeating the edge)."""
  k = gaussian_kernel1d(size, sigma)
  return _filter_separable(jnp.asarray(x), k, k, "reflect")


def sobel(x: Array) -> tuple[jax.Array, jax.Array]:
  """Sobel derivatives (d/dx, d/dy) of `[..., H, W]`, normalised by 1/8, replicate padding."""
  smooth = np.array([1.0, 2.0, 1.0], np.float32)
  diff = np.array([-1.0, 0.0, 1.0], np.float32)
  x = jnp.asarray(x)
  d_dx = _filter_separable(x, diff, smooth, "edge") / 8.0
  d_dy = _filter_separable(x, smooth, diff, "edge") / 8.0
  return d_dx, d_dy


def normals_from_depth(depth: Array, invK: Array, blur: bool = True) -> jax.Array:
  """Unit normals `[..., H, W, 3]` in the camera frame from z-depth `[..., H, W]`.

  Args:
    depth: `[..., H, W]` metres.
    invK: `[..., 3, 3]` inverse intrinsics at the depth's resolution.
    blur: apply the 5x5 sigma-2 Gaussian first (MVSAnywhere does).
  """
  depth = jnp.asarray(depth)
  if blur:
    depth = gaussian_blur(depth)
  points = warp.backproject(depth, invK)  # [..., H, W, 3]
  points_chw = jnp.moveaxis(points, -1, -3)  # [..., 3, H, W]
  d_dx, d_dy = sobel(points_chw)
  normal = jnp.cross(jnp.moveaxis(d_dx, -3, -1), jnp.moveaxis(d_dy, -3, -1))
  norm = jnp.linalg.norm(normal, axis=-1, keepdims=True)
  return normal / jnp.maximum(norm, 1e-12)
