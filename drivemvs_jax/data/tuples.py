"""Clips of T reference frames, each with up to N source frames chosen by pose distance.

The source rule follows MVSAnywhere / DeepVideoMVS (REFERENCE §12), offline variant:
1. candidates are the frames within `window` of the reference (past and, if `use_future`,
   future), nearest in time first;
2. a candidate becomes a keyframe if its combined pose distance to the reference and to every
   keyframe accepted so far is >= `keyframe_distance` (the `dense` rule's test);
3. keyframes are ranked by the DVMVS penalty against the reference,
   `(R - opt_R)^2 + (5 (opt_t - t)^2 if t < opt_t else (t - opt_t)^2)`, and the best N kept
   (scored against the reference itself, not against the first accepted neighbour as the
   reference code's quirk does);
4. with fewer than N keyframes (an ego-static car), the nearest non-keyframes fill the tuple
   (MVSAnywhere pads with recent non-keyframes too) when `pad_with_nonkeyframes`;
5. what is still missing (a sequence shorter than N + 1 frames) is padding: the reference
   index with `valid=False`.
The chosen sources are sorted by ascending combined pose distance, as MVSAnywhere's
`__getitem__` does.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from drivemvs_jax.geometry import cameras


@dataclasses.dataclass(frozen=True)
class Clip:
  """One training/eval sample before loading.

  Attributes:
    ref_ids: `[T]` int reference frame indices (consecutive at the clip's frame stride).
    src_ids: `[T,N]` int source frame indices (the reference index where padded).
    src_valid: `[T,N]` bool, False for padding.
  """
  ref_ids: np.ndarray
  src_ids: np.ndarray
  src_valid: np.ndarray

  def view_ids(self) -> np.ndarray:
    """`[T,V]` frame indices, view 0 = reference."""
    return np.concatenate([self.ref_ids[:, None], self.src_ids], axis=1)

  def view_valid(self) -> np.ndarray:
    """`[T,V]` bool, the reference always valid."""
    return np.concatenate([np.ones_like(self.src_valid[:, :1]), self.src_valid], axis=1)


def pose_distance(ref_world_T_cam: np.ndarray, meas_world_T_cam: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """DeepVideoMVS pose distance between camera poses (`[...,4,4]` world_T_cam each).

  Returns:
    (combined, rotation, translation), `[...]` each: on `ref_T_meas = inv(ref) @ meas`,
    rotation = sqrt(2 (1 - min(3, tr R) / 3)), translation = ||t||, combined = sqrt(t^2 + R^2).
  """
  rel = cameras.invert_pose(ref_world_T_cam) @ meas_world_T_cam
  trace = np.trace(rel[..., :3, :3], axis1=-2, axis2=-1)
  rot = np.sqrt(np.maximum(2.0 * (1.0 - np.minimum(3.0, trace) / 3.0), 0.0))
  trans = np.linalg.norm(rel[..., :3, 3], axis=-1)
  return np.sqrt(trans ** 2 + rot ** 2), rot, trans


def dvmvs_penalty(rot: np.ndarray, trans: np.ndarray, optimal_t: float = 0.15,
                  optimal_r: float = 0.0) -> np.ndarray:
  """DeepVideoMVS measurement-frame penalty (lower is better)."""
  t_term = np.where(trans < optimal_t, 5.0 * (optimal_t - trans) ** 2, (trans - optimal_t) ** 2)
  return (rot - optimal_r) ** 2 + t_term


def _cfg(cfg: Any, name: str, default):
  return getattr(cfg, name, default) if cfg is not None else default


def select_sources(cam_T_world: np.ndarray, ref: int, num_sources: int, cfg: Any = None
                   ) -> tuple[np.ndarray, np.ndarray]:
  """Source frames for reference frame `ref` of a sequence.

  Args:
    cam_T_world: `[F,4,4]` extrinsics of every frame of the sequence.
    ref: reference frame index.
    num_sources: N.
    cfg: the data config's `tuples` block (keyframe_distance, optimal_t, optimal_r, window,
      use_future, pad_with_nonkeyframes); None for the defaults.

  Returns:
    (ids `[N]` int32, valid `[N]` bool).
  """
  keyframe_distance = _cfg(cfg, "keyframe_distance", 0.1)
  window = int(_cfg(cfg, "window", 30))
  use_future = bool(_cfg(cfg, "use_future", True))
  num_frames = cam_T_world.shape[0]
  world_T_cam = cameras.invert_pose(np.asarray(cam_T_world, np.float64))
  # Candidates, nearest in time first; at equal distance the past frame first.
  candidates = []
  for step in range(1, window + 1):
    for c in ((ref - step, ref + step) if use_future else (ref - step,)):
      if 0 <= c < num_frames:
        candidates.append(c)
  keyframes = []
  buffer = [ref]
  for c in candidates:
    dist, _, _ = pose_distance(world_T_cam[np.array(buffer)], world_T_cam[c][None])
    if np.all(dist >= keyframe_distance):
      keyframes.append(c)
      buffer.append(c)
  chosen = []
  if keyframes:
    kf = np.array(keyframes)
    _, rot, trans = pose_distance(world_T_cam[ref][None], world_T_cam[kf])
    penalty = dvmvs_penalty(rot, trans, _cfg(cfg, "optimal_t", 0.15),
                            _cfg(cfg, "optimal_r", 0.0))
    order = np.argsort(penalty, kind="stable")
    chosen = [int(k) for k in kf[order[:num_sources]]]
  if len(chosen) < num_sources and _cfg(cfg, "pad_with_nonkeyframes", True):
    for c in candidates:
      if len(chosen) == num_sources:
        break
      if c not in chosen:
        chosen.append(c)
  if chosen:
    dist, _, _ = pose_distance(world_T_cam[ref][None], world_T_cam[np.array(chosen)])
    chosen = [chosen[k] for k in np.argsort(dist, kind="stable")]
  valid = [True] * len(chosen) + [False] * (num_sources - len(chosen))
  chosen = chosen + [ref] * (num_sources - len(chosen))
  return np.array(chosen, np.int32), np.array(valid, bool)


def make_clips(cam_T_world: np.ndarray, frames_per_clip: int, num_sources: int,
               frame_stride: int = 1, clip_step: int = 1, cfg: Any = None) -> list[Clip]:
  """All clips of a sequence: T references `start + frame_stride * t`, starts `clip_step` apart.

  A sequence shorter than one clip gives no clips.
  """
  if frames_per_clip < 1 or num_sources < 0 or frame_stride < 1 or clip_step < 1:
    raise ValueError(f"make_clips: bad sizes T={frames_per_clip} N={num_sources} "
                     f"stride={frame_stride} step={clip_step}")
  num_frames = cam_T_world.shape[0]
  span = (frames_per_clip - 1) * frame_stride
  cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
  clips = []
  for start in range(0, num_frames - span, clip_step):
    refs = start + frame_stride * np.arange(frames_per_clip)
    ids, valid = [], []
    for r in refs:
      if int(r) not in cache:
        cache[int(r)] = select_sources(cam_T_world, int(r), num_sources, cfg)
      ids.append(cache[int(r)][0])
      valid.append(cache[int(r)][1])
    clips.append(Clip(refs.astype(np.int32), np.stack(ids).reshape(frames_per_clip, num_sources),
                      np.stack(valid).reshape(frames_per_clip, num_sources)))
  return clips
