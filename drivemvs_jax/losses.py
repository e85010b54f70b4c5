"""Training losses: MVSAnywhere's spatial losses plus the temporal gradient-matching loss.

Pure jax.numpy with explicit boolean masks (DESIGN §5, REFERENCE §8, §15.3, §19).

MVSAnywhere marks invalid ground truth with NaN and lets NaN propagate through its filters:
whatever a NaN touches is dropped from the loss. Here invalid depth is 0 plus a mask, so each
filter has a mask counterpart that erodes the mask by exactly the filter's footprint with the
same border rule (a zero-padded border is valid, a replicated or reflected border copies the
validity of the pixel it copies). Invalid inputs are replaced by a harmless constant before
filtering, so no inf or NaN is formed, not even in discarded lanes (`jnp.where` gradients stay
finite). Every reduction is a masked mean over all selected pixels of the batch (as
`masked_select(...).mean()` in the reference) with a safe denominator: no valid pixel gives 0.

Differences from the reference, on purpose:
* An empty selection contributes 0 to its own term only. MVSAnywhere's `nan_to_num` over the
  summed gradient loss zeroes all four scales when one of them is empty.
* The sky loss takes raw logits (MVSAnywhere applies BCE-with-logits to sigmoid outputs).
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import ml_collections

from drivemvs_jax.geometry import cameras
from drivemvs_jax.geometry import filters
from drivemvs_jax.geometry import normals as normals_lib
from drivemvs_jax.metrics import nearest_resize

Array = Any

# Offset inside the inverse depth of the gradient loss (MVSAnywhere: 1 / (d + 1e-6)).
INV_DEPTH_EPS = 1e-6


# ------------------------------------------------------------------------------------------
# Mask counterparts of the filters (drivemvs_jax/geometry/filters.py)
# ------------------------------------------------------------------------------------------


def _all_in_window(padded: jax.Array, size: int, stride: int) -> jax.Array:
  """AND over `size x size` windows of the last two axes (VALID windows, given stride)."""
  window = (1,) * (padded.ndim - 2) + (size, size)
  strides = (1,) * (padded.ndim - 2) + (stride, stride)
  low = jax.lax.reduce_window(padded.astype(jnp.float32), jnp.inf, jax.lax.min, window,
                              strides, "VALID")
  return low > 0.5


def erode_mask(mask: Array, size: int, border: str) -> jax.Array:
  """True where every pixel of the `size x size` footprint (with `border` padding) is True.

  This is where a `size x size` filter with nonzero taps yields a finite value when the
  False pixels hold NaN (a zero-padded border never invalidates; a replicated or reflected
  border copies the validity of the pixel it copies).

  Args:
    mask: `[..., H, W]` bool.
    size: odd footprint size.
    border: "reflect", "replicate" or "zeros".
  """
  mask = jnp.asarray(mask, bool)
  return _all_in_window(filters.pad_hw(mask, size // 2, border, constant=True), size, 1)


def blur_pool_mask(mask: Array) -> jax.Array:
  """Validity after `blur_pool2d`: all 3x3 taps of an output pixel valid (zero pad is valid)."""
  mask = jnp.asarray(mask, bool)
  return _all_in_window(filters.pad_hw(mask, 1, "zeros", constant=True), 3, 2)


# ------------------------------------------------------------------------------------------
# Small helpers
# ------------------------------------------------------------------------------------------


def masked_mean(values: Array, mask: Array) -> jax.Array:
  """Mean of `values` over `mask` (broadcast), 0 when the mask is empty."""
  mask = jnp.broadcast_to(mask, jnp.broadcast_shapes(mask.shape, values.shape))
  total = jnp.sum(jnp.where(mask, values, 0.0))
  count = jnp.sum(mask.astype(jnp.float32))
  return total / jnp.maximum(count, 1.0)


def _check_same_shape(name: str, **arrays):
  shapes = {k: tuple(v.shape) for k, v in arrays.items()}
  if len(set(shapes.values())) != 1:
    raise ValueError(f"{name}: arrays must have the same shape, got {shapes}")


def _valid_depth_mask(depth: Array, mask: Array) -> jax.Array:
  """The mask, restricted to finite positive depth (log and inverse need it)."""
  return jnp.asarray(mask, bool) & jnp.isfinite(depth) & (depth > 0)


def _upsample_all(preds: Sequence[Array], out_hw: tuple[int, int]) -> list[jax.Array]:
  return [nearest_resize(jnp.asarray(p), out_hw) for p in preds]


def _scale_weights(num: int, weighting: str) -> list[float]:
  """Per-scale weights: "mvsa" 1/2^i (MVSAnywhere), "paper" 1/s^2 for s = 1..4 (paper eq.)."""
  if weighting == "mvsa":
    return [1.0 / 2 ** i for i in range(num)]
  if weighting == "paper":
    return [1.0 / (i + 1) ** 2 for i in range(num)]
  raise ValueError(f"unknown scale weighting {weighting!r} (expected 'mvsa' or 'paper')")


# ------------------------------------------------------------------------------------------
# Depth (multi-scale log-L1 with density trimming)
# ------------------------------------------------------------------------------------------


def masked_quantile(values: Array, mask: Array, q: float) -> jax.Array:
  """Per-image `torch.quantile(values[mask], q)` (linear interpolation), static shapes.

  Args:
    values: `[..., H, W]`.
    mask: `[..., H, W]` bool.
    q: quantile in [0, 1].

  Returns:
    `[...]`; +inf for images without valid pixels.
  """
  flat = values.reshape(values.shape[:-2] + (-1,))
  flat_mask = mask.reshape(flat.shape)
  # Invalid entries sort last; a finite filler keeps empty images free of inf - inf.
  filler = jnp.finfo(values.dtype).max
  ordered = jnp.sort(jnp.where(flat_mask, flat, filler), axis=-1)
  count = jnp.sum(flat_mask, axis=-1)
  rank = q * (jnp.maximum(count, 1) - 1).astype(values.dtype)
  below = jnp.floor(rank)
  above = jnp.ceil(rank)
  v_below = jnp.take_along_axis(ordered, below.astype(jnp.int32)[..., None], axis=-1)[..., 0]
  v_above = jnp.take_along_axis(ordered, above.astype(jnp.int32)[..., None], axis=-1)[..., 0]
  value = v_below + (v_above - v_below) * (rank - below)
  return jnp.where(count > 0, value, jnp.inf)


def density_masks(gt_mask: Array, log_error_s0: Array, *, sparsity_threshold: float = 0.5,
                  quantile: float = 0.8) -> tuple[jax.Array, jax.Array]:
  """MVSAnywhere's density rules per image (no gradient).

  Sparsity is the invalid fraction of an image. Images with sparsity > 0.5 keep only pixels
  whose finest-scale log error is below the 80th percentile of their valid errors ("top20"
  trimming); images with sparsity < 0.5 are "dense" (normals loss). Exactly 0.5 is neither.

  Args:
    gt_mask: `[..., H, W]` bool.
    log_error_s0: `[..., H, W]` |log gt - log pred_s0| (values off the mask are ignored).

  Returns:
    (trimmed mask `[..., H, W]`, dense `[...]` bool).
  """
  gt_mask = jnp.asarray(gt_mask, bool)
  error = jax.lax.stop_gradient(log_error_s0)
  num_px = gt_mask.shape[-2] * gt_mask.shape[-1]
  num_invalid = num_px - jnp.sum(gt_mask, axis=(-2, -1))
  sparse = num_invalid > sparsity_threshold * num_px
  dense = num_invalid < sparsity_threshold * num_px
  cut = masked_quantile(error, gt_mask, quantile)
  cut = jnp.where(sparse, cut, jnp.inf)
  trimmed = gt_mask & (error < cut[..., None, None])
  return trimmed, dense


def multiscale_log_l1(log_depth_preds: Sequence[Array], gt_depth: Array, gt_mask: Array, *,
                      trim: bool = True, weighting: str = "mvsa"
                      ) -> tuple[jax.Array, list[jax.Array]]:
  """Multi-scale log-depth L1 with MVSAnywhere's density trimming.

  Args:
    log_depth_preds: list of `[B, T, h_i, w_i]` log depth, finest first; each is
      nearest-upsampled (PyTorch floor rule) to the GT size.
    gt_depth: `[B, T, H, W]` metres, 0 = invalid.
    gt_mask: `[B, T, H, W]` bool.
    trim: apply the sparse-image trimming (decided on the finest scale).
    weighting: "mvsa" (1/2^i, default) or "paper" (1/s^2).

  Returns:
    (loss, per-scale unweighted masked means), each a scalar.
  """
  if not log_depth_preds:
    raise ValueError("multiscale_log_l1: log_depth_preds is empty")
  gt_depth = jnp.asarray(gt_depth, jnp.float32)
  _check_same_shape("multiscale_log_l1", gt_depth=gt_depth, gt_mask=gt_mask)
  valid = _valid_depth_mask(gt_depth, gt_mask)
  log_gt = jnp.log(jnp.where(valid, gt_depth, 1.0))
  preds = _upsample_all(log_depth_preds, gt_depth.shape[-2:])
  for i, p in enumerate(preds):
    if p.shape != gt_depth.shape:
      raise ValueError(f"multiscale_log_l1: scale {i} has shape {p.shape} after resize, "
                       f"expected {gt_depth.shape}")
  if trim:
    selected, _ = density_masks(valid, jnp.abs(log_gt - preds[0]))
  else:
    selected = valid
  weights = _scale_weights(len(preds), weighting)
  per_scale = [masked_mean(jnp.abs(log_gt - p), selected) for p in preds]
  loss = sum(w * l for w, l in zip(weights, per_scale))
  return loss, per_scale


# ------------------------------------------------------------------------------------------
# Inverse-depth gradient loss
# ------------------------------------------------------------------------------------------


def gradient_loss(depth_pred: Array, gt: Array, mask: Array, num_scales: int = 4) -> jax.Array:
  """MVSAnywhere's multi-scale inverse-depth gradient loss.

  Pyramid by repeated `blur_pool2d` of the depths (scale 0 = input), then at each scale the
  Sobel gradients (/8, replicate border) of `1 / (d + 1e-6)`, and the mean |g_pred - g_gt| over
  both components of the valid pixels; the scales are summed without weights. Validity follows
  the reference's NaN spread: the mask goes through `blur_pool_mask` and a 3x3 replicate
  erosion. Runs on every image (the reference's dense-only copy is unused, REFERENCE §19.5).

  Args:
    depth_pred: `[..., H, W]` metres (positive).
    gt: `[..., H, W]` metres, 0 = invalid.
    mask: `[..., H, W]` bool.

  Returns:
    scalar loss.
  """
  depth_pred = jnp.asarray(depth_pred, jnp.float32)
  gt = jnp.asarray(gt, jnp.float32)
  _check_same_shape("gradient_loss", depth_pred=depth_pred, gt=gt, mask=mask)
  valid = _valid_depth_mask(gt, mask)
  gt = jax.lax.stop_gradient(jnp.where(valid, gt, 1.0))
  loss = jnp.zeros((), jnp.float32)
  # Prediction and GT go through the same filters stacked on a new leading axis (one filter
  # graph instead of two: the compile time of this loss is dominated by the filter taps).
  both, valid_s = jnp.stack([depth_pred, gt]), valid
  for s in range(num_scales):
    if s > 0:
      both, valid_s = filters.blur_pool2d(both), blur_pool_mask(valid_s)
    gx, gy = filters.sobel(1.0 / (both + INV_DEPTH_EPS))
    grad_mask = erode_mask(valid_s, 3, "replicate")
    error = jnp.abs(gx[0] - gx[1]) + jnp.abs(gy[0] - gy[1])
    count = jnp.sum(grad_mask.astype(jnp.float32))
    loss = loss + jnp.sum(jnp.where(grad_mask, error, 0.0)) / jnp.maximum(2.0 * count, 1.0)
  return loss


# ------------------------------------------------------------------------------------------
# Normals
# ------------------------------------------------------------------------------------------


def normals_valid_mask(mask: Array) -> jax.Array:
  """Pixels whose normal is computed from valid depth only: 5x5 reflect then 3x3 replicate."""
  return erode_mask(erode_mask(mask, 5, "reflect"), 3, "replicate")


def normals_loss(pred_depth: Array, gt_depth: Array, mask: Array, invK: Array,
                 dense: Array | None = None) -> jax.Array:
  """Mean of 0.5 (1 - n_pred . n_gt) where both normals are valid (MVSAnywhere NormalsLoss).

  GT normals are invalid where their 5x5 + 3x3 footprint touches invalid GT, and everywhere in
  images that are not dense (invalid fraction >= 0.5, MVSAnywhere's `mask_b_dense`).

  Args:
    pred_depth: `[..., H, W]` metres.
    gt_depth: `[..., H, W]` metres, 0 = invalid.
    mask: `[..., H, W]` bool.
    invK: `[..., 3, 3]` at H x W.
    dense: optional `[...]` bool per image; computed from the mask if None.

  Returns:
    scalar loss.
  """
  pred_depth = jnp.asarray(pred_depth, jnp.float32)
  gt_depth = jnp.asarray(gt_depth, jnp.float32)
  _check_same_shape("normals_loss", pred_depth=pred_depth, gt_depth=gt_depth, mask=mask)
  valid = _valid_depth_mask(gt_depth, mask)
  if dense is None:
    num_px = valid.shape[-2] * valid.shape[-1]
    dense = 2 * jnp.sum(valid, axis=(-2, -1)) > num_px
  gt_filled = jax.lax.stop_gradient(jnp.where(valid, gt_depth, 1.0))
  # One normals graph for both (stacked on a new leading axis); the GT half carries no gradient.
  invK = jnp.broadcast_to(jnp.asarray(invK, jnp.float32), pred_depth.shape[:-2] + (3, 3))
  n_both = normals_lib.normals_from_depth(jnp.stack([pred_depth, gt_filled]), jnp.stack([invK, invK]))
  n_pred, n_gt = n_both[0], jax.lax.stop_gradient(n_both[1])
  both = normals_valid_mask(valid) & dense[..., None, None]
  per_px = 0.5 * (1.0 - jnp.sum(n_pred * n_gt, axis=-1))
  return masked_mean(per_px, both)


# ------------------------------------------------------------------------------------------
# Temporal gradient matching
# ------------------------------------------------------------------------------------------


def temporal_gradient_loss(pred: Array, gt: Array, mask: Array, variant: str = "default",
                           threshold: float = 0.05) -> jax.Array:
  """Temporal gradient matching between consecutive frames (VDA's TGM, or the paper's form).

  With `dp = p_{t+1} - p_t` and `dg = g_{t+1} - g_t` on pixels valid in both frames:
  * "default" (VDA's code): signed, error |dp - dg|, kept where |dg| < threshold * (max - min
    of the valid GT in frame t+1): the threshold is relative to the frame's GT range.
  * "paper" (supplement's formula): error | |dp| - |dg| |, kept where |dg| < threshold in the
    units of the inputs (metres when depth is passed, as `total_loss` does by default).
  The masked mean runs over all pairs and pixels of the batch (VDA's batch-based reduction). No
  scale-shift alignment (our model is metric) and no x10 weight (DESIGN §5 sets beta = 1).

  Args:
    pred, gt: `[B, T, H, W]` (or `[T, H, W]`) in the space to match; gt invalid where ~mask.
    mask: same shape, bool.
    variant: "default" or "paper".
    threshold: 0.05 (relative for "default", absolute for "paper").

  Returns:
    scalar loss; 0 for T = 1.
  """
  pred = jnp.asarray(pred, jnp.float32)
  gt = jnp.asarray(gt, jnp.float32)
  _check_same_shape("temporal_gradient_loss", pred=pred, gt=gt, mask=mask)
  if pred.ndim < 3:
    raise ValueError(f"temporal_gradient_loss: expected [..., T, H, W], got {pred.shape}")
  if variant not in ("default", "paper"):
    raise ValueError(f"temporal_gradient_loss: variant must be 'default' or 'paper', "
                     f"got {variant!r}")
  if pred.shape[-3] < 2:
    return jnp.zeros((), jnp.float32)
  valid = jnp.asarray(mask, bool) & jnp.isfinite(gt)
  gt = jax.lax.stop_gradient(jnp.where(valid, gt, 0.0))
  d_pred = pred[..., 1:, :, :] - pred[..., :-1, :, :]
  d_gt = gt[..., 1:, :, :] - gt[..., :-1, :, :]
  pair = valid[..., 1:, :, :] & valid[..., :-1, :, :]
  if variant == "default":
    nxt, nxt_valid = gt[..., 1:, :, :], valid[..., 1:, :, :]
    g_max = jnp.max(jnp.where(nxt_valid, nxt, -jnp.inf), axis=(-2, -1))
    g_min = jnp.min(jnp.where(nxt_valid, nxt, jnp.inf), axis=(-2, -1))
    g_range = jnp.where(jnp.any(nxt_valid, axis=(-2, -1)), g_max - g_min, 0.0)
    keep = pair & (jnp.abs(d_gt) < threshold * g_range[..., None, None])
    error = jnp.abs(d_pred - d_gt)
  else:
    keep = pair & (jnp.abs(d_gt) < threshold)
    error = jnp.abs(jnp.abs(d_pred) - jnp.abs(d_gt))
  return masked_mean(error, keep)


# ------------------------------------------------------------------------------------------
# Sky
# ------------------------------------------------------------------------------------------


def _bce_with_logits(logits: jax.Array, target: jax.Array) -> jax.Array:
  """Stable elementwise BCE-with-logits (same formula as PyTorch)."""
  return jnp.maximum(logits, 0.0) - logits * target + jnp.log1p(jnp.exp(-jnp.abs(logits)))


def sky_loss(sky_logits: Sequence[Array], sky_gt: Array, sky_valid: Array | None = None, *,
             weighting: str = "mvsa") -> tuple[jax.Array, list[jax.Array]]:
  """Multi-scale sky BCE: nearest-upsampled logits, masked mean per scale, weights 1/2^i.

  Args:
    sky_logits: list of `[B, T, h_i, w_i]` raw logits, finest first.
    sky_gt: `[B, T, H, W]` bool (True = sky).
    sky_valid: optional `[B, T, H, W]` bool where the sky label is known (all if None).

  Returns:
    (loss, per-scale unweighted means).
  """
  if not sky_logits:
    raise ValueError("sky_loss: sky_logits is empty")
  target = jnp.asarray(sky_gt).astype(jnp.float32)
  valid = jnp.ones(target.shape, bool) if sky_valid is None else jnp.asarray(sky_valid, bool)
  _check_same_shape("sky_loss", sky_gt=target, sky_valid=valid)
  logits = _upsample_all(sky_logits, target.shape[-2:])
  per_scale = [masked_mean(_bce_with_logits(l.astype(jnp.float32), target), valid)
               for l in logits]
  weights = _scale_weights(len(logits), weighting)
  return sum(w * l for w, l in zip(weights, per_scale)), per_scale


# ------------------------------------------------------------------------------------------
# Total
# ------------------------------------------------------------------------------------------


def default_loss_config() -> ml_collections.ConfigDict:
  """Loss weights and variants (DESIGN §5). All fields are static Python values."""
  cfg = ml_collections.ConfigDict()
  cfg.alpha = 1.0  # weight of depth + grad + normals
  cfg.beta = 1.0  # weight of the temporal term
  cfg.sky_weight = 0.0  # MVSAnywhere uses 0.1; the paper has no sky term
  cfg.depth_weight = 1.0  # inside alpha(...): relative weights of the three spatial terms
  cfg.grad_weight = 1.0
  cfg.normals_weight = 1.0
  cfg.depth_scale_weighting = "mvsa"  # "mvsa": 1/2^i; "paper": 1/s^2
  # With a prompt refiner: log-L1 (scale-0 rule, same trimmed mask) on the pre-refiner s0
  # `prelim_log_depth`, relative to the depth term (the release supervises it with weight 1).
  cfg.prelim_weight = 1.0
  cfg.density_trim = True  # MVSAnywhere's sparse-GT trimming
  cfg.grad_num_scales = 4
  cfg.temporal_variant = "default"  # "default" (VDA code) or "paper"
  cfg.temporal_threshold = 0.05  # relative (default) or absolute in temporal_space units (paper)
  # Log depth by default: the same space as the depth loss, so near and far frame-to-frame
  # changes weigh alike (in metres the far field would dominate); the paper does not say.
  cfg.temporal_space = "log_depth"  # "log_depth", "depth" (metres) or "inverse_depth"
  return cfg


def _to_temporal_space(depth: jax.Array, valid: jax.Array, space: str) -> jax.Array:
  safe = jnp.where(valid, depth, 1.0)
  if space == "depth":
    return jnp.where(valid, depth, 0.0)
  if space == "log_depth":
    return jnp.log(safe)
  if space == "inverse_depth":
    return 1.0 / safe
  raise ValueError(f"temporal_space must be 'depth', 'log_depth' or 'inverse_depth', "
                   f"got {space!r}")


def total_loss(outputs: Mapping[str, Any], batch: Mapping[str, Any],
               cfg: ml_collections.ConfigDict | None = None
               ) -> tuple[jax.Array, dict[str, jax.Array]]:
  """`alpha (depth + grad + normals) + beta temporal + sky_weight sky` (+ `alpha depth_weight
  prelim_weight prelim` with a prompt refiner), with every term logged.

  Args:
    outputs: model outputs: `depth` `[B, T, H', W']` metres (finest), `log_depth_scales` (list
      finest first of `[B, T, h, w]`; if absent, `depth_scales` in metres is used through its
      log), optional `sky_logits` (list finest first), optional `prelim_log_depth`
      `[B, T, h, w]` (the pre-refiner s0 of a model with a prompt refiner).
    batch: `depth` `[B, T, H, W]` GT metres (0 = invalid), `K` `[B, T, V, 3, 3]` (view 0 is used;
      if `images` `[B, T, V, H_i, W_i, 3]` is present and H_i x W_i differs from the GT size, K is
      rescaled to the GT size), optional `depth_mask` `[B, T, H, W]` bool (default: depth > 0),
      optional `sky` `[B, T, H, W]` bool and `sky_valid`.
    cfg: `default_loss_config()` if None.

  Returns:
    (loss, terms) with terms `loss`, `depth`, `depth_s{i}`, `grad`, `normals`, `temporal`, `sky`,
    `prelim` (0 without `prelim_log_depth`), `valid_px` (number of valid GT pixels), all
    float32 scalars.
  """
  cfg = default_loss_config() if cfg is None else cfg
  for key in ("depth", "K"):
    if key not in batch:
      raise KeyError(f"total_loss: batch lacks {key!r}")
  if "depth" not in outputs:
    raise KeyError("total_loss: outputs lack 'depth'")
  gt = jnp.asarray(batch["depth"], jnp.float32)
  if gt.ndim != 4:
    raise ValueError(f"total_loss: batch['depth'] must be [B,T,H,W], got {gt.shape}")
  out_hw = gt.shape[-2:]
  mask = batch.get("depth_mask")
  mask = (gt > 0) if mask is None else jnp.asarray(mask, bool)
  valid = _valid_depth_mask(gt, mask)

  if "log_depth_scales" in outputs:
    log_scales = list(outputs["log_depth_scales"])
  elif "depth_scales" in outputs:
    log_scales = [jnp.log(d) for d in outputs["depth_scales"]]
  else:
    raise KeyError("total_loss: outputs need 'log_depth_scales' (or 'depth_scales')")
  pred = nearest_resize(jnp.asarray(outputs["depth"], jnp.float32), out_hw)
  if pred.shape != gt.shape:
    raise ValueError(f"total_loss: outputs['depth'] {outputs['depth'].shape} does not match "
                     f"batch['depth'] {gt.shape} in B, T")

  K = jnp.asarray(batch["K"], jnp.float32)
  if K.ndim != 5 or K.shape[-2:] != (3, 3):
    raise ValueError(f"total_loss: batch['K'] must be [B,T,V,3,3], got {K.shape}")
  K_ref = K[:, :, 0]
  if "images" in batch:
    image_hw = tuple(batch["images"].shape[-3:-1])
    if image_hw != tuple(out_hw):
      K_ref = cameras.resize_intrinsics(K_ref, image_hw, tuple(out_hw))
  invK = jnp.linalg.inv(K_ref)

  depth_term, per_scale = multiscale_log_l1(log_scales, gt, valid, trim=cfg.density_trim,
                                            weighting=cfg.depth_scale_weighting)
  grad_term = gradient_loss(pred, gt, valid, num_scales=cfg.grad_num_scales)
  normals_term = normals_loss(pred, gt, valid, invK)
  temporal_term = temporal_gradient_loss(
      _to_temporal_space(pred, jnp.ones_like(valid), cfg.temporal_space),
      _to_temporal_space(gt, valid, cfg.temporal_space), valid,
      variant=cfg.temporal_variant, threshold=cfg.temporal_threshold)
  prelim_term = jnp.zeros((), jnp.float32)
  prelim_weight = cfg.get("prelim_weight", 1.0) if "prelim_log_depth" in outputs else 0.0
  if "prelim_log_depth" in outputs:
    # As the release: the s0 rule on the pre-refiner prediction, with the trimmed mask decided
    # on the refined s0 (the first entry; XLA shares that work with `depth_term`).
    _, (_, prelim_term) = multiscale_log_l1(
        [log_scales[0], outputs["prelim_log_depth"]], gt, valid, trim=cfg.density_trim)
  sky_term = jnp.zeros((), jnp.float32)
  if "sky_logits" in outputs and outputs["sky_logits"] and "sky" in batch:
    sky_term, _ = sky_loss(outputs["sky_logits"], batch["sky"], batch.get("sky_valid"))

  # A term whose weight is zero is logged but left out of the loss: `0 * term` would still
  # run its whole backward pass (with the default sky_weight 0: the sky heads' and their
  # full-resolution logits'), and a NaN inside it would still reach the gradients.
  weighted = [(cfg.alpha * cfg.depth_weight, depth_term),
              (cfg.alpha * cfg.grad_weight, grad_term),
              (cfg.alpha * cfg.normals_weight, normals_term),
              (cfg.beta, temporal_term), (cfg.sky_weight, sky_term),
              (cfg.alpha * cfg.depth_weight * prelim_weight, prelim_term)]
  loss = jnp.asarray(sum(weight * term for weight, term in weighted if weight != 0),
                     jnp.float32)
  terms = {
      "loss": loss,
      "depth": depth_term,
      "grad": grad_term,
      "normals": normals_term,
      "temporal": temporal_term,
      "sky": sky_term,
      "prelim": prelim_term,
      "valid_px": jnp.sum(valid.astype(jnp.float32)),
  }
  for i, value in enumerate(per_scale):
    terms[f"depth_s{i}"] = value
  return loss, terms
