"""Source prompts transferred into the reference view (RELEASE.md §5.1, vectors README R.7).

Every valid sample (u, v, z) of a source view's sparse depth is lifted to the source camera,
moved to the reference camera and splatted into the reference image:

    p_src = inv(K_src) (u + 0.5, v + 0.5, 1) z        (pixel centres at +0.5)
    p_ref = R p_src + t                                 ((R, t) = ref_T_src)
    q     = K_ref p_ref
    kept if q_z > min_depth and (floor(q_x / q_z), floor(q_y / q_z)) lies inside the image;
    the value written is q_z, the depth in the reference camera.

Collisions within one source view keep the nearest depth (a z-buffer: scatter-min into a
+inf buffer). `transfer` is the minimum over the views of their positive values, 0 where no
view contributes. This is the release's `transfer_sparse_depth` (float32 throughout, floor
rounding); padded views (`view_valid` False) contribute nothing.

For the matching resolution, min-pool the per-view result with
`drivemvs_jax.models.cost_volume.min_pool_prompts` (the release's `downsample_sparse_depth`,
method "min").

Transferred points of moving objects land where the object was, and sparse points cannot
occlude each other, so the model takes the transfer as a separate input, never merged into
the reference prompt.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

Array = Any

MIN_TRANSFER_DEPTH = 0.01  # metres: the release's `min_depth` of transfer_sparse_depth.


def _product(a: jax.Array, b: jax.Array) -> jax.Array:
  """a * b rounded to float32 before any following addition.

  Under jit XLA contracts `a * b + c` into one fused multiply-add (CPU with FMA units, GPU),
  which rounds once instead of twice and moves a third of the release's transferred depths
  by one ulp (measured on the release vectors). LLVM does not contract through a select; the
  select is the identity here (p == p fails only for NaN, and every input is finite).
  """
  p = a * b
  return jnp.where(p == p, p, 0.0)


def _matvec(m: jax.Array, x: jax.Array) -> jax.Array:
  """m [..., 3, 3] times x [..., 3], summed in the order j = 0, 1, 2 (as PyTorch's einsum)."""
  return ((_product(m[..., 0], x[..., 0:1]) + _product(m[..., 1], x[..., 1:2]))
          + _product(m[..., 2], x[..., 2:3]))


def transfer_source_prompts(src_prompt: Array, src_K: Array, ref_K: Array, ref_T_src: Array,
                            view_valid: Array | None = None,
                            min_depth: float = MIN_TRANSFER_DEPTH,
                            src_invK: Array | None = None) -> tuple[jax.Array, jax.Array]:
  """Projects each source view's prompt into the reference camera with a z-buffer.

  Args:
    src_prompt: [B,N,H,W] sparse depth of the source views (metres, 0 = invalid; NaN and
      non-positive values are invalid too).
    src_K: [B,N,3,3] intrinsics of the source images at H x W.
    ref_K: [B,3,3] intrinsics of the reference image at H x W.
    ref_T_src: [B,N,4,4] source camera -> reference camera.
    view_valid: optional [B,N] bool; False views (padding) contribute nothing.
    min_depth: points with reference depth q_z <= min_depth are dropped.
    src_invK: optional [B,N,3,3] inverse source intrinsics used instead of inv(src_K) (the
      release's batch carries them; for parity only).

  Returns:
    (per_view [B,N,H,W] float32: the depth in the reference camera transferred from each
     source view, 0 where it contributes nothing;
     transfer [B,H,W] float32: the nearest over the valid views, 0 where none).
    Both are constants for autodiff (prompts and poses are data).
  """
  f32 = jnp.float32
  src_prompt = jax.lax.stop_gradient(jnp.asarray(src_prompt, f32))
  if src_prompt.ndim != 4:
    raise ValueError(f"transfer_source_prompts: src_prompt must be [B,N,H,W], found "
                     f"{src_prompt.shape}")
  b, n, h, w = src_prompt.shape
  ref_K = jax.lax.stop_gradient(jnp.asarray(ref_K, f32))
  ref_T_src = jax.lax.stop_gradient(jnp.asarray(ref_T_src, f32))
  if src_invK is None:
    src_K = jnp.asarray(src_K, f32)
    if src_K.shape != (b, n, 3, 3):
      raise ValueError(f"transfer_source_prompts: src_K must be {(b, n, 3, 3)}, found "
                       f"{src_K.shape}")
    src_invK = jnp.linalg.inv(src_K)
  src_invK = jax.lax.stop_gradient(jnp.asarray(src_invK, f32))
  expected = {"src_invK": (src_invK, (b, n, 3, 3)), "ref_K": (ref_K, (b, 3, 3)),
              "ref_T_src": (ref_T_src, (b, n, 4, 4))}
  for name, (arr, shape) in expected.items():
    if arr.shape != shape:
      raise ValueError(f"transfer_source_prompts: {name} must be {shape}, found {arr.shape}")

  valid = jnp.isfinite(src_prompt) & (src_prompt > 0)
  if view_valid is not None:
    view_valid = jnp.asarray(view_valid, bool)
    if view_valid.shape != (b, n):
      raise ValueError(f"transfer_source_prompts: view_valid must be {(b, n)}, found "
                       f"{view_valid.shape}")
    valid = valid & view_valid[:, :, None, None]
  z = jnp.where(valid, src_prompt, 0.0)

  xs = jnp.arange(w, dtype=f32) + 0.5
  ys = jnp.arange(h, dtype=f32) + 0.5
  grid_x, grid_y = jnp.meshgrid(xs, ys, indexing="xy")
  pix = jnp.stack([grid_x, grid_y, jnp.ones_like(grid_x)], axis=-1)  # [H,W,3]

  bcast = lambda m: m[:, :, None, None]  # [B,N,...] -> [B,N,1,1,...]
  p_src = _product(_matvec(bcast(src_invK), pix), z[..., None])  # [B,N,H,W,3]
  p_ref = _matvec(bcast(ref_T_src[..., :3, :3]), p_src) + bcast(ref_T_src[..., :3, 3])
  q = _matvec(ref_K[:, None, None, None], p_ref)

  q_z = q[..., 2]
  in_front = valid & (q_z > min_depth)
  z_safe = jnp.where(in_front, q_z, 1.0)
  u = jnp.floor(q[..., 0] / z_safe)
  v = jnp.floor(q[..., 1] / z_safe)
  # Tested on floats: the cast to int is undefined for values beyond int32 (or NaN).
  kept = in_front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
  cell = (jnp.where(kept, v, 0.0).astype(jnp.int32) * w
          + jnp.where(kept, u, 0.0).astype(jnp.int32))
  view_offset = (jnp.arange(b * n, dtype=jnp.int32) * (h * w)).reshape(b, n, 1, 1)
  # Dropped samples go to an index past the buffer, which mode="drop" ignores.
  flat = jnp.where(kept, view_offset + cell, b * n * h * w)
  buffer = jnp.full((b * n * h * w,), jnp.inf, f32)
  buffer = buffer.at[flat.reshape(-1)].min(jnp.where(kept, q_z, jnp.inf).reshape(-1),
                                           mode="drop")
  nearest = buffer.reshape(b, n, h, w)
  per_view = jnp.where(jnp.isfinite(nearest), nearest, 0.0)
  merged = jnp.min(nearest, axis=1)
  transfer = jnp.where(jnp.isfinite(merged), merged, 0.0)
  return per_view, transfer
