"""View-agnostic cost volume (MVSAnywhere) and the Prompt-Anchored Cost Volume (PACV).

Relative cost (REFERENCE §4, DESIGN §4.2). For every source view j, plane d_k and reference
pixel p, the plane point X = d_k K_r^-1 p~ (reference frame) is projected into source j and a
46-channel metadata vector is built, in MVSAnywhere's order:

| channels | content                                                                     |
|----------|-----------------------------------------------------------------------------|
| 0-15     | source feature bilinearly sampled at the projection (zeros outside)         |
| 16-31    | reference feature                                                           |
| 32       | m = 1 if the projected depth z > 0                                          |
| 33       | (z - d_min) / d_max      (divided by d_max, not by d_max - d_min)           |
| 34       | (d_k - d_min) / d_max                                                       |
| 35       | <F_src, F_ref> * m                                                          |
| 36       | cosine(reference ray, source ray), eps 1e-5                                 |
| 37-39    | reference ray normalize(X)                                                  |
| 40-42    | source ray normalize(X - C_j), C_j the source centre in the reference frame |
| 43       | pose distance sqrt(t^2 + r^2) / max over valid views (divisor 1 if all 0)   |
| 44       | rotation measure r = sqrt(2 (1 - min(3, tr R) / 3)), not normalised         |
| 45       | translation t = ||t_j|| / max over valid views (divisor 1 if all 0)         |

`h_rel = LReLU(W1 LReLU(W0 meta))` (46 -> 32 -> 32, slope 0.01), then `[s, w] = W2 h_rel`
(32 -> 2): MVSAnywhere's MLP [46, 32, 32, 2] exactly (`mlp.net.{0,2,4}`). The cost of plane k
is `sum_j softmax_j(w) s_j` over the source-view axis.

PACV (DESIGN §4.3). With `pacv=True` the prompts (LiDAR depth of every view, min-pooled to the
matching resolution by `min_pool_prompts`) add an absolute branch:
* reference cost a_r = |log d_k - log P_r(p)|;
* source cost a_j = |log z_j - log P_j(pi_j(X))|, P_j read at the nearest pixel;
* each is -1 where the prompt is invalid, the projection falls outside the image or behind
  the camera (`absolute_log_cost`, the only place the sentinel is made);
* `h_abs = LReLU(A1 LReLU(A0 [a_r, a_j, valid_r, valid_j]))` (4 -> 16 -> 16);
* with `transfer=True` two more inputs per source j: a_t = |log d_k - log T_j(p)|, T_j the
  prompt transferred from source j into the reference view (`geometry.prompt_transfer`,
  min-pooled like the prompts), -1 where T_j(p) is invalid, and its validity:
  `A0 [a_r, a_j, valid_r, valid_j, a_t, valid_t]` (6 -> 16). This gives the reference frame
  metric cues without a reference prompt (`src_only`);
* `[s, w] = W2 h_rel + A2 h_abs`, i.e. the 48 -> 2 Linear on [h_rel; h_abs] stored as two
  blocks: `fusion_rel` (32 -> 2, with the bias; loads MVSAnywhere's `mlp.net.4`) and
  `fusion_abs` (16 -> 2, no bias, zero-initialised). At initialisation the PACV therefore
  computes MVSAnywhere's volume exactly.
Prompt hints (RELEASE §5.3, the release's `hint_mlp`). With `hints=True` a second small MLP
corrects the (s, w) of every source j, plane d_k and pixel p before the softmax:
* input h_j = [s, w, c_r, valid_r, c_t, valid_t], with c_r = |log max(P_r(p), 1e-6) -
  log max(d_k, 1e-6)| for the min-pooled reference prompt P_r and c_t the same for T_j, the
  prompt transferred from source j (min-pooled), each -1 where invalid (`absolute_log_cost`);
* `[s, w] += H2 LReLU(H1 LReLU(H0 h_j))` (6 -> 16 -> 16 -> 2, slope 0.01), H2 zero-initialised
  (`hint_fc0`, `hint_fc1`, `hint_out`; the release's `hint_mlp.net.{0,2,4}`).
It runs also when every prompt is invalid (inputs -1 and 0), as the release. With `pacv` too,
(s, w) already holds the absolute branch. The release form is pacv=False, hints=True.
Softmax over valid source views only (`view_valid`; padded views get -inf, and a sample with no
valid view gets cost 0). With every view valid this is MVSAnywhere's unmasked softmax.

Memory: planes are processed in chunks with `jax.lax.map(..., batch_size=plane_chunk)` so the
[N, D, h, w, 46] metadata tensor is never materialised (only [chunk, N, h, w, 46]); in training
the per-plane function is rematerialised (`jax.checkpoint`).

Output layout: the cost volume is channels-last `[B, h, w, D]` (plane 0 nearest), ready for the
patchifier's convolutions; MVSAnywhere's (B, D, h, w) is its transpose.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from drivemvs_jax.geometry import depth_bins
from drivemvs_jax.geometry import warp
from drivemvs_jax.models import layers

Array = jax.Array

MLP_SLOPE = 0.01  # PyTorch's default LeakyReLU slope, used by MVSAnywhere's MLP.
COSINE_EPS = 1e-5
NORMALIZE_EPS = 1e-12
ABSENT_COST = -1.0  # The PACV sentinel (DESIGN §2: the only sentinel in the project).
OVERALL_MASK_BORDER = 2.0
NUM_META_CHANNELS_EXTRA = 14  # 46 = 2 * C + 14 for C = 16.
HINT_INPUTS = 6  # (s, w, c_r, valid_r, c_t, valid_t)
HINT_LOG_FLOOR = 1e-6  # the release's clamp_min before the hint distances' log


# ------------------------------------------------------------------------------------------
# Prompts.
# ------------------------------------------------------------------------------------------


def min_pool_prompts(prompt: Array, factor: int = 4, valid: Array | None = None,
                     out_hw: tuple[int, int] | None = None) -> Array:
  """Downsamples sparse depth by a masked minimum per cell (nearest return wins).

  Output cell (i, j) covers input rows [i f, (i + 1) f) and columns [j f, (j + 1) f), clipped
  to the image; this is the footprint of matching pixel (i, j) when K is scaled by 1/f (its
  centre (i + 0.5) f sits in the middle of the cell). The default output size is
  ((H + 1) // f, (W + 1) // f): for f = 4 exactly the matching encoder's output size for any
  H, W (`matching_encoder.output_hw`). So for H mod 4 = 3 the last cell has 3 rows, and for
  H mod 4 in {1, 2} the last 1-2 rows belong to no cell and are dropped.

  Args:
    prompt: [..., H, W] float32 metres, 0 = invalid.
    factor: f.
    valid: optional [..., H, W] bool; pixels where it is False are ignored whatever their
      value (also NaN). Default: prompt > 0. Pixels with prompt <= 0 are always ignored.
    out_hw: optional explicit output size; cells beyond the image are invalid.

  Returns:
    [..., h, w] float32: the minimum valid depth of each cell, 0 where the cell has none.
  """
  if prompt.ndim < 2:
    raise ValueError(f"min_pool_prompts expects [..., H, W], found shape {prompt.shape}.")
  h_in, w_in = prompt.shape[-2:]
  if out_hw is None:
    out_hw = ((h_in + 1) // factor, (w_in + 1) // factor)
  h_out, w_out = out_hw
  ok = jnp.isfinite(prompt) & (prompt > 0)
  if valid is not None:
    if valid.shape != prompt.shape:
      raise ValueError(f"min_pool_prompts: valid has shape {valid.shape}, prompt has "
                       f"{prompt.shape}.")
    ok = ok & valid
  vals = jnp.where(ok, prompt, jnp.inf)
  lead = prompt.shape[:-2]
  # Crop or pad (with +inf = no return) to exactly out_hw * factor.
  hh, ww = h_out * factor, w_out * factor
  vals = vals[..., :min(hh, h_in), :min(ww, w_in)]
  pad = [(0, 0)] * len(lead) + [(0, hh - vals.shape[-2]), (0, ww - vals.shape[-1])]
  vals = jnp.pad(vals, pad, constant_values=jnp.inf)
  vals = vals.reshape(lead + (h_out, factor, w_out, factor))
  cell_min = jnp.min(vals, axis=(-3, -1))
  return jnp.where(jnp.isfinite(cell_min), cell_min, 0.0).astype(jnp.float32)


def absolute_log_cost(depth: Array, prompt: Array, valid: Array) -> Array:
  """|log depth - log prompt| where `valid`, else the sentinel -1 (made only here).

  Args:
    depth, prompt: broadcastable float arrays (metres); values where `valid` is False are
      never used (also not in gradients).
    valid: bool, broadcastable.
  """
  return log_cost_from_logs(safe_log(depth, valid), safe_log(prompt, valid), valid)


def safe_log(x: Array, valid: Array) -> Array:
  """log x where `valid`, else 0 (= log 1: no log of an invalid value, nor in gradients)."""
  return jnp.log(jnp.where(valid, x, 1.0))


def log_cost_from_logs(log_depth: Array, log_prompt: Array, valid: Array) -> Array:
  """`absolute_log_cost` from `safe_log`s, bit for bit: the planes' loop takes the prompts'
  logs, which do not change with the plane, from outside it (XLA:CPU recomputed them in every
  iteration of the plane loop)."""
  return jnp.where(valid, jnp.abs(log_depth - log_prompt), ABSENT_COST)


def _plane_log(depth: Array, valid: Array) -> Array:
  """`safe_log` of a plane depth [B] broadcast against `valid` [B, ...]: one log per plane,
  not per pixel (log 1 = 0 exactly, so equal to `safe_log` of the broadcast depth)."""
  log_d = jnp.log(depth).reshape(depth.shape + (1,) * (valid.ndim - depth.ndim))
  return jnp.where(valid, log_d, 0.0)


# ------------------------------------------------------------------------------------------
# Geometry helpers.
# ------------------------------------------------------------------------------------------


def pose_distance(ref_T_src: Array) -> tuple[Array, Array, Array]:
  """MVSAnywhere/DeepVideoMVS pose distance of [..., 4, 4] relative poses.

  Returns:
    (combined sqrt(t^2 + r^2), r = sqrt(2 (1 - min(3, tr R) / 3)), t = ||translation||),
    each [...].
  """
  trace = jnp.trace(ref_T_src[..., :3, :3], axis1=-2, axis2=-1)
  # Clamped at 0: XLA may turn "/ 3" into "* (1/3)", and for tr R = 3 exactly (static
  # poses) 1 - 3 * (1/3) is slightly negative in float32, whose sqrt would be NaN.
  r_measure = jnp.sqrt(jnp.maximum(2.0 * (1.0 - jnp.minimum(trace, 3.0) / 3.0), 0.0))
  t_measure = jnp.linalg.norm(ref_T_src[..., :3, 3], axis=-1)
  combined = jnp.sqrt(jnp.square(t_measure) + jnp.square(r_measure))
  return combined, r_measure, t_measure


def _normalize_over_views(x: Array, view_valid: Array) -> Array:
  """x [B, N] / max over valid views, divisor 1 when that max is exactly 0."""
  m = jnp.max(jnp.where(view_valid, x, 0.0), axis=-1, keepdims=True)
  return x / jnp.where(m == 0.0, 1.0, m)


def _clamped_norm(x: Array, eps: float) -> Array:
  """max(||x||, eps) over the short last axis, keepdims (sums as adds: layers.sum_short_axis)."""
  return jnp.maximum(jnp.sqrt(layers.sum_short_axis(x * x)), eps)[..., None]


def _l2_normalize(x: Array, eps: float = NORMALIZE_EPS) -> Array:
  """torch.nn.functional.normalize: x / max(||x||, eps) over the last axis."""
  return x / _clamped_norm(x, eps)


def _cosine_similarity(a: Array, b: Array, eps: float = COSINE_EPS) -> Array:
  """torch.nn.functional.cosine_similarity over the last axis (norms clamped to eps)."""
  return layers.sum_short_axis((a / _clamped_norm(a, eps)) * (b / _clamped_norm(b, eps)))


_sample_bilinear_bn = jax.vmap(jax.vmap(warp.bilinear_sample))  # [B,N,h,w,C], [B,N,h,w,2]
_sample_nearest_bn = jax.vmap(jax.vmap(warp.nearest_sample))


def _lrelu(x: Array) -> Array:
  return nn.leaky_relu(x, MLP_SLOPE)


class _DenseParams(nn.Module):
  """Declares a Dense layer's params (kernel [in, out], bias [out]) and returns them.

  The cost volume applies its MLPs inside `jax.lax.map`, where Flax submodules cannot be
  called, so it takes the arrays out once and applies them functionally.
  """
  in_features: int
  features: int
  use_bias: bool = True
  kernel_init: Any = nn.initializers.lecun_normal()

  @nn.compact
  def __call__(self) -> tuple[Array, Array | None]:
    kernel = layers.declare_param(self, "kernel", layers.partitioned(self.kernel_init, None),
                                  (self.in_features, self.features), jnp.float32)
    bias = (layers.declare_param(self, "bias", nn.initializers.zeros_init(), (self.features,),
                                 jnp.float32) if self.use_bias else None)
    return kernel, bias


def _dense(x: Array, params: tuple[Array, Array | None]) -> Array:
  kernel, bias = params
  y = layers.matmul_last_axis(x, kernel)
  return y if bias is None else y + bias


# ------------------------------------------------------------------------------------------
# The module.
# ------------------------------------------------------------------------------------------


class CostVolume(nn.Module):
  """MVSAnywhere's view-agnostic MLP cost volume, optionally with the PACV absolute branch.

  Attributes:
    num_planes: D, log-spaced planes between d_min and d_max.
    pacv: add the prompt-anchored absolute branch (needs `prompts`).
    plane_chunk: planes processed together (memory ~ chunk * B * N * h * w * 46 floats).
    rel_hidden: widths of h_rel's layers (MVSAnywhere: 32, 32).
    abs_hidden: widths of h_abs's layers (4 -> 16 -> 16).
    remat: rematerialise each plane's computation in training.
    transfer: with pacv, the absolute branch also takes the transferred source prompts
      (`transferred_prompts`); abs_fc0 then has 6 inputs instead of 4.
    hints: the release's prompt hint MLP on (s, w) (needs `prompts`; `transferred_prompts`
      optional, absent = none transferred, the release's `disable_prompt_transfer`).
    hint_hidden: widths of the hint MLP's hidden layers (release: 16, 16).

  Params: `rel_fc0` (46 -> 32), `rel_fc1` (32 -> 32), `fusion_rel` (32 -> 2, bias) and, with
  pacv, `abs_fc0` (4 -> 16), `abs_fc1` (16 -> 16), `fusion_abs` (16 -> 2, no bias, zeros);
  with hints, `hint_fc0` (6 -> 16), `hint_fc1` (16 -> 16), `hint_out` (16 -> 2, bias, zeros).
  """
  num_planes: int = 64
  pacv: bool = False
  plane_chunk: int = 4
  rel_hidden: Sequence[int] = (32, 32)
  abs_hidden: Sequence[int] = (16, 16)
  remat: bool = True
  transfer: bool = False
  hints: bool = False
  hint_hidden: Sequence[int] = (16, 16)

  @nn.compact
  def __call__(self, ref_feat: Array, src_feats: Array, ref_invK: Array, src_K: Array,
               src_T_ref: Array, ref_T_src: Array, view_valid: Array, min_depth: Array,
               max_depth: Array, prompts: Array | None = None, train: bool = False,
               return_metadata: bool = False, transferred_prompts: Array | None = None
               ) -> tuple[Array, dict[str, Any]]:
    """Cost volume.

    Args:
      ref_feat: [B, h, w, C] reference matching features.
      src_feats: [B, N, h, w, C] source matching features.
      ref_invK: [B, 3, 3] inverse reference intrinsics at the matching resolution.
      src_K: [B, N, 3, 3] source intrinsics at the matching resolution.
      src_T_ref: [B, N, 4, 4] reference camera -> source camera.
      ref_T_src: [B, N, 4, 4] source camera -> reference camera (pose of source j in the
        reference frame; MVSAnywhere computes it separately, not as the inverse).
      view_valid: [B, N] bool; False marks padded source views.
      min_depth, max_depth: [B] depth range (metres).
      prompts: [B, 1 + N, h, w] float32 min-pooled prompts (view 0 reference), 0 = invalid.
        Required when `pacv` or `hints` (the hints read view 0 only), ignored otherwise.
      transferred_prompts: [B, N, h, w] float32 reference-view depth transferred from each
        source view, min-pooled to the matching resolution, 0 = invalid. Required when
        `pacv` and `transfer`; optional with `hints` (None: nothing transferred); ignored
        otherwise.
      train: rematerialise per plane (if `remat`).
      return_metadata: also return the full per-plane MLP inputs/outputs (parity and
        debugging only: this materialises [B, N, D, h, w, 46]).

    Returns:
      (cost [B, h, w, D] float32, aux) with aux:
        `depth_planes` [B, D]; `lowest_cost` [B, h, w] depth of the argmax plane (first on
        ties); `overall_mask` [B, h, w] bool (farthest plane: some valid view has z > 0, and
        some valid view projects strictly inside (2, w-2) x (2, h-2));
        `pose_distance_raw` {combined, r_measure, t_measure} [B, N]; and with
        `return_metadata`: `mlp_input` [B, N, D, h, w, 46], `mlp_output` [B, N, D, h, w, 2]
        and, with pacv, `abs_input` [B, N, D, h, w, 4] = (a_r, a_j, valid_r, valid_j)
        ([..., 6] with `transfer`: + (a_t, valid_t)); with hints, `hint_input`
        [B, N, D, h, w, 6] = (s, w, c_r, valid_r, c_t, valid_t) and `hint_output`
        [B, N, D, h, w, 2] (added to (s, w); `mlp_output` is (s, w) before it).
    """
    b, h, w, c = ref_feat.shape
    self._check_inputs(ref_feat, src_feats, ref_invK, src_K, src_T_ref, ref_T_src, view_valid,
                       min_depth, max_depth, prompts, transferred_prompts)
    n = src_feats.shape[1]
    f32 = jnp.float32
    ref_feat = ref_feat.astype(f32)
    src_feats = src_feats.astype(f32)
    view_valid = view_valid.astype(bool)
    min_depth = jnp.asarray(min_depth, f32).reshape(b)
    max_depth = jnp.asarray(max_depth, f32).reshape(b)

    # Parameters (taken out once; applied functionally inside lax.map).
    meta_dim = 2 * c + NUM_META_CHANNELS_EXTRA
    rel = []
    in_dim = meta_dim
    for i, width in enumerate(self.rel_hidden):
      rel.append(_DenseParams(in_dim, width, name=f"rel_fc{i}")())
      in_dim = width
    fusion_rel = _DenseParams(in_dim, 2, name="fusion_rel")()
    if self.pacv:
      absp = []
      in_abs = 6 if self.transfer else 4
      for i, width in enumerate(self.abs_hidden):
        absp.append(_DenseParams(in_abs, width, name=f"abs_fc{i}")())
        in_abs = width
      fusion_abs = _DenseParams(in_abs, 2, use_bias=False,
                                kernel_init=nn.initializers.zeros_init(), name="fusion_abs")()
    if self.hints:
      hintp = []
      in_hint = HINT_INPUTS
      for i, width in enumerate(self.hint_hidden):
        hintp.append(_DenseParams(in_hint, width, name=f"hint_fc{i}")())
        in_hint = width
      # Zero-initialised as the release, so the hints start as the identity.
      hint_out = _DenseParams(in_hint, 2, kernel_init=nn.initializers.zeros_init(),
                              name="hint_out")()

    # Per-call constants.
    planes = depth_bins.log_depth_planes(min_depth, max_depth, self.num_planes)  # [B, D]
    combined, r_measure, t_measure = pose_distance(ref_T_src)  # [B, N]
    pose_feats = jnp.stack([_normalize_over_views(combined, view_valid), r_measure,
                            _normalize_over_views(t_measure, view_valid)], axis=-1)  # [B,N,3]
    src_centres = ref_T_src[..., :3, 3]  # [B, N, 3]
    dmin_b = min_depth[:, None, None, None]  # broadcast against [B, N, h, w]
    dmax_b = max_depth[:, None, None, None]
    valid_b = view_valid[:, :, None, None]
    K_b = src_K[:, :, None, None]  # [B, N, 1, 1, 3, 3]
    T_b = src_T_ref[:, :, None, None]  # [B, N, 1, 1, 4, 4]
    # The prompts' logs do not depend on the plane: taken once, outside the planes' loop.
    if self.pacv:
      prompts = prompts.astype(f32)
      ref_prompt = prompts[:, 0]  # [B, h, w]
      ref_prompt_valid = ref_prompt > 0
      log_ref_prompt = safe_log(ref_prompt, ref_prompt_valid)
      src_prompts = prompts[:, 1:, ..., None]  # [B, N, h, w, 1]
      if self.transfer:
        transferred_prompts = transferred_prompts.astype(f32)  # [B, N, h, w]
        transferred_valid = transferred_prompts > 0
        log_transferred = safe_log(transferred_prompts, transferred_valid)
    if self.hints:
      hint_ref = prompts[:, 0].astype(f32)  # [B, h, w]
      hint_ref_valid = hint_ref > 0
      hint_src = (jnp.zeros((b, n, h, w), f32) if transferred_prompts is None
                  else transferred_prompts.astype(f32))  # [B, N, h, w]
      hint_src_valid = hint_src > 0
      # The release clamps both depths at 1e-6 before the log.
      log_hint_ref = safe_log(jnp.maximum(hint_ref, HINT_LOG_FLOOR), hint_ref_valid)
      log_hint_src = safe_log(jnp.maximum(hint_src, HINT_LOG_FLOOR), hint_src_valid)

    def project_plane(depth: Array) -> tuple[Array, Array, Array]:
      """depth [B] -> points [B, 1, h, w, 3], uv [B, N, h, w, 2], z [B, N, h, w]."""
      points = warp.backproject(jnp.broadcast_to(depth[:, None, None], (b, h, w)), ref_invK)
      points = points[:, None]
      uv, z = warp.project(points, K_b, cam_T_points=T_b)
      return points, uv, z

    cur_ray = _l2_normalize(warp.backproject(jnp.ones((b, h, w), f32), ref_invK))  # [B,h,w,3]
    ref_b = jnp.broadcast_to(ref_feat[:, None], (b, n, h, w, c))
    cur_ray_b = jnp.broadcast_to(cur_ray[:, None], (b, n, h, w, 3))
    pose_b = jnp.broadcast_to(pose_feats[:, :, None, None], (b, n, h, w, 3))

    def per_plane(depth: Array):
      """depth [B] -> cost [B, h, w] (and the metadata when asked)."""
      points, uv, z = project_plane(depth)
      warped = _sample_bilinear_bn(src_feats, uv)  # [B, N, h, w, C]
      mask = (z > 0).astype(f32)
      # Short-axis sums as adds (layers.sum_short_axis): the per-plane work's hot spot.
      dot = layers.sum_short_axis(warped * ref_b) * mask
      src_ray = _l2_normalize(points - src_centres[:, :, None, None])
      cosine = _cosine_similarity(cur_ray_b, src_ray)
      z_norm = (z - dmin_b) / dmax_b
      plane_norm = jnp.broadcast_to(
          ((depth - min_depth) / max_depth)[:, None, None, None], (b, n, h, w))
      # One concatenation feeding one matmul: on XLA:CPU this needs less temporary memory
      # than applying the first layer block-wise (measured).
      meta = jnp.concatenate([
          warped, ref_b, mask[..., None], z_norm[..., None], plane_norm[..., None],
          dot[..., None], cosine[..., None], cur_ray_b, src_ray, pose_b], axis=-1)
      hidden = meta
      for p in rel:
        hidden = _lrelu(_dense(hidden, p))
      out = _dense(hidden, fusion_rel)  # [B, N, h, w, 2]
      abs_in = None
      if self.pacv:
        a_r = log_cost_from_logs(_plane_log(depth, ref_prompt_valid), log_ref_prompt,
                                 ref_prompt_valid)
        sampled, inside = _sample_nearest_bn(src_prompts, uv)
        sampled = sampled[..., 0]
        src_valid = inside & (z > 0) & (sampled > 0)
        a_j = absolute_log_cost(z, sampled, src_valid)
        abs_in = jnp.stack([
            jnp.broadcast_to(a_r[:, None], (b, n, h, w)), a_j,
            jnp.broadcast_to(ref_prompt_valid[:, None], (b, n, h, w)).astype(f32),
            src_valid.astype(f32)], axis=-1)
        if self.transfer:
          # The transferred prompt is a depth in the reference camera, like the plane's.
          a_t = log_cost_from_logs(_plane_log(depth, transferred_valid), log_transferred,
                                   transferred_valid)
          abs_in = jnp.concatenate(
              [abs_in, a_t[..., None], transferred_valid[..., None].astype(f32)], axis=-1)
        h_abs = abs_in
        for p in absp:
          h_abs = _lrelu(_dense(h_abs, p))
        out = out + _dense(h_abs, fusion_abs)
      mlp_out = out
      hint_in = hint_delta = None
      if self.hints:
        plane = jnp.maximum(depth, HINT_LOG_FLOOR)  # [B]
        c_r = log_cost_from_logs(_plane_log(plane, hint_ref_valid), log_hint_ref,
                                 hint_ref_valid)
        c_t = log_cost_from_logs(_plane_log(plane, hint_src_valid), log_hint_src,
                                 hint_src_valid)
        bn = lambda x: jnp.broadcast_to(x[:, None], (b, n, h, w))
        hint_in = jnp.concatenate([
            out, jnp.stack([bn(c_r), bn(hint_ref_valid).astype(f32), c_t,
                            hint_src_valid.astype(f32)], axis=-1)], axis=-1)
        h_hint = hint_in
        for p in hintp:
          h_hint = _lrelu(_dense(h_hint, p))
        hint_delta = _dense(h_hint, hint_out)
        out = out + hint_delta
      score, logit = out[..., 0], out[..., 1]
      cost = _masked_softmax_sum(score, logit, valid_b)
      if return_metadata:
        return cost, dict(mlp_input=meta, mlp_output=mlp_out, abs_input=abs_in,
                          hint_input=hint_in, hint_output=hint_delta)
      return cost

    fn = jax.checkpoint(per_plane) if (train and self.remat) else per_plane
    chunk = max(1, min(self.plane_chunk, self.num_planes))
    result = jax.lax.map(fn, planes.T, batch_size=chunk)  # leading axis D
    cost_dbhw = result[0] if return_metadata else result
    cost = jnp.transpose(cost_dbhw, (1, 2, 3, 0))  # [B, h, w, D]

    # Aux outputs (cheap: one more projection at the farthest plane).
    best = jnp.argmax(cost, axis=-1)  # first index on ties, like torch.argmax
    lowest_cost = jnp.take_along_axis(planes[:, None, None, :], best[..., None], axis=-1)[..., 0]
    _, uv_far, z_far = project_plane(planes[:, -1])
    in_front = jnp.any((z_far > 0) & valid_b, axis=1)
    u, v = uv_far[..., 0], uv_far[..., 1]
    inside = ((u > OVERALL_MASK_BORDER) & (u < w - OVERALL_MASK_BORDER)
              & (v > OVERALL_MASK_BORDER) & (v < h - OVERALL_MASK_BORDER))
    in_image = jnp.any(inside & valid_b, axis=1)
    aux: dict[str, Any] = {
        "depth_planes": planes,
        "lowest_cost": lowest_cost,
        "overall_mask": in_front & in_image,
        "pose_distance_raw": {"combined": combined, "r_measure": r_measure,
                              "t_measure": t_measure},
    }
    if return_metadata:
      to_bn = lambda x: jnp.moveaxis(x, 0, 2)  # [D, B, N, h, w, ...] -> [B, N, D, h, w, ...]
      for name, value in result[1].items():
        if value is not None:
          aux[name] = to_bn(value)
    return cost, aux

  def _check_inputs(self, ref_feat, src_feats, ref_invK, src_K, src_T_ref, ref_T_src,
                    view_valid, min_depth, max_depth, prompts, transferred_prompts=None
                    ) -> None:
    """Raises ValueError naming the argument and the expected shape."""
    if ref_feat.ndim != 4:
      raise ValueError(f"CostVolume: ref_feat must be [B, h, w, C], found {ref_feat.shape}.")
    b, h, w, c = ref_feat.shape
    if src_feats.ndim != 5 or src_feats.shape[0] != b or src_feats.shape[2:] != (h, w, c):
      raise ValueError(f"CostVolume: src_feats must be [B={b}, N, {h}, {w}, {c}], found "
                       f"{src_feats.shape}.")
    n = src_feats.shape[1]
    expected = {"ref_invK": (ref_invK, (b, 3, 3)), "src_K": (src_K, (b, n, 3, 3)),
                "src_T_ref": (src_T_ref, (b, n, 4, 4)), "ref_T_src": (ref_T_src, (b, n, 4, 4)),
                "view_valid": (view_valid, (b, n))}
    for name, (arr, shape) in expected.items():
      if tuple(arr.shape) != shape:
        raise ValueError(f"CostVolume: {name} must have shape {shape}, found {arr.shape}.")
    for name, arr in (("min_depth", min_depth), ("max_depth", max_depth)):
      if jnp.size(arr) != b:
        raise ValueError(f"CostVolume: {name} must hold B={b} values, found shape "
                         f"{jnp.shape(arr)}.")
    if self.pacv or self.hints:
      if prompts is None:
        raise ValueError("CostVolume(pacv=True or hints=True) needs prompts [B, 1 + N, h, w].")
      if tuple(prompts.shape) != (b, 1 + n, h, w):
        raise ValueError(f"CostVolume: prompts must be [B, 1 + N, h, w] = {(b, 1 + n, h, w)} "
                         f"(min-pooled to the matching resolution), found {prompts.shape}.")
    if self.hints and transferred_prompts is not None and (
        tuple(transferred_prompts.shape) != (b, n, h, w)):
      raise ValueError(f"CostVolume(hints=True): transferred_prompts must be [B, N, h, w] = "
                       f"{(b, n, h, w)}, found {transferred_prompts.shape}.")
    if self.pacv:
      if self.transfer and (transferred_prompts is None
                            or tuple(transferred_prompts.shape) != (b, n, h, w)):
        raise ValueError(f"CostVolume(transfer=True): transferred_prompts must be [B, N, h, w] "
                         f"= {(b, n, h, w)} (min-pooled to the matching resolution), found "
                         f"{None if transferred_prompts is None else transferred_prompts.shape}.")
    if self.num_planes < 2:
      raise ValueError(f"CostVolume: num_planes must be >= 2, found {self.num_planes}.")


def _masked_softmax_sum(score: Array, logit: Array, valid: Array) -> Array:
  """sum_j softmax_j(logit) * score_j over valid views (axis 1); 0 if none is valid.

  score, logit: [B, N, h, w]; valid: bool broadcastable to them.
  """
  valid = jnp.broadcast_to(valid, logit.shape)
  masked = jnp.where(valid, logit, -jnp.inf)
  # N is short: maximum and sums as chains (layers.sum_short_axis says why).
  peak = layers.max_short_axis(masked, axis=1)[:, None]
  peak = jnp.where(jnp.isfinite(peak), peak, 0.0)
  # Double where: invalid entries reach exp as exp(0), so neither values nor gradients blow up.
  expo = jnp.where(valid, jnp.exp(jnp.where(valid, logit - peak, 0.0)), 0.0)
  denom = layers.sum_short_axis(expo, axis=1)
  weighted = layers.sum_short_axis(expo * jnp.where(valid, score, 0.0), axis=1)
  return weighted / jnp.where(denom > 0, denom, 1.0)
