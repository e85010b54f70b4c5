"""Depth metrics (MAE, AbsRel, tau<1.25, ...) and the Temporal Alignment Error (TAE).

One spec, two back ends. `depth_metrics` runs on numpy in float64 on the host;
`depth_metrics_jnp` runs the same code on jax.numpy in float32 for the jitted evaluation step.
Both are built from `_per_image_metrics`, so they cannot drift apart.

The spec (DESIGN §9, REFERENCE §10, paper Tab. "depth metric definitions"):

* Prediction and ground truth are depth in metres. The prediction is nearest-upsampled to the
  ground-truth size with PyTorch's `F.interpolate(mode="nearest")` rule
  (`src = min(floor(dst * (in / out)), in - 1)` in float32 arithmetic), which is what
  MVSAnywhere's test.py does.
* Valid pixels: finite GT with `gt > min_depth` (0.5 m, as MVSAnywhere/DVMVS), optionally
  `gt < max_depth` (no cap by default, as MVSAnywhere) and an optional extra mask.
* Per image, over its valid pixels: `mae` = mean |gt - pred| (m); `abs_rel` = mean |gt - pred| /
  gt (%); `tau` = % of pixels with max(gt / pred, pred / gt) < 1.25 (MVSAnywhere's `a1`);
  `delta2`, `delta3` with 1.25^2 and 1.25^3 (%); `rmse` = sqrt(mean (gt - pred)^2) (m);
  `sq_rel` = mean (gt - pred)^2 / gt (m). A prediction <= 0 counts as an outlier for the tau
  family (the ratio is taken as infinite) rather than letting a negative ratio pass the test.
* Images are averaged with equal weight ("frame average", as the paper: first over the valid
  pixels of each image, then over images). Images without valid pixels are skipped and counted.

Near-prompt-free metrics (RELEASE §10): `depth_metrics_np` evaluates the same spec on GT pixels
farther than `radius` px (Chebyshev; the release's 5x5 max-pool = radius 2) from every valid
prompt pixel of the reference view (`near_prompt_mask`). Its keys carry an `_np` suffix
(`mae_np`, `abs_rel_np`, `tau_np`, ..., `valid_px_np`).

Metrics above the LiDAR's coverage (ours): `depth_metrics_above` evaluates the spec on GT pixels
above the highest valid prompt pixel of their column in the reference view (every pixel of a
column without one), `above_prompt_mask`: where a spinning LiDAR's top beam ends and a model
must extrapolate (on dense GT a third of a driving image). Keys carry `_above`.

Two TAEs, reported side by side under different keys:
* `tae`: Video-Depth-Anything's `eval_tae.py` (REFERENCE §15.4), forward splatting; the choices
  are in `temporal_alignment_error`.
* `tae_release` / `tae_release_tol`: the DriveMVS release's corrected TAE (backward lookup with
  bilinear inverse depth, RELEASE §10), without and with the 0.25 occlusion tolerance; in
  `release_tae_pair` and `release_temporal_alignment_error`.
"""

from __future__ import annotations

import csv
import io
import math
import os
from typing import Any, Iterable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from scipy import ndimage

from drivemvs_jax import conventions
from drivemvs_jax import paths
from drivemvs_jax.geometry import cameras

Array = Any

# Keys of the per-image metrics, in the order they appear in tables and CSVs.
METRIC_NAMES = ("mae", "abs_rel", "tau", "delta2", "delta3", "rmse", "sq_rel")
# Metrics reported in percent.
PERCENT_METRICS = ("abs_rel", "tau", "delta2", "delta3")
# Suffix of the metrics on pixels away from the prompts (`depth_metrics_np`).
NP_SUFFIX = "_np"
NP_METRIC_NAMES = tuple(k + NP_SUFFIX for k in METRIC_NAMES)
# Suffix of the metrics above each column's top prompt pixel (`depth_metrics_above`).
ABOVE_SUFFIX = "_above"
ABOVE_METRIC_NAMES = tuple(k + ABOVE_SUFFIX for k in METRIC_NAMES)
# The region families MetricAccumulator takes beside the plain metrics.
REGION_SUFFIXES = (NP_SUFFIX, ABOVE_SUFFIX)
# The release's exclusion radius around prompt pixels: a 5x5 max-pool (RELEASE §10).
NEAR_PROMPT_RADIUS = 2
# The release's occlusion tolerance of `tae_tol` (RELEASE §10); our key is `tae_release_tol`.
RELEASE_TAE_TOLERANCE = 0.25
# Keys of the per-sequence TAEs (percent) that MetricAccumulator.add_tae accepts.
TAE_NAMES = ("tae", "tae_release", "tae_release_tol")


# ------------------------------------------------------------------------------------------
# Nearest resize (PyTorch's floor rule)
# ------------------------------------------------------------------------------------------


def nearest_indices(in_size: int, out_size: int) -> np.ndarray:
  """Source index of every output index for PyTorch `F.interpolate(mode="nearest")`.

  PyTorch (upsample_nearest, no scale_factor given) computes `scale = float(in) / out` in float32
  and `src = min(floor(dst * scale), in - 1)`, with shortcuts for equal sizes and exact 2x that
  give the same values. Reproduced here in float32 so non-integer ratios match bit for bit.

  Returns:
    `[out_size]` int32 indices into an axis of length `in_size`.
  """
  if in_size <= 0 or out_size <= 0:
    raise ValueError(f"nearest_indices: sizes must be positive, got in={in_size}, out={out_size}")
  if in_size == out_size:
    return np.arange(out_size, dtype=np.int32)
  scale = np.float32(in_size) / np.float32(out_size)
  src = np.floor(np.arange(out_size, dtype=np.float32) * scale).astype(np.int64)
  return np.minimum(src, in_size - 1).astype(np.int32)


def nearest_resize(x: Array, out_hw: tuple[int, int]) -> Array:
  """Nearest resize of the last two axes `[..., h, w] -> [..., H, W]` with PyTorch's rule.

  numpy in, numpy out; jax in, jax out (jittable: the indices are static).
  """
  out_h, out_w = int(out_hw[0]), int(out_hw[1])
  in_h, in_w = x.shape[-2:]
  if (in_h, in_w) == (out_h, out_w):
    return x
  rows = nearest_indices(in_h, out_h)
  cols = nearest_indices(in_w, out_w)
  xp = jnp if isinstance(x, jax.Array) else np
  return xp.take(xp.take(x, rows, axis=-2), cols, axis=-1)


# ------------------------------------------------------------------------------------------
# Per-image depth metrics (shared spec)
# ------------------------------------------------------------------------------------------


def _per_image_metrics(xp, pred, gt, mask, min_depth, max_depth):
  """Per-image metrics over the last two axes. `xp` is numpy or jax.numpy.

  Returns a dict of `[...]` arrays (METRIC_NAMES plus `valid_px`); images without valid pixels
  get 0 for every metric and `valid_px` 0 (callers skip them when averaging).
  """
  if pred.shape[-2:] != gt.shape[-2:]:
    pred = nearest_resize(pred, gt.shape[-2:])
  valid = xp.isfinite(gt) & (gt > min_depth)
  if max_depth is not None:
    valid = valid & (gt < max_depth)
  if mask is not None:
    valid = valid & mask.astype(bool)
  # Non-finite predictions are NOT dropped (that would flatter the metrics): they make the
  # image's metrics NaN, which the host path and MetricAccumulator reject loudly.
  valid = xp.broadcast_to(valid, xp.broadcast_shapes(valid.shape, pred.shape))

  # Fill invalid pixels with harmless values so no inf/NaN is ever formed, then mask.
  gt_s = xp.where(valid, gt, 1.0)
  pred_s = xp.where(valid, pred, 1.0)
  weight = valid.astype(gt_s.dtype)
  count = weight.sum(axis=(-2, -1))
  denom = xp.maximum(count, 1.0)

  def mean(values):
    return (values * weight).sum(axis=(-2, -1)) / denom

  diff = gt_s - pred_s
  positive = pred_s > 0
  safe_pred = xp.where(positive, pred_s, 1.0)
  ratio = xp.where(positive, xp.maximum(gt_s / safe_pred, safe_pred / gt_s), xp.inf)
  out = {
      "mae": mean(xp.abs(diff)),
      "abs_rel": 100.0 * mean(xp.abs(diff) / gt_s),
      "tau": 100.0 * mean((ratio < 1.25).astype(gt_s.dtype)),
      "delta2": 100.0 * mean((ratio < 1.25 ** 2).astype(gt_s.dtype)),
      "delta3": 100.0 * mean((ratio < 1.25 ** 3).astype(gt_s.dtype)),
      "rmse": xp.sqrt(mean(diff * diff)),
      "sq_rel": mean(diff * diff / gt_s),
      "valid_px": count,
  }
  return out


def depth_metrics(pred: Array, gt: Array, mask: Array | None = None, *,
                  min_depth: float = conventions.EVAL_MIN_DEPTH,
                  max_depth: float | None = None) -> dict[str, np.ndarray]:
  """Host-side per-image metrics in float64.

  Args:
    pred: `[..., h, w]` predicted depth (m); nearest-upsampled to the GT size if it differs.
    gt: `[..., H, W]` ground-truth depth (m), 0 or non-finite = invalid.
    mask: optional `[..., H, W]` bool, ANDed with the GT validity.
    min_depth: GT must exceed this (0.5 m).
    max_depth: optional cap, GT must be below it.

  Returns:
    dict of `[...]` float64 arrays: METRIC_NAMES (units in the module docstring) and `valid_px`.
  """
  pred = np.asarray(pred, dtype=np.float64)
  gt = np.asarray(gt, dtype=np.float64)
  if gt.ndim < 2 or pred.ndim < 2:
    raise ValueError(f"depth_metrics: pred and gt need [..., H, W], got {pred.shape}, {gt.shape}")
  if pred.shape[:-2] != gt.shape[:-2]:
    raise ValueError(f"depth_metrics: leading axes differ: pred {pred.shape}, gt {gt.shape}")
  if mask is not None:
    mask = np.asarray(mask)
    if mask.shape != gt.shape:
      raise ValueError(f"depth_metrics: mask shape {mask.shape} != gt shape {gt.shape}")
  if not np.all(np.isfinite(pred)):
    raise ValueError(f"depth_metrics: prediction has {int(np.sum(~np.isfinite(pred)))} "
                     "non-finite values")
  with np.errstate(divide="ignore", invalid="ignore"):
    return _per_image_metrics(np, pred, gt, mask, min_depth, max_depth)


def depth_metrics_jnp(pred: Array, gt: Array, mask: Array | None = None, *,
                      min_depth: float = conventions.EVAL_MIN_DEPTH,
                      max_depth: float | None = None) -> dict[str, jax.Array]:
  """Same as `depth_metrics` in jax.numpy (float32, jittable) for the jitted eval step.

  A non-finite prediction at a valid pixel gives NaN metrics for that image (no error can be
  raised under jit); `MetricAccumulator.add` refuses them.
  """
  pred = jnp.asarray(pred, dtype=jnp.float32)
  gt = jnp.asarray(gt, dtype=jnp.float32)
  if pred.shape[:-2] != gt.shape[:-2]:
    raise ValueError(f"depth_metrics_jnp: leading axes differ: pred {pred.shape}, gt {gt.shape}")
  if mask is not None:
    mask = jnp.asarray(mask)
    if mask.shape != gt.shape:
      raise ValueError(f"depth_metrics_jnp: mask shape {mask.shape} != gt shape {gt.shape}")
  return _per_image_metrics(jnp, pred, gt, mask, min_depth, max_depth)


# ------------------------------------------------------------------------------------------
# Metrics away from the prompts (*_np)
# ------------------------------------------------------------------------------------------


def _valid_prompt(prompt: np.ndarray) -> np.ndarray:
  """Prompt pixels with a return: finite and > 0 (NaN compares quietly)."""
  with np.errstate(invalid="ignore"):
    return np.isfinite(prompt) & (prompt > 0)


def near_prompt_mask(prompt: Array, radius: int = NEAR_PROMPT_RADIUS) -> np.ndarray:
  """Pixels within Chebyshev distance `radius` of a valid prompt pixel.

  The release's `max_pool2d(prompt > 0, 2r + 1, stride 1, padding r)`: max-pool pads with -inf,
  so pixels near the border only see the in-image part of their window (= zero padding here).

  Args:
    prompt: `[..., H, W]` sparse depth (m); valid where finite and > 0.
    radius: half-size of the square window in pixels (>= 0; 0 = the prompt pixels themselves).

  Returns:
    `[..., H, W]` bool.
  """
  prompt = np.asarray(prompt)
  if prompt.ndim < 2:
    raise ValueError(f"near_prompt_mask: prompt needs [..., H, W], got {prompt.shape}")
  radius = int(radius)
  if radius < 0:
    raise ValueError(f"near_prompt_mask: radius must be >= 0, got {radius}")
  valid = _valid_prompt(prompt)
  size = (1,) * (prompt.ndim - 2) + (2 * radius + 1, 2 * radius + 1)
  return ndimage.maximum_filter(valid, size=size, mode="constant", cval=False)


def depth_metrics_np(pred: Array, gt: Array, mask: Array | None = None,
                     prompt: Array | None = None, radius: int = NEAR_PROMPT_RADIUS, *,
                     min_depth: float = conventions.EVAL_MIN_DEPTH,
                     max_depth: float | None = None) -> dict[str, np.ndarray]:
  """`depth_metrics` on GT pixels farther than `radius` px from every valid prompt pixel.

  Args:
    pred: `[..., h, w]` predicted depth (m), nearest-upsampled to the GT size if it differs.
    gt: `[..., H, W]` ground-truth depth (m).
    mask: optional `[..., H, W]` bool, ANDed with the GT validity.
    prompt: `[..., H, W]` prompt depth of the reference view at the GT resolution (the
      release's `full_res_prompt`). None: nothing is excluded and the values equal the plain
      metrics, as the release reports when a dataset has no full-resolution prompt.
    radius: exclusion radius in pixels (the release's 2 = its 5x5 max-pool).

  Returns:
    dict of `[...]` float64 arrays keyed `NP_METRIC_NAMES` (`mae_np`, `abs_rel_np`, `tau_np`,
    ...) and `valid_px_np`.
  """
  gt_shape = np.shape(gt)
  keep = None if mask is None else np.asarray(mask, dtype=bool)
  if prompt is not None:
    prompt = np.asarray(prompt)
    if prompt.shape != gt_shape:
      raise ValueError(f"depth_metrics_np: prompt shape {prompt.shape} != gt shape {gt_shape}")
    far = ~near_prompt_mask(prompt, radius)
    keep = far if keep is None else keep & far
  plain = depth_metrics(pred, gt, keep, min_depth=min_depth, max_depth=max_depth)
  return {k + NP_SUFFIX: v for k, v in plain.items()}


def above_prompt_mask(prompt: Array) -> np.ndarray:
  """Pixels above the highest valid prompt pixel of their column (all of a column without one).

  Args:
    prompt: `[..., H, W]` sparse depth (m); valid where finite and > 0.

  Returns:
    `[..., H, W]` bool.
  """
  prompt = np.asarray(prompt)
  if prompt.ndim < 2:
    raise ValueError(f"above_prompt_mask: prompt needs [..., H, W], got {prompt.shape}")
  valid = _valid_prompt(prompt)
  height = prompt.shape[-2]
  top = np.where(valid.any(-2), valid.argmax(-2), height)  # [..., W] first row with a return
  rows = np.arange(height).reshape((height, 1))
  return rows < top[..., None, :]


def depth_metrics_above(pred: Array, gt: Array, prompt: Array, mask: Array | None = None, *,
                        min_depth: float = conventions.EVAL_MIN_DEPTH,
                        max_depth: float | None = None) -> dict[str, np.ndarray]:
  """`depth_metrics` on GT pixels above each column's top prompt pixel (`above_prompt_mask`).

  Args:
    pred: `[..., h, w]` predicted depth (m), nearest-upsampled to the GT size if it differs.
    gt: `[..., H, W]` ground-truth depth (m).
    prompt: `[..., H, W]` prompt depth of the reference view at the GT resolution.
    mask: optional `[..., H, W]` bool, ANDed with the GT validity.

  Returns:
    dict of `[...]` float64 arrays keyed `ABOVE_METRIC_NAMES` and `valid_px_above`.
  """
  prompt = np.asarray(prompt)
  if prompt.shape != np.shape(gt):
    raise ValueError(f"depth_metrics_above: prompt shape {prompt.shape} != gt shape "
                     f"{np.shape(gt)}")
  keep = above_prompt_mask(prompt)
  if mask is not None:
    keep = keep & np.asarray(mask, dtype=bool)
  plain = depth_metrics(pred, gt, keep, min_depth=min_depth, max_depth=max_depth)
  return {k + ABOVE_SUFFIX: v for k, v in plain.items()}


# ------------------------------------------------------------------------------------------
# Temporal Alignment Error
# ------------------------------------------------------------------------------------------


def _splat_last_write(u: np.ndarray, v: np.ndarray, z: np.ndarray, ok: np.ndarray,
                      height: int, width: int) -> np.ndarray:
  """Splats `z` at integer pixels (u, v) into a zero map; on collisions the last write wins.

  "Last" is in row-major order of the source pixels (the order of the flattened arrays), so the
  result is deterministic. VDA's `proj[y, x] = z` has no defined order on GPU.
  """
  out = np.zeros(height * width, dtype=np.float64)
  flat = v[ok].astype(np.int64) * width + u[ok].astype(np.int64)
  # numpy fancy assignment with repeated indices keeps the last value (documented behaviour).
  out[flat] = z[ok]
  return out.reshape(height, width)


def _tae_pair(depth_src: np.ndarray, depth_dst: np.ndarray, K_src: np.ndarray,
              K_dst: np.ndarray, dst_T_src: np.ndarray, mask_dst: np.ndarray) -> float:
  """AbsRel (fraction) of `depth_src` warped into the destination view against `depth_dst`."""
  height, width = depth_src.shape
  # Integer pixel coordinates, no +0.5: VDA's convention for this metric (REFERENCE §15.4).
  ys, xs = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64),
                       indexing="ij")
  fx, fy, cx, cy = K_src[0, 0], K_src[1, 1], K_src[0, 2], K_src[1, 2]
  pts = np.stack([(xs - cx) * depth_src / fx, (ys - cy) * depth_src / fy, depth_src], axis=-1)
  pts = pts.reshape(-1, 3) @ dst_T_src[:3, :3].T + dst_T_src[:3, 3]
  z = pts[:, 2]
  in_front = z > 0  # VDA keeps z <= 0 points; they only ever fail its `proj > 0` test.
  safe_z = np.where(in_front, z, 1.0)
  u = np.round(pts[:, 0] * K_dst[0, 0] / safe_z + K_dst[0, 2])  # round half to even, as torch
  v = np.round(pts[:, 1] * K_dst[1, 1] / safe_z + K_dst[1, 2])
  ok = in_front & np.isfinite(u) & np.isfinite(v) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
  ok &= np.isfinite(depth_src.reshape(-1)) & (depth_src.reshape(-1) > 0)
  if not ok.any():
    return 0.0
  proj = _splat_last_write(u, v, z, ok, height, width)
  sel = (proj > 0) & (depth_dst > 0) & mask_dst
  if not sel.any():
    return 0.0
  return float(np.mean(np.abs(depth_dst[sel] - proj[sel]) / depth_dst[sel]))


def align_disparity(pred_depth: np.ndarray, gt_depth: np.ndarray,
                    max_depth: float) -> np.ndarray:
  """VDA's sequence-level least-squares scale and shift in disparity space.

  Fits `s * (1 / pred) + t ~ 1 / gt` over pixels with `1e-3 < gt < max_depth` (all frames at
  once), clips the aligned disparity at >= 1e-3, returns depth clipped to [1e-3, max_depth].
  VDA fits the network's disparity output; ours is depth, so its reciprocal is fitted.
  """
  pred_depth = np.asarray(pred_depth, np.float64)
  gt_depth = np.asarray(gt_depth, np.float64)
  valid = (gt_depth > 1e-3) & (gt_depth < max_depth)
  if valid.sum() < 2:
    raise ValueError("align_disparity: fewer than 2 valid GT pixels in the sequence")
  pred_disp = 1.0 / np.clip(pred_depth, 1e-3, None)
  gt_disp = 1.0 / (gt_depth[valid] + 1e-8)
  design = np.stack([pred_disp[valid], np.ones(valid.sum())], axis=-1)
  (scale, shift), *_ = np.linalg.lstsq(design, gt_disp, rcond=None)
  aligned = np.clip(scale * pred_disp + shift, 1e-3, None)
  return np.clip(1.0 / aligned, 1e-3, max_depth)


def temporal_alignment_error(depths: Array, K: Array, cam_T_world: Array,
                             masks: Array | None = None, *, normalization: str = "vda",
                             align: str = "none", gt_depths: Array | None = None,
                             max_depth: float | None = None) -> float:
  """TAE (%) of a predicted depth sequence (paper supplement; VDA `eval_tae.py`).

  For each consecutive pair (k, k+1): back-project depth k at **integer** pixel coordinates
  (VDA's convention, unlike the +0.5 used elsewhere), move the points with
  `cam_{k+1}_T_cam_k`, project, **round** (half to even), and splat z into an empty map where
  the **last write wins** in row-major order of the source pixels (deterministic; VDA has no
  z-buffer and no defined order). AbsRel against depth k+1 on pixels where the splat > 0,
  depth k+1 > 0 and the mask of frame k+1 is set. Then the reverse direction. A direction with
  nothing to compare contributes 0, as in VDA. Points that land behind the camera (z <= 0) are
  dropped before splatting (VDA would splat them and then discard them via `proj > 0`, except
  that they could overwrite a valid value: we do not reproduce that corner case).

  Args:
    depths: `[N, H, W]` predicted depth (m) of N >= 2 consecutive frames.
    K: `[3, 3]` or `[N, 3, 3]` intrinsics at H x W. With per-frame K, the source frame's K
      back-projects and the destination's projects (VDA uses frame k's K for both directions;
      identical when K is constant).
    cam_T_world: `[N, 4, 4]` extrinsics.
    masks: optional `[N, H, W]` bool (VDA's optional per-frame evaluation mask); all True if None.
    normalization: "vda" divides the summed pair errors by 2 (N - 1), the number of terms (VDA's
      code); "paper" by 2N as the paper's formula writes.
    align: "none" (default: our model is metric) or "disparity" (VDA's least-squares scale and
      shift of the disparity over the whole sequence; needs `gt_depths` and `max_depth`).
    gt_depths: `[N, H, W]` GT depth, only used by `align="disparity"`.
    max_depth: cap used by the alignment (VDA clips depth to [1e-3, max_depth]).

  Returns:
    TAE in percent (float).
  """
  depths = np.asarray(depths, dtype=np.float64)
  if depths.ndim != 3 or depths.shape[0] < 2:
    raise ValueError(f"temporal_alignment_error: depths must be [N>=2, H, W], got {depths.shape}")
  num = depths.shape[0]
  K = np.asarray(K, dtype=np.float64)
  if K.shape == (3, 3):
    K = np.broadcast_to(K, (num, 3, 3))
  if K.shape != (num, 3, 3):
    raise ValueError(f"temporal_alignment_error: K must be [3,3] or [{num},3,3], got {K.shape}")
  cam_T_world = np.asarray(cam_T_world, dtype=np.float64)
  if cam_T_world.shape != (num, 4, 4):
    raise ValueError(
        f"temporal_alignment_error: cam_T_world must be [{num},4,4], got {cam_T_world.shape}")
  if masks is None:
    masks = np.ones(depths.shape, dtype=bool)
  masks = np.asarray(masks, dtype=bool)
  if masks.shape != depths.shape:
    raise ValueError(f"temporal_alignment_error: masks {masks.shape} != depths {depths.shape}")
  if normalization not in ("vda", "paper"):
    raise ValueError(f"temporal_alignment_error: normalization must be 'vda' or 'paper', "
                     f"got {normalization!r}")
  if align == "disparity":
    if gt_depths is None or max_depth is None:
      raise ValueError("temporal_alignment_error: align='disparity' needs gt_depths and max_depth")
    gt_depths = np.asarray(gt_depths, np.float64)
    if gt_depths.shape != depths.shape:
      raise ValueError(f"temporal_alignment_error: gt_depths {gt_depths.shape} != depths "
                       f"{depths.shape}")
    depths = align_disparity(depths, gt_depths, max_depth)
  elif align != "none":
    raise ValueError(
        f"temporal_alignment_error: align must be 'none' or 'disparity', got {align!r}")

  total = 0.0
  for k in range(num - 1):
    # VDA's T_21 = inv(world_T_cam_2) @ world_T_cam_1 is cam_{k+1}_T_cam_k.
    next_T_cur = cameras.relative_pose(cam_T_world[k + 1], cam_T_world[k])
    cur_T_next = cameras.relative_pose(cam_T_world[k], cam_T_world[k + 1])
    total += _tae_pair(depths[k], depths[k + 1], K[k], K[k + 1], next_T_cur, masks[k + 1])
    total += _tae_pair(depths[k + 1], depths[k], K[k + 1], K[k], cur_T_next, masks[k])
  denom = 2 * (num - 1) if normalization == "vda" else 2 * num
  return 100.0 * total / denom


# ------------------------------------------------------------------------------------------
# The release's corrected TAE (backward lookup)
# ------------------------------------------------------------------------------------------


def _bilinear_zero_padded(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
  """Bilinear samples of `image [H, W]` at pixel-index coordinates `x, y [P]` (float64).

  Out-of-image neighbours contribute 0 with their weight: `grid_sample(padding_mode="zeros")`.
  """
  height, width = image.shape
  x0 = np.floor(x)
  y0 = np.floor(y)
  wx1 = x - x0
  wy1 = y - y0
  # Far-away coordinates only need to stay out of the image; clipping keeps int casts safe.
  x0 = np.clip(x0, -2, width + 1).astype(np.int64)
  y0 = np.clip(y0, -2, height + 1).astype(np.int64)
  out = np.zeros(x.shape, dtype=np.float64)
  for dy, wy in ((0, 1.0 - wy1), (1, wy1)):
    for dx, wx in ((0, 1.0 - wx1), (1, wx1)):
      xi, yi = x0 + dx, y0 + dy
      inside = (xi >= 0) & (xi < width) & (yi >= 0) & (yi < height)
      values = image[np.where(inside, yi, 0), np.where(inside, xi, 0)]
      out += np.where(inside, wx * wy * values, 0.0)
  return out


def release_lookup(depth: Array, K: Array, other_T_cam: Array,
                   other_depth: Array) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """For every pixel, the depth of its 3D point in the other camera and the other map's depth.

  The release's `lookup_depth` (RELEASE §10), float64. Each pixel is lifted at (u + 0.5, v + 0.5)
  with its own depth (1 where invalid, so every value stays finite), moved by `other_T_cam` and
  projected: `expected` = z in the other camera, continuous coordinates x = q_x / q_z - 0.5,
  y = q_y / q_z - 0.5 (q_z clamped at 1e-6). `observed` = 1 / bilinear(1 / other_depth) at
  (x, y), with invalid other pixels at 0 inverse depth, zero padding and the clamp at 1e-9 (so
  1e9 where nothing supports it). Valid: z > 1e-6, 0 <= x <= W - 1, 0 <= y <= H - 1, own depth
  valid and bilinear(other validity) > 0.999 (all four neighbours that carry weight are valid).

  Args:
    depth: `[H, W]` depth (m) of this frame; valid where finite and > 0.
    K: `[3, 3]` intrinsics used for lifting and projecting.
    other_T_cam: `[4, 4]` pose of this camera in the other (maps points here to there).
    other_depth: `[H, W]` depth (m) of the other frame.

  Returns:
    expected, observed `[H, W]` float64 and valid `[H, W]` bool.
  """
  depth = np.asarray(depth, dtype=np.float64)
  other = np.asarray(other_depth, dtype=np.float64)
  K = np.asarray(K, dtype=np.float64)
  T = np.asarray(other_T_cam, dtype=np.float64)
  height, width = depth.shape
  if other.shape != depth.shape:
    raise ValueError(f"release_lookup: depth shapes differ: {depth.shape} vs {other.shape}")
  with np.errstate(invalid="ignore"):
    own_valid = np.isfinite(depth) & (depth > 0)
    other_valid = np.isfinite(other) & (other > 0)
  rows, cols = np.meshgrid(np.arange(height, dtype=np.float64),
                           np.arange(width, dtype=np.float64), indexing="ij")
  pix = np.stack([cols + 0.5, rows + 0.5, np.ones_like(cols)], axis=0).reshape(3, -1)
  safe_depth = np.where(own_valid, depth, 1.0).reshape(1, -1)
  points = (np.linalg.inv(K) @ pix) * safe_depth
  points = T[:3, :3] @ points + T[:3, 3:4]
  proj = K @ points
  expected = proj[2]
  safe_z = np.maximum(expected, 1e-6)
  x = proj[0] / safe_z - 0.5
  y = proj[1] / safe_z - 0.5
  inside = (expected > 1e-6) & (x >= 0) & (x <= width - 1) & (y >= 0) & (y <= height - 1)
  # grid_sample(align_corners=False) normalises g = 2 (x + 0.5) / W - 1 and unnormalises
  # ((g + 1) W - 1) / 2: the round trip is x up to rounding, kept for bit-level parity.
  x_s = ((2.0 * (x + 0.5) / width - 1.0 + 1.0) * width - 1.0) / 2.0
  y_s = ((2.0 * (y + 0.5) / height - 1.0 + 1.0) * height - 1.0) / 2.0
  inv_other = np.where(other_valid, 1.0 / np.maximum(np.where(other_valid, other, 1.0), 1e-6),
                       0.0)
  inv_observed = _bilinear_zero_padded(inv_other, x_s, y_s)
  support = _bilinear_zero_padded(other_valid.astype(np.float64), x_s, y_s)
  observed = 1.0 / np.maximum(inv_observed, 1e-9)
  valid = inside & (support > 0.999) & own_valid.reshape(-1)
  shape = (height, width)
  return expected.reshape(shape), observed.reshape(shape), valid.reshape(shape)


def _release_one_way(depth: np.ndarray, other_depth: np.ndarray, K: np.ndarray,
                     other_T_cam: np.ndarray, tolerance: float | None) -> float | None:
  """Mean relative error of one direction; None when no pixel is left."""
  expected, observed, valid = release_lookup(depth, K, other_T_cam, other_depth)
  if not valid.any():
    return None
  error = np.abs(expected[valid] - observed[valid]) / observed[valid]
  if tolerance is not None:
    error = error[error < tolerance]
    if error.size == 0:
      return None
  return float(np.mean(error))


def release_tae_pair(depth_a: Array, depth_b: Array, K: Array, b_T_a: Array,
                     tolerance: float | None = None) -> float | None:
  """The release's corrected TAE of one frame pair, a fraction (RELEASE §10).

  `one_way(a -> b)`: every pixel of a is looked up in b (`release_lookup`), error =
  |expected - observed| / observed over the valid pixels, errors >= `tolerance` dropped if given
  (occlusions, moving objects), mean. The result is the average of `one_way(a -> b, b_T_a)` and
  `one_way(b -> a, inv(b_T_a))`. No GT, no scale/shift alignment: metric consistency counts.

  Args:
    depth_a, depth_b: `[H, W]` predicted depth (m) of the two frames.
    K: `[3, 3]` intrinsics shared by both directions (the release passes frame a's).
    b_T_a: `[4, 4]` pose of camera a in camera b (`cam_T_world_b @ world_T_cam_a`).
    tolerance: None (the release's `tae`) or e.g. 0.25 (its `tae_tol`).

  Returns:
    float (fraction, not percent), or None when either direction has no pixel left.
  """
  depth_a = np.asarray(depth_a, dtype=np.float64)
  depth_b = np.asarray(depth_b, dtype=np.float64)
  if depth_a.ndim != 2 or depth_a.shape != depth_b.shape:
    raise ValueError(f"release_tae_pair: depths must be two [H, W] maps of one size, got "
                     f"{depth_a.shape} and {depth_b.shape}")
  K = np.asarray(K, dtype=np.float64)
  b_T_a = np.asarray(b_T_a, dtype=np.float64)
  if K.shape != (3, 3) or b_T_a.shape != (4, 4):
    raise ValueError(f"release_tae_pair: K must be [3,3] and b_T_a [4,4], got {K.shape}, "
                     f"{b_T_a.shape}")
  forward = _release_one_way(depth_a, depth_b, K, b_T_a, tolerance)
  backward = _release_one_way(depth_b, depth_a, K, np.linalg.inv(b_T_a), tolerance)
  if forward is None or backward is None:
    return None
  return 0.5 * (forward + backward)


def release_tae_pairs(depths: Array, K: Array, cam_T_world: Array,
                      tolerance: float | None = None) -> list[float | None]:
  """`release_tae_pair` (fractions) of the consecutive pairs (k, k + 1) of a sequence.

  `b_T_a = cam_T_world[k+1] @ inv(cam_T_world[k])` in float64 and frame k's K, as the release's
  evaluate.py. The release averages over all pairs of a dataset: callers that want that
  weighting pool these lists instead of averaging `release_temporal_alignment_error`.

  Args:
    depths: `[T, H, W]` predicted depth (m), T >= 2.
    K: `[3, 3]` or `[T, 3, 3]` intrinsics at H x W.
    cam_T_world: `[T, 4, 4]` extrinsics.
    tolerance: None or the occlusion tolerance.

  Returns:
    `T - 1` entries, None for a pair without a comparable pixel.
  """
  depths = np.asarray(depths, dtype=np.float64)
  if depths.ndim != 3 or depths.shape[0] < 2:
    raise ValueError(
        f"release_temporal_alignment_error: depths must be [T>=2, H, W], got {depths.shape}")
  num = depths.shape[0]
  K = np.asarray(K, dtype=np.float64)
  if K.shape == (3, 3):
    K = np.broadcast_to(K, (num, 3, 3))
  if K.shape != (num, 3, 3):
    raise ValueError(
        f"release_temporal_alignment_error: K must be [3,3] or [{num},3,3], got {K.shape}")
  cam_T_world = np.asarray(cam_T_world, dtype=np.float64)
  if cam_T_world.shape != (num, 4, 4):
    raise ValueError(f"release_temporal_alignment_error: cam_T_world must be [{num},4,4], got "
                     f"{cam_T_world.shape}")
  return [release_tae_pair(depths[k], depths[k + 1], K[k],
                           cam_T_world[k + 1] @ np.linalg.inv(cam_T_world[k]), tolerance)
          for k in range(num - 1)]


def release_temporal_alignment_error(depths: Array, K: Array, cam_T_world: Array,
                                     tolerance: float | None = None) -> float | None:
  """The release's corrected TAE (%) of a depth sequence: mean of `release_tae_pairs` x 100.

  Same inputs as `temporal_alignment_error` so both can be reported side by side (`tae` there,
  `tae_release` without and `tae_release_tol` with `RELEASE_TAE_TOLERANCE` here). Pairs without
  a comparable pixel (None) are skipped, as the release skips them when averaging.

  Args:
    depths: `[T, H, W]` predicted depth (m), T >= 2.
    K: `[3, 3]` or `[T, 3, 3]` intrinsics at H x W (frame k's K serves pair (k, k + 1)).
    cam_T_world: `[T, 4, 4]` extrinsics.
    tolerance: None, or the occlusion tolerance (0.25 for `tae_release_tol`).

  Returns:
    TAE in percent, or None when no pair had a comparable pixel.
  """
  per_pair = [v for v in release_tae_pairs(depths, K, cam_T_world, tolerance) if v is not None]
  if not per_pair:
    return None
  return 100.0 * float(np.mean(per_pair))


# ------------------------------------------------------------------------------------------
# Accumulation over a dataset
# ------------------------------------------------------------------------------------------


class MetricAccumulator:
  """Collects per-image metrics (and per-sequence TAE) and reports frame averages.

  Usage:
    acc = MetricAccumulator()
    acc.add(depth_metrics(pred, gt), meta=[{"scene": "s0", "frame": 3}, ...])
    # optional: the *_np metrics of the same images, merged into one dict
    acc.add({**depth_metrics(pred, gt), **depth_metrics_np(pred, gt, prompt=prompt)})
    acc.add_tae("s0", temporal_alignment_error(...))
    acc.add_tae("s0", release_temporal_alignment_error(...), key="tae_release")
    acc.summary()       # {"mae": ..., "abs_rel": ..., "tae": ..., "num_images": ..., ...}
    acc.write_csv(path) # one row per image

  Every image with at least one valid pixel counts once (the paper's "per image, then over
  images"): this is not the pixel-weighted mean over the whole dataset.
  """

  def __init__(self):
    self._rows: list[dict[str, Any]] = []
    self._tae: dict[str, list[tuple[str, float | None]]] = {k: [] for k in TAE_NAMES}

  def add(self, metrics: Mapping[str, Array], meta: Sequence[Mapping[str, Any]] | None = None):
    """Adds a batch of per-image metrics (`depth_metrics` output; arrays of any shape `[...]`).

    Args:
      metrics: dict with METRIC_NAMES and `valid_px`, each `[...]` (flattened in C order);
        optionally also a whole region family per REGION_SUFFIXES: NP_METRIC_NAMES and
        `valid_px_np` (`depth_metrics_np`), ABOVE_METRIC_NAMES and `valid_px_above`
        (`depth_metrics_above`).
      meta: optional per-image host metadata (scene id, frame id, condition), one dict per image
        in the same flattened order; its keys become CSV columns.
    """
    missing = [k for k in METRIC_NAMES + ("valid_px",) if k not in metrics]
    if missing:
      raise KeyError(f"MetricAccumulator.add: metrics lack keys {missing}")
    keys = METRIC_NAMES + ("valid_px",)
    regions = []
    for suffix in REGION_SUFFIXES:
      region_keys = tuple(k + suffix for k in METRIC_NAMES) + ("valid_px" + suffix,)
      present = [k for k in region_keys if k in metrics]
      if present and len(present) != len(region_keys):
        raise KeyError(f"MetricAccumulator.add: metrics lack keys "
                       f"{[k for k in region_keys if k not in metrics]}")
      if present:
        keys = keys + region_keys
        regions.append(suffix)
    flat = {k: np.asarray(metrics[k], dtype=np.float64).reshape(-1) for k in keys}
    num = flat["valid_px"].shape[0]
    if any(v.shape[0] != num for v in flat.values()):
      raise ValueError("MetricAccumulator.add: metric arrays have different sizes")
    if meta is not None and len(meta) != num:
      raise ValueError(f"MetricAccumulator.add: {len(meta)} meta entries for {num} images")
    bad = [k for k, v in flat.items() if not np.all(np.isfinite(v))]
    if bad:
      raise ValueError(f"MetricAccumulator.add: non-finite values in {bad} "
                       "(a non-finite prediction?)")
    for i in range(num):
      row: dict[str, Any] = dict(meta[i]) if meta is not None else {}
      row.update({k: float(flat[k][i]) for k in flat})
      for count in ["valid_px"] + ["valid_px" + suffix for suffix in regions]:
        row[count] = int(round(flat[count][i]))
      self._rows.append(row)

  def add_tae(self, sequence_id: str, tae_percent: float | None, key: str = "tae"):
    """Records a TAE (%) of one sequence; the summary averages sequences equally.

    Args:
      sequence_id: name of the sequence.
      tae_percent: the value; None (the release TAE of a sequence without any comparable pixel)
        is counted as skipped, only for the release keys.
      key: one of TAE_NAMES: "tae" (VDA-style), "tae_release", "tae_release_tol".
    """
    if key not in TAE_NAMES:
      raise ValueError(f"MetricAccumulator.add_tae: key must be one of {TAE_NAMES}, got {key!r}")
    if tae_percent is None and key == "tae":
      raise ValueError(f"MetricAccumulator.add_tae: TAE of {sequence_id!r} is None")
    if tae_percent is not None and not math.isfinite(tae_percent):
      raise ValueError(f"MetricAccumulator.add_tae: TAE of {sequence_id!r} is {tae_percent}")
    value = None if tae_percent is None else float(tae_percent)
    self._tae[key].append((str(sequence_id), value))

  @property
  def rows(self) -> list[dict[str, Any]]:
    """Per-image rows (metadata + metrics + valid_px)."""
    return list(self._rows)

  def summary(self) -> dict[str, float | None]:
    """Frame averages over images with valid pixels, counts, and the mean TAEs over sequences.

    Keys: METRIC_NAMES, `num_images`, `num_images_skipped`; with *_np rows also NP_METRIC_NAMES
    (over the images with `valid_px_np > 0`) and `num_images_np`, likewise `*_above`; per
    recorded TAE key `k`:
    `k` and (for "tae") `num_sequences` or (release keys) `num_sequences_k` and
    `num_sequences_k_skipped`.
    """
    used = [r for r in self._rows if r["valid_px"] > 0]
    out: dict[str, float] = {}
    for k in METRIC_NAMES:
      out[k] = float(np.mean([r[k] for r in used])) if used else 0.0
    out["num_images"] = len(used)
    out["num_images_skipped"] = len(self._rows) - len(used)
    for suffix in REGION_SUFFIXES:
      if any("valid_px" + suffix in r for r in self._rows):
        used_region = [r for r in self._rows if r.get("valid_px" + suffix, 0) > 0]
        for k in METRIC_NAMES:
          out[k + suffix] = (float(np.mean([r[k + suffix] for r in used_region]))
                             if used_region else 0.0)
        out["num_images" + suffix] = len(used_region)
    for key, entries in self._tae.items():
      values = [t for _, t in entries if t is not None]
      if not entries:
        continue
      if key == "tae":
        out["tae"] = float(np.mean(values))
        out["num_sequences"] = len(values)
      else:
        # Only None entries: no value (not 0, which would read as perfect consistency).
        out[key] = float(np.mean(values)) if values else None
        out[f"num_sequences_{key}"] = len(values)
        out[f"num_sequences_{key}_skipped"] = len(entries) - len(values)
    return out

  def write_csv(self, path: str | os.PathLike):
    """Writes one row per image (`path` any epath). Columns: metadata keys (first-seen order),
    then metrics."""
    metric_cols = list(METRIC_NAMES) + ["valid_px"]
    for suffix in REGION_SUFFIXES:
      if any("valid_px" + suffix in r for r in self._rows):
        metric_cols += [k + suffix for k in METRIC_NAMES] + ["valid_px" + suffix]
    meta_cols: list[str] = []
    for r in self._rows:
      for k in r:
        if k not in metric_cols and k not in meta_cols:
          meta_cols.append(k)
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=meta_cols + metric_cols, restval="")
    writer.writeheader()
    for r in self._rows:
      writer.writerow(r)
    # Bytes: the csv module's \r\n line ends as they are, on any epath (gs://...).
    paths.as_path(path).write_bytes(text.getvalue().encode())


def average_images(rows: Iterable[Mapping[str, float]]) -> dict[str, float]:
  """Frame average of per-image metric rows (skips rows with `valid_px == 0`)."""
  acc = MetricAccumulator()
  rows = list(rows)
  if rows:
    acc.add({k: np.array([r[k] for r in rows]) for k in METRIC_NAMES + ("valid_px",)})
  return acc.summary()
