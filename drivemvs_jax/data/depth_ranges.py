"""Depth-range rules of the evaluation (`config.eval.depth_range`), computed on the host per clip.

The range goes into the batch (`depth_range [B,2]`), so the model runs with its default
`depth_range_mode="batch"`; only 'mvsanywhere' and 'release' (MODEL_RANGE_RULES) leave it to the
model's in-graph rules.

Rules (RELEASE.md §6):
* `prompt`: (0.5 q02, 2 q98) of every valid prompt value of the clip (all valid views and
  frames, after the prompt mode), clamped to `data.depth_range.clamp`
  (`transforms.prompt_depth_range`, the rule of the data pipeline); a clip without any prompt
  takes `data.depth_range.fixed`.
* `auto`: `prompt` when the clip has a prompt, else `heuristic` (the release's test default).
  With prompts present it is `prompt` exactly.
* `heuristic`: MVSAnywhere's pose heuristic per frame (`models.depth_range.
  heuristic_depth_range`: baselines of the sources to the reference turned into disparities of
  the whole and of 1% of the image width), with the release's guards: a frame is static when
  d_max is non-finite, <= 1e-3 or <= 1.5 d_min; d_min is raised to d_max / 1000; static frames
  take `data.depth_range.fixed` (the release's fallback is [0.5, 150] m). Then one range per
  clip: min over its frames of d_min, max of d_max. Not clamped (neither MVSAnywhere nor the
  release clamps it).
* `gt`: min and max of the clip's valid ground truth (finite, > 0.5 m, the metrics' validity),
  for like-for-like comparison with papers that used it. The release widens its GT range
  randomly (max x U[1,2), min x U[0.5,1), also at test time); we do not. A clip without valid GT
  takes `fixed`; d_max is kept >= 1.01 d_min.
* `fixed`: `data.depth_range.fixed`.
* `mvsanywhere`: the batch gets the `prompt` range (what non-model predictors such as the
  densification baselines use for their fill); the model computes its own range in the graph
  (`depth_range_mode="mvsanywhere"`: the pose heuristic per frame, no guards).
* `release`: as `mvsanywhere` on the host; the model computes the release's own per-clip rule
  in the graph (`depth_range_mode="release"`, `models.depth_range.release_depth_range`): (0.5
  q(0.002), 2 q(0.998)) of the clip's reference and transferred source prompts, not clamped,
  and without prompts the guarded pose heuristic shared over the clip. It reproduces the
  release's test-time range; `auto` stays the host rule of the comparison tables in both model
  forms.

`batch_depth_ranges` also returns, per clip, the rule actually used ('prompt', 'heuristic',
'gt' or 'fixed'), which evaluation writes to frames.csv.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from drivemvs_jax import conventions
from drivemvs_jax.data import transforms
from drivemvs_jax.models import depth_range as model_depth_range

RANGE_RULES = ("auto", "prompt", "heuristic", "gt", "fixed", "mvsanywhere", "release")
# Rules a model computes in its graph (the value is its `depth_range_mode`); the batch still gets
# the `prompt` range, for the predictors that read it.
MODEL_RANGE_RULES = ("mvsanywhere", "release")

# The release's static-clip guards (DepthModel.estimate_depth_range), shared with the model's
# in-graph release rule (`models.depth_range.release_depth_range`).
STATIC_MAX_DEPTH = model_depth_range.STATIC_MAX_DEPTH
STATIC_MIN_RATIO = model_depth_range.STATIC_MIN_RATIO
NEAR_PLANE_DIVISOR = model_depth_range.NEAR_PLANE_DIVISOR


def check_rule(rule: str, what: str = "eval.depth_range") -> str:
  """`rule` if it is one of RANGE_RULES, else a one-line ValueError naming `what`."""
  if rule not in RANGE_RULES:
    raise ValueError(f"{what}={rule!r}: expected one of {', '.join(RANGE_RULES)}")
  return rule


def heuristic_frame_ranges(K: np.ndarray, cam_T_world: np.ndarray, view_valid: np.ndarray,
                           image_width: int, fallback: tuple[float, float]
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """The pose heuristic with the release's guards, per frame.

  Args:
    K: `[F,V,3,3]` intrinsics at the image size (view 0 the reference).
    cam_T_world: `[F,V,4,4]` extrinsics.
    view_valid: `[F,V]` bool; invalid sources are left out (a frame without any is static).
    image_width: W of the images K refers to.
    fallback: (d_min, d_max) of static frames.

  Returns:
    (d_min [F], d_max [F], static [F] bool), float32 as the release.
  """
  cam_T_world = np.asarray(cam_T_world, np.float64)
  src_T_ref = (cam_T_world[:, 1:] @ np.linalg.inv(cam_T_world[:, :1])).astype(np.float32)
  # numpy twin of `models.depth_range.heuristic_depth_range` (the data pipeline must not
  # dispatch jax ops from its workers; tested equal): d_min = min_j |t_j| f / W,
  # d_max = max_j |t_j| f / (0.01 W), f the first source's focal length.
  dist = np.linalg.norm(src_T_ref[..., :3, 3], axis=-1)  # [F, N]
  src_valid = np.asarray(view_valid, bool)[:, 1:]
  lo = np.min(np.where(src_valid, dist, np.inf), axis=1)
  hi = np.max(np.where(src_valid, dist, -np.inf), axis=1)
  src_fx = np.asarray(K, np.float32)[:, 1, 0, 0]
  with np.errstate(invalid="ignore", over="ignore"):
    d_min = (lo * src_fx / np.float32(image_width)).astype(np.float32)
    d_max = (hi * src_fx / np.float32(0.01 * image_width)).astype(np.float32)
  with np.errstate(invalid="ignore"):
    static = ~np.isfinite(d_max) | (d_max <= STATIC_MAX_DEPTH) | (d_max <= d_min * STATIC_MIN_RATIO)
    d_min = np.maximum(d_min, d_max / np.float32(NEAR_PLANE_DIVISOR))
  d_min = np.where(static, np.float32(fallback[0]), d_min).astype(np.float32)
  d_max = np.where(static, np.float32(fallback[1]), d_max).astype(np.float32)
  return d_min, d_max, static


def heuristic_clip_range(K: np.ndarray, cam_T_world: np.ndarray, view_valid: np.ndarray,
                         image_width: int, fallback: tuple[float, float]
                         ) -> tuple[np.ndarray, str]:
  """`[2]` float32 heuristic range of one clip (`[T,V,...]` inputs) and the rule it came from:
  'heuristic', or 'fixed' when every frame is static."""
  d_min, d_max, static = heuristic_frame_ranges(K, cam_T_world, view_valid, image_width,
                                                fallback)
  return (np.array([d_min.min(), d_max.max()], np.float32),
          "fixed" if bool(np.all(static)) else "heuristic")


def gt_clip_range(depth: np.ndarray, fallback: tuple[float, float],
                  min_depth: float = conventions.EVAL_MIN_DEPTH) -> tuple[np.ndarray, str]:
  """`[2]` float32 (min, max) of the valid GT of one clip (`[T,H,W]`), or `fallback`."""
  depth = np.asarray(depth, np.float64)
  valid = np.isfinite(depth) & (depth > min_depth)
  if not valid.any():
    return np.asarray(fallback, np.float32), "fixed"
  lo, hi = float(depth[valid].min()), float(depth[valid].max())
  return np.array([lo, max(hi, lo * 1.01)], np.float32), "gt"


def clip_depth_range(arrays: Mapping[str, Any], b: int, rule: str, data_config
                     ) -> tuple[np.ndarray, str]:
  """`[2]` float32 range of clip `b` of a numpy batch under `rule`, and the rule used."""
  check_rule(rule)
  fixed = tuple(float(v) for v in data_config.depth_range.fixed)
  clamp = tuple(float(v) for v in data_config.depth_range.clamp)
  if rule == "fixed":
    return np.asarray(fixed, np.float32), "fixed"
  if rule == "gt":
    if "depth" not in arrays:
      raise KeyError("eval.depth_range='gt': the batch has no ground-truth 'depth'")
    return gt_clip_range(arrays["depth"][b], fixed)
  valid = np.asarray(arrays["view_valid"][b], bool)
  prompts = np.asarray(arrays["prompt"][b])[valid]
  has_prompt = bool(np.any(prompts > 0))
  if rule == "prompt" or rule in MODEL_RANGE_RULES or (rule == "auto" and has_prompt):
    return (transforms.prompt_depth_range(prompts, clamp, fixed).astype(np.float32),
            "prompt" if has_prompt else "fixed")
  # 'heuristic', or 'auto' without any prompt.
  width = np.asarray(arrays["images"]).shape[-2]
  return heuristic_clip_range(arrays["K"][b], arrays["cam_T_world"][b], arrays["view_valid"][b],
                              width, fixed)


def batch_depth_ranges(arrays: Mapping[str, Any], rule: str, data_config
                       ) -> tuple[np.ndarray, list[str]]:
  """`([B,2] float32 ranges, [B] rules used)` of a numpy batch (module docstring)."""
  check_rule(rule)
  b_size = np.asarray(arrays["prompt"]).shape[0]
  ranges = np.zeros((b_size, 2), np.float32)
  used = []
  for b in range(b_size):
    ranges[b], rule_used = clip_depth_range(arrays, b, rule, data_config)
    used.append(rule_used)
  return ranges, used


__all__ = ["MODEL_RANGE_RULES", "RANGE_RULES", "batch_depth_ranges", "check_rule",
           "clip_depth_range", "gt_clip_range", "heuristic_clip_range", "heuristic_frame_ranges"]
