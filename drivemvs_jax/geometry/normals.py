"""Surface normals from depth and intrinsics, as MVSAnywhere's normals loss computes them.

Recipe (REFERENCE §8): Gaussian blur of the depth (5x5, sigma 2, reflect border), back-project
every pixel centre, Sobel derivatives (normalised by 1/8, replicate border) of the X, Y, Z maps,
and the normalised cross product `d/dx x d/dy`. For a fronto-parallel plane this gives +z.
The filters are `drivemvs_jax.geometry.filters` (one convolution each, grad-friendly).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from drivemvs_jax.geometry import filters, warp

Array = Any


def normals_from_depth(depth: Array, invK: Array, blur: bool = True) -> jax.Array:
  """Unit camera-frame normals `[..., H, W, 3]` from z-depth `[..., H, W]`.

  Args:
    depth: `[..., H, W]` metres.
    invK: `[..., 3, 3]` inverse intrinsics at the depth's resolution (pixel centres at +0.5,
      `geometry.warp.backproject`).
    blur: apply the 5x5 sigma-2 Gaussian first (MVSAnywhere does).

  The norm is floored inside the square root, so the gradient stays finite for a degenerate
  zero cross product (F.normalize's max(|n|, 1e-12) has the same forward value).
  """
  depth = jnp.asarray(depth, jnp.float32)
  if blur:
    depth = filters.gaussian_blur(depth)
  points = warp.backproject(depth, invK)  # [..., H, W, 3]
  d_dx, d_dy = filters.sobel(jnp.moveaxis(points, -1, -3))  # [..., 3, H, W] each
  normal = jnp.cross(jnp.moveaxis(d_dx, -3, -1), jnp.moveaxis(d_dy, -3, -1))
  sq_norm = jnp.sum(normal * normal, axis=-1, keepdims=True)
  return normal / jnp.sqrt(jnp.maximum(sq_norm, 1e-24))
