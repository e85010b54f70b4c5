"""Camera algebra: rigid poses (`a_T_b`) and intrinsics that change together with the image.

Every function accepts numpy or jax arrays and returns the same kind, so host-side data code
stays in numpy while jitted model code stays in jnp. Shapes broadcast over leading axes:
poses are `[..., 4, 4]`, intrinsics `[..., 3, 3]` in pixels of the image they describe, with
pixel centres at +0.5 (see `drivemvs_jax.conventions`).

Why intrinsics scale purely multiplicatively: with pixel centres at +0.5, a continuous
coordinate `u` in an image of width W lands at `u * W'/W` after an area-aligned resize to W'
(the `align_corners=False` convention of OpenCV and PyTorch), so `fx` and `cx` scale alike.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

Array = Any


def _xp(*arrays):
  """numpy for host arrays, jax.numpy as soon as any input is a jax array or tracer."""
  return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


# ------------------------------------------------------------------------------------------
# Poses
# ------------------------------------------------------------------------------------------


def invert_pose(a_T_b: Array) -> Array:
  """Inverse of a rigid transform: `[..., 4, 4] a_T_b -> b_T_a`, exact for rotations.

  Uses `R^T, -R^T t` rather than a general matrix inverse (better conditioned in float32).
  """
  xp = _xp(a_T_b)
  rot = a_T_b[..., :3, :3]
  trans = a_T_b[..., :3, 3:]
  rot_t = xp.swapaxes(rot, -1, -2)
  top = xp.concatenate([rot_t, -rot_t @ trans], axis=-1)
  bottom = xp.broadcast_to(xp.asarray([0, 0, 0, 1], dtype=a_T_b.dtype), top.shape[:-2] + (1, 4))
  return xp.concatenate([top, bottom], axis=-2)


def compose(a_T_b: Array, b_T_c: Array) -> Array:
  """`a_T_c = a_T_b @ b_T_c`, `[..., 4, 4]` each (leading axes broadcast)."""
  return a_T_b @ b_T_c


def compose_sequential(a_T_b: Array, b_T_c: Array) -> jax.Array:
  """`a_T_b @ b_T_c` (jnp, float32) with each entry summed over k = 0, 1, 2, 3 in order and
  every product rounded before its addition: PyTorch's CPU float32 product of 4x4 poses bit
  for bit (measured on the release vectors). XLA's dot, and the multiply-adds it fuses under
  jit, differed from it by an ulp in 6 of the public clip's 144 entries, enough to move 459
  depths of the release's prompt transfer (`geometry.prompt_transfer`), exact otherwise.
  """
  a_T_b = jnp.asarray(a_T_b, jnp.float32)
  b_T_c = jnp.asarray(b_T_c, jnp.float32)
  out = None
  for k in range(a_T_b.shape[-1]):
    p = a_T_b[..., :, k, None] * b_T_c[..., None, k, :]
    # LLVM does not contract a multiply into an add through a select (the identity here:
    # p == p fails only for NaN).
    p = jnp.where(p == p, p, 0.0)
    out = p if out is None else out + p
  return out


def relative_pose(a_T_world: Array, b_T_world: Array) -> Array:
  """Pose of frame b seen from frame a: `a_T_b = a_T_world @ world_T_b`, `[..., 4, 4]`."""
  return a_T_world @ invert_pose(b_T_world)


def pose_from_rt(rotation: Array, translation: Array) -> Array:
  """Builds `[..., 4, 4]` from a rotation `[..., 3, 3]` and a translation `[..., 3]`."""
  xp = _xp(rotation, translation)
  top = xp.concatenate([rotation, translation[..., :, None]], axis=-1)
  bottom = xp.broadcast_to(
      xp.asarray([0, 0, 0, 1], dtype=top.dtype), top.shape[:-2] + (1, 4))
  return xp.concatenate([top, bottom], axis=-2)


def rotation_angle(a_T_b: Array) -> Array:
  """Rotation angle in radians of each `[..., 4, 4]` pose (0 for the identity)."""
  xp = _xp(a_T_b)
  trace = a_T_b[..., 0, 0] + a_T_b[..., 1, 1] + a_T_b[..., 2, 2]
  return xp.arccos(xp.clip((trace - 1.0) / 2.0, -1.0, 1.0))


# ------------------------------------------------------------------------------------------
# Intrinsics
# ------------------------------------------------------------------------------------------


def make_intrinsics(fx, fy, cx, cy, dtype=np.float32) -> np.ndarray:
  """A 3x3 pinhole matrix (host-side numpy)."""
  return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=dtype)


def scale_intrinsics(K: Array, sx, sy) -> Array:
  """Intrinsics after scaling the image by (sx, sy): rows 0 and 1 scale multiplicatively.

  Args:
    K: `[..., 3, 3]` in pixels of the original image.
    sx, sy: scalars or arrays broadcastable to `K[..., 0, 0]` (new size / old size).
  """
  xp = _xp(K, sx, sy)
  sx = xp.asarray(sx, dtype=K.dtype)
  sy = xp.asarray(sy, dtype=K.dtype)
  ones = xp.ones_like(sx * sy)
  scale = xp.stack(xp.broadcast_arrays(sx, sy, ones), axis=-1)  # [..., 3]
  return K * scale[..., :, None]


def crop_intrinsics(K: Array, x0, y0) -> Array:
  """Intrinsics of the crop whose top-left corner is pixel (x0, y0) of the original image."""
  xp = _xp(K, x0, y0)
  shift = xp.zeros(K.shape[-2:], dtype=K.dtype)
  if xp is np:
    shift = np.broadcast_to(shift, K.shape).copy()
    shift[..., 0, 2] = x0
    shift[..., 1, 2] = y0
    return K - shift
  x0 = jnp.asarray(x0, K.dtype)
  y0 = jnp.asarray(y0, K.dtype)
  K = K.at[..., 0, 2].add(-x0)
  return K.at[..., 1, 2].add(-y0)


def resize_intrinsics(K: Array, in_hw: tuple[int, int], out_hw: tuple[int, int]) -> Array:
  """Intrinsics after resizing a whole image from `in_hw` to `out_hw` (H, W)."""
  (h_in, w_in), (h_out, w_out) = in_hw, out_hw
  return scale_intrinsics(K, w_out / w_in, h_out / h_in)


def flip_intrinsics_horizontal(K: Array, width: int) -> Array:
  """Intrinsics of a horizontally mirrored image of the given width.

  Pixel coordinate u maps to `width - u`, so `cx -> width - cx`; fx stays positive because the
  mirrored camera's x axis is flipped too (`flip_pose_horizontal`).
  """
  xp = _xp(K)
  if xp is np:
    K = np.array(K, copy=True)
    K[..., 0, 2] = width - K[..., 0, 2]
    return K
  return K.at[..., 0, 2].set(width - K[..., 0, 2])


def flip_pose_horizontal(cam_T_world: Array) -> Array:
  """Extrinsics of the mirrored camera in the mirrored world: `F @ cam_T_world @ F`.

  `F = diag(-1, 1, 1, 1)` mirrors x. Mirroring the world as well as the camera keeps the pose
  rigid (det R = +1), and relative poses become `F @ src_T_ref @ F`, exactly what mirrored
  images with `flip_intrinsics_horizontal` need: warping with the true depth stays
  photo-consistent.
  """
  xp = _xp(cam_T_world)
  flip = xp.diag(xp.asarray([-1.0, 1.0, 1.0, 1.0], dtype=cam_T_world.dtype))
  return flip @ cam_T_world @ flip


def crop_and_resize(image: Array, K: Array, out_hw: tuple[int, int],
                    crop_box: tuple[int, int, int, int] | None = None,
                    method: str = "bilinear") -> tuple[Array, Array]:
  """Crops then resizes an image and its intrinsics together (jnp, jittable for static sizes).

  Args:
    image: `[..., H, W, C]` (or `[..., H, W]` for depth-like maps with method "nearest").
    K: `[..., 3, 3]` in pixels of `image`.
    out_hw: output (H', W').
    crop_box: (x0, y0, width, height) in pixels of `image`, or None for the whole image.
    method: "bilinear" (area-aligned, no antialias: what PyTorch does for feature maps) or
      "nearest" (for depth and masks: never mixes valid and invalid values). For anti-aliased
      downscaling of photographs use the host-side OpenCV path in `data.transforms`.

  Returns:
    (image `[..., H', W', C]`, K `[..., 3, 3]` in pixels of the new image).
  """
  has_channels = method != "nearest" or image.ndim >= 3 and image.shape[-1] in (1, 3, 4)
  if crop_box is not None:
    x0, y0, cw, ch = crop_box
    if has_channels:
      image = image[..., y0:y0 + ch, x0:x0 + cw, :]
    else:
      image = image[..., y0:y0 + ch, x0:x0 + cw]
    K = crop_intrinsics(K, x0, y0)
  in_hw = image.shape[-3:-1] if has_channels else image.shape[-2:]
  K = resize_intrinsics(K, in_hw, out_hw)
  if tuple(in_hw) == tuple(out_hw):
    return image, K
  if method == "nearest":
    # Nearest with the area-aligned rule: output pixel centre (i + 0.5) * in/out.
    h_in, w_in = in_hw
    rows = jnp.floor((jnp.arange(out_hw[0]) + 0.5) * h_in / out_hw[0]).astype(jnp.int32)
    cols = jnp.floor((jnp.arange(out_hw[1]) + 0.5) * w_in / out_hw[1]).astype(jnp.int32)
    axis = -3 if has_channels else -2
    image = jnp.take(jnp.take(jnp.asarray(image), rows, axis=axis), cols, axis=axis + 1)
    return image, K
  shape = image.shape[:-3] + tuple(out_hw) + image.shape[-1:]
  return jax.image.resize(jnp.asarray(image), shape, method=method, antialias=False), K
