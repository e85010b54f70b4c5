"""Back-projection, projection and image sampling (pure jnp, jittable, vmappable).

Pixel convention: pixel (x, y) covers [x, x+1) x [y, y+1) and has its centre at (x+0.5, y+0.5).
Projected coordinates `uv` are continuous coordinates in that convention, so sampling `uv`
reads array index (u - 0.5, v - 0.5): exactly PyTorch's
`grid_sample(feat, 2 * uv / (W, H) - 1, mode="bilinear", padding_mode="zeros",
align_corners=False)`, which MVSAnywhere uses to warp source features.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from drivemvs_jax import conventions

Array = Any


def pixel_grid(height: int, width: int, dtype=jnp.float32) -> jax.Array:
  """Homogeneous pixel-centre coordinates `[H, W, 3]` = (x + 0.5, y + 0.5, 1)."""
  off = conventions.PIXEL_CENTER_OFFSET
  xs = jnp.arange(width, dtype=dtype) + off
  ys = jnp.arange(height, dtype=dtype) + off
  grid_x, grid_y = jnp.meshgrid(xs, ys, indexing="xy")
  return jnp.stack([grid_x, grid_y, jnp.ones_like(grid_x)], axis=-1)


def backproject(depth: Array, invK: Array) -> jax.Array:
  """Camera-frame 3-D points of every pixel centre.

  Args:
    depth: `[..., H, W]` z-depth in metres.
    invK: `[..., 3, 3]` inverse intrinsics (leading axes broadcast with depth's).

  Returns:
    `[..., H, W, 3]` points `depth * invK @ (x + 0.5, y + 0.5, 1)`.
  """
  height, width = depth.shape[-2:]
  pix = pixel_grid(height, width, dtype=depth.dtype)
  rays = jnp.einsum("...ij,hwj->...hwi", invK, pix)
  return rays * depth[..., None]


def transform_points(a_T_b: Array, points_b: Array) -> jax.Array:
  """`points_a = R @ points_b + t` for `a_T_b [..., 4, 4]` and `points_b [..., 3]`.

  The leading axes of `a_T_b` broadcast against those of `points_b` (add axes to the pose for
  per-pixel maps, e.g. `a_T_b[:, None, None]` for points `[B, H, W, 3]`).
  """
  rot = a_T_b[..., :3, :3]
  trans = a_T_b[..., :3, 3]
  return jnp.einsum("...ij,...j->...i", rot, points_b) + trans


def project(points: Array, K: Array, cam_T_points: Array | None = None,
            eps: float = conventions.PROJECTION_EPS) -> tuple[jax.Array, jax.Array]:
  """Projects 3-D points to pixel coordinates with MVSAnywhere's z guard.

  If `cam_T_points` is given, the 3x4 matrix `K @ cam_T_points[:3]` is formed first and applied
  to the homogeneous points, the order of operations MVSAnywhere's projector uses.

  Args:
    points: `[..., 3]` points (camera frame, or the frame `cam_T_points` maps from).
    K: `[..., 3, 3]` intrinsics of the target image (broadcast against points' leading axes).
    cam_T_points: optional `[..., 4, 4]`.
    eps: the guard. The returned depth is `z' + eps`; pixel coordinates are `uv' / (z' + eps)`,
      except where `|z'| <= eps`, where they are `uv'` (divide by 1) to stay finite.

  Returns:
    (uv `[..., 2]` continuous pixel coordinates with centres at +0.5, z `[...]` depth).
  """
  if cam_T_points is not None:
    proj = K @ cam_T_points[..., :3, :]  # [..., 3, 4]
    cam = jnp.einsum("...ij,...j->...i", proj[..., :3], points) + proj[..., 3]
  else:
    cam = jnp.einsum("...ij,...j->...i", K, points)
  z_raw = cam[..., 2]
  z = z_raw + eps
  denom = jnp.where(jnp.abs(z_raw) > eps, z, jnp.ones_like(z))
  uv = cam[..., :2] / denom[..., None]
  return uv, z


def pixel_rays(invK: Array, height: int, width: int,
               frame_T_cam: Array | None = None) -> tuple[jax.Array, jax.Array]:
  """Per-pixel unit ray directions and origins, optionally expressed in another frame.

  Args:
    invK: `[..., 3, 3]`.
    height, width: image size the intrinsics describe.
    frame_T_cam: optional `[..., 4, 4]` pose of the camera in the target frame.

  Returns:
    (origins `[..., H, W, 3]`, directions `[..., H, W, 3]` unit length).
  """
  pix = pixel_grid(height, width)
  dirs = jnp.einsum("...ij,hwj->...hwi", invK, pix)
  batch = dirs.shape[:-3]
  if frame_T_cam is not None:
    dirs = jnp.einsum("...ij,...hwj->...hwi", frame_T_cam[..., :3, :3], dirs)
    origin = frame_T_cam[..., :3, 3]
    batch = dirs.shape[:-3]
    origins = jnp.broadcast_to(origin[..., None, None, :], batch + (height, width, 3))
  else:
    origins = jnp.zeros(batch + (height, width, 3), dirs.dtype)
  dirs = dirs / jnp.linalg.norm(dirs, axis=-1, keepdims=True)
  return origins, dirs


def _gather_taps(feat: jax.Array, xi: jax.Array, yi: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Reads feat[yi, xi] with zeros outside; returns (values [..., C], inside [...])."""
  height, width = feat.shape[:2]
  inside = (xi >= 0) & (xi < width) & (yi >= 0) & (yi < height)
  flat = jnp.clip(yi, 0, height - 1) * width + jnp.clip(xi, 0, width - 1)
  table = feat.reshape(height * width, -1)
  values = jnp.take(table, flat.reshape(-1), axis=0).reshape(flat.shape + (table.shape[-1],))
  return values * inside[..., None].astype(feat.dtype), inside


def bilinear_sample(feat: Array, uv: Array) -> jax.Array:
  """Bilinear sampling with zero padding: PyTorch `grid_sample(align_corners=False, zeros)`.

  Args:
    feat: `[H, W, C]` (vmap for batches or views).
    uv: `[..., 2]` continuous pixel coordinates, centres at +0.5 (the output of `project`).

  Returns:
    `[..., C]`. Each of the four taps contributes only if it lies inside the image, so samples
    near the border fade towards zero exactly as PyTorch's do.
  """
  x = uv[..., 0] - conventions.PIXEL_CENTER_OFFSET
  y = uv[..., 1] - conventions.PIXEL_CENTER_OFFSET
  x0 = jnp.floor(x)
  y0 = jnp.floor(y)
  wx1 = (x - x0)[..., None]
  wy1 = (y - y0)[..., None]
  wx0 = 1.0 - wx1
  wy0 = 1.0 - wy1
  x0 = x0.astype(jnp.int32)
  y0 = y0.astype(jnp.int32)
  v00, _ = _gather_taps(feat, x0, y0)
  v01, _ = _gather_taps(feat, x0 + 1, y0)
  v10, _ = _gather_taps(feat, x0, y0 + 1)
  v11, _ = _gather_taps(feat, x0 + 1, y0 + 1)
  return (v00 * wx0 + v01 * wx1) * wy0 + (v10 * wx0 + v11 * wx1) * wy1


def nearest_sample(feat: Array, uv: Array) -> tuple[jax.Array, jax.Array]:
  """Value of the pixel whose area contains `uv` (index floor(u), floor(v)), zeros outside.

  Args:
    feat: `[H, W, C]`.
    uv: `[..., 2]` continuous pixel coordinates (centres at +0.5).

  Returns:
    (values `[..., C]`, inside `[...]` bool: the coordinate falls inside the image).
  """
  xi = jnp.floor(uv[..., 0]).astype(jnp.int32)
  yi = jnp.floor(uv[..., 1]).astype(jnp.int32)
  finite = jnp.isfinite(uv[..., 0]) & jnp.isfinite(uv[..., 1])
  values, inside = _gather_taps(feat, xi, yi)
  inside = inside & finite
  return values * inside[..., None].astype(feat.dtype), inside


def warp_image(src_image: Array, ref_depth: Array, ref_K: Array, src_K: Array,
               src_T_ref: Array) -> jax.Array:
  """Renders the reference view from a source image given the reference depth.

  Args:
    src_image: `[H_s, W_s, C]` source image.
    ref_depth: `[H, W]` reference z-depth.
    ref_K, src_K: `[3, 3]` intrinsics of the two images.
    src_T_ref: `[4, 4]` reference-to-source transform.

  Returns:
    `[H, W, C]` the source image sampled at the reprojection of every reference pixel
    (zeros where it falls outside the source image).
  """
  points = backproject(ref_depth, jnp.linalg.inv(ref_K))
  uv, _ = project(points, src_K, cam_T_points=src_T_ref)
  return bilinear_sample(src_image, uv)
