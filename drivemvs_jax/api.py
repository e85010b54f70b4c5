"""Python API: load a trained run or exported weights, predict metric depth of a clip in arrays.

    import drivemvs_jax
    model = drivemvs_jax.api.load("runs/tiny")            # latest step; load(W, step=S)
    model = drivemvs_jax.api.load("weights/tiny")         # or a `convert --kind export` folder
    depth = model.predict_clip(images, K, world_T_cam,    # [T,H,W,3], [T,3,3] | [3,3], [T,4,4]
                               lidar=points, cam_T_lidar=cam_T_lidar)   # -> [T,H,W] metres

`predict_clip` runs what `python -m drivemvs_jax.predict` runs on a clip folder (that command
is a thin layer over `run_windows` here, so both give the same depth for the same clip and
options): sliding temporal windows of T = `data.frames_per_clip` frames every `stride`
frames, N = `data.num_sources` sources per reference frame by the data pipeline's pose rule
(`data/tuples.py`), the eval transforms of the data pipeline (`data/transforms.build_sample`:
the whole frame resized to `data.image_hw` with K scaled alike, per `data.eval_fit`,
prompts projected from each view's own LiDAR sweep, the depth range from the prompts by
`data.depth_range.eval`, the fixed range without prompts), frames in several windows combined
by `combine` ('mean': geometric mean; 'last': the latest window).

Devices: each forward's windows are split over `devices` local devices (`predict_clip(...,
devices=N)`; default `config.eval.devices` = 0: every local device, one window each, as
`batch_size` 1 then becomes the device count), the variables replicated on them, one jitted
program on all (`data_parallel`, `evaluate.DataParallelStep`); the depth equals the
one-device depth to float32 rounding. On one device nothing changes.

Any image size and aspect ratio is accepted, and every pixel gets a depth. How a frame
becomes the network's `data.image_hw` input is the config's `data.eval_fit`
(`transforms.fit_box`): 'resize' (default) the whole frame, each axis scaled on its own with K
scaled alike; 'pad' the frame centred in zero padding of the model's aspect, then resized;
'crop' the largest centred crop of the model's aspect (MVSAnywhere's evaluation protocol),
where depth outside the crop box is 0 = invalid (a 1242x375 KITTI frame keeps 500 columns at
4:3). The network's depth is resized back (nearest) onto the box in the input's pixels, so the
caller's K applies to the returned depth unchanged. The fit is the loaded config's
(`model.config.data.eval_fit = "crop"`; `predict --config.data.eval_fit=crop`).

Prompts (optional): `lidar`, one `[P,3|4]` sweep per frame in the LiDAR frame with
`cam_T_lidar` (`[4,4]` or `[T,4,4]`), or `prompt_depth`, sparse depth `[T,H,W]` in metres
already in the camera's pixels (0 = no return; e.g. `clip_folder.read_clip(...).prompt(i)`);
its pixels are back-projected with K and re-projected exactly as a LiDAR sweep would be, so
they follow the input fit and resize. `prompt_mode` keeps the prompts of every view ('both'), the
reference only ('cur_only'), the sources only ('src_only') or none ('none'); the depth range
is derived from the prompts that are kept.

Input errors raise `InputError` (a ValueError) with one line naming the argument: bad shapes or
dtypes, non-rigid poses, intrinsics that are not in pixels of the images, values that look
like millimetres rather than metres, an unknown prompt mode. `load` raises FileNotFoundError
naming a missing folder or file.
"""

from __future__ import annotations

import collections
import copy
import dataclasses
import functools
import json
import os
from typing import Any, Iterator, Mapping, Protocol, Sequence

import ml_collections
import numpy as np
import tqdm

from drivemvs_jax import batch as batch_lib
from drivemvs_jax import metrics as metrics_lib
from drivemvs_jax import paths
from drivemvs_jax.data import config as data_config_lib
from drivemvs_jax.data import prompt_modes
from drivemvs_jax.data import transforms
from drivemvs_jax.data import tuples
from drivemvs_jax.geometry import cameras

COMBINE_MODES = ("mean", "last")
PROMPT_MODES = prompt_modes.PROMPT_MODES
# Beyond these a value is taken for millimetres or centimetres, not metres.
MAX_PROMPT_DEPTH_M = 1000.0
MAX_LIDAR_RANGE_M = 1000.0
MAX_FRAME_STEP_M = 100.0   # median distance between consecutive cameras
_RIGID_TOL = 1e-3          # |R R^T - I| (as clip folders: 6-digit text files pass)


class InputError(ValueError):
  """A bad argument of `predict_clip` / `load`; the message is one line naming it."""


# ------------------------------------------------------------------------------------------
# Windows (shared with the `predict` command)
# ------------------------------------------------------------------------------------------


def sliding_windows(num_frames: int, window: int, stride: int) -> list[int]:
  """First frames of the windows: 0, stride, 2 stride, ... plus one ending at the last frame."""
  if num_frames < 1 or window < 1 or stride < 1:
    raise ValueError(f"sliding_windows: bad sizes frames={num_frames} window={window} "
                     f"stride={stride}")
  window = min(window, num_frames)
  starts = list(range(0, num_frames - window + 1, stride))
  if starts[-1] != num_frames - window:
    starts.append(num_frames - window)
  return starts


def to_native(depth: np.ndarray, box: tuple[int, int, int, int], image_hw: tuple[int, int]
              ) -> np.ndarray:
  """Model-size depth `[h,w]` nearest-resized onto `box` (x0, y0, w, h) of an `image_hw` map.

  The box is `transforms.fit_box`'s: the whole map ('resize'), inside it ('crop': 0 outside)
  or around it ('pad': the padding's depth is dropped).
  """
  x0, y0, w, h = box
  resized = metrics_lib.nearest_resize(np.asarray(depth, np.float32), (h, w))
  if (x0, y0, w, h) == (0, 0, image_hw[1], image_hw[0]):
    return resized
  out = np.zeros(tuple(image_hw), np.float32)
  in_image, in_box = transforms.box_overlap(box, image_hw)
  out[in_image] = resized[in_box]
  return out


class FrameSource(Protocol):
  """The frames `run_windows` reads: a clip folder (`predict`) or arrays (`predict_clip`).

  `frame(i)` returns `image` uint8 [H,W,3], `K` [3,3] in pixels of it, `cam_T_world` [4,4]
  and, when `has_prompts`, `lidar_points` [P,3|4] with `cam_T_lidar` [4,4], or
  `prompt_depth` [H,W] sparse metres in the image's pixels.
  """

  image_hw: tuple[int, int]
  has_prompts: bool

  def __len__(self) -> int:
    ...

  def poses(self) -> np.ndarray:
    """[F,4,4] float64 cam_T_world."""
    ...

  def frame(self, i: int) -> dict[str, Any]:
    ...

  def frame_name(self, i: int) -> str:
    ...


@dataclasses.dataclass(frozen=True)
class WindowPlan:
  """How a clip is cut: `window` frames from each of `starts`, every `stride` frames, and how
  a frame becomes the model's input (`fit`, `crop_box`: `transforms.fit_box`)."""
  num_frames: int
  window: int
  stride: int
  starts: tuple[int, ...]
  model_hw: tuple[int, int]
  image_hw: tuple[int, int]
  crop_box: tuple[int, int, int, int]   # (x0, y0, w, h) in the clip's pixels (may leave it: pad)
  fit: str = "resize"                   # data.eval_fit


def plan_windows(num_frames: int, image_hw: tuple[int, int], data_cfg: Any, stride: int = 0
                 ) -> WindowPlan:
  """The windows of a clip of `num_frames` frames of `image_hw` (stride 0: max(T // 2, 1)),
  under the config's `data.eval_fit` (InputError naming it when unknown)."""
  window = min(int(data_cfg.frames_per_clip), num_frames)
  stride = int(stride) or max(window // 2, 1)
  model_hw = tuple(int(v) for v in data_cfg.image_hw)
  fit = data_config_lib.resolve_eval_fit(data_cfg, InputError)
  return WindowPlan(num_frames, window, stride, tuple(sliding_windows(num_frames, window, stride)),
                    model_hw, tuple(image_hw), transforms.fit_box(tuple(image_hw), model_hw, fit),
                    fit)


def check_options(combine: str, prompt_mode: str, stride: int, batch_size: int) -> None:
  if combine not in COMBINE_MODES:
    raise InputError(f"combine={combine!r}: expected one of {', '.join(COMBINE_MODES)}")
  if prompt_mode not in PROMPT_MODES:
    raise InputError(f"prompt_mode={prompt_mode!r}: expected one of {', '.join(PROMPT_MODES)}")
  if int(stride) < 0:
    raise InputError(f"stride={stride}: expected >= 0 frames (0: T // 2)")
  if int(batch_size) < 1:
    raise InputError(f"batch_size={batch_size}: expected >= 1 windows per call")


def run_windows(predictor, frames: FrameSource, data_cfg: Any, plan: WindowPlan, *,
                combine: str = "mean", beams: int = 0, lidar_beams: int = 64,
                prompt_mode: str = "both", batch_size: int = 1, sky: bool = False,
                progress: bool = False) -> Iterator[tuple[int, np.ndarray, np.ndarray | None]]:
  """Runs `predictor` over the windows of `plan`; yields each frame once, in order, when done.

  Yields `(frame index, depth [H,W] float32 metres in the clip's pixels (every pixel; 0
  outside the crop box under `data.eval_fit='crop'`), sky probability [H,W] float32 or
  None)`. A frame is final as soon as no later window
  holds it, so at most T + batch_size windows' frames of predictions are held, and decoded
  frames live in an LRU cache of 2 T (N + 1) batch_size entries.

  Args:
    predictor: an `evaluate.Predictor` (`DepthModel` for `sky`).
    frames: the clip.
    data_cfg: the `data` config (T, N, image size, tuple and depth-range rules).
    plan: `plan_windows(len(frames), frames.image_hw, data_cfg, stride)`.
    combine: 'mean' (geometric mean over windows, arithmetic for sky) or 'last'.
    beams, lidar_beams: keep `beams` of the sweep's `lidar_beams` beams (0 = all).
    prompt_mode: which views keep their prompt (`data.prompt_modes`); the depth range comes
      from the kept prompts.
    batch_size: windows per predictor call.
    sky: also the sky probability (the model's finest sky head).
    progress: tqdm progress bar over windows.
  """
  check_options(combine, prompt_mode, 0, batch_size)
  if sky and not isinstance(predictor, DepthModel):
    raise InputError(f"sky: predictor {getattr(predictor, 'name', predictor)!r} gives no sky "
                     "probability (only a loaded model does)")
  window, starts = plan.window, list(plan.starts)
  poses = np.asarray(frames.poses()[:plan.num_frames], np.float64)
  num_sources = int(data_cfg.num_sources)
  source_cfg = data_config_lib.source_config("clip", root="arrays", prompt="lidar",
                                             beams=int(beams), source_beams=int(lidar_beams))
  synth_cfg = transforms.synthesis_config(data_cfg.prompt_synthesis)
  keep = prompt_modes.view_keep_mask(prompt_mode, num_sources + 1)
  cache: collections.OrderedDict[int, dict[str, Any]] = collections.OrderedDict()
  # Consecutive windows share most of their frames; a few windows' worth bounds the memory.
  cache_size = max(2 * window * (num_sources + 1) * int(batch_size), 8)
  sources: dict[int, tuple[np.ndarray, np.ndarray]] = {}

  def load(i: int) -> dict[str, Any]:
    if i in cache:
      cache.move_to_end(i)
      return cache[i]
    cache[i] = frames.frame(i)
    while len(cache) > cache_size:
      cache.popitem(last=False)
    return cache[i]

  def sample(start: int) -> dict[str, np.ndarray]:
    refs = list(range(start, start + window))
    for r in refs:
      if r not in sources:
        sources[r] = tuples.select_sources(poses, r, num_sources, data_cfg.tuples)
    for r in [r for r in sources if r < start]:
      del sources[r]
    ids = np.stack([np.concatenate([[r], sources[r][0]]) for r in refs])
    valid = np.stack([np.concatenate([[True], sources[r][1]]) for r in refs])
    rows = [[load(int(i)) for i in row] for row in ids]
    names = [[frames.frame_name(int(i)) for i in row] for row in ids]
    # build_sample projects prompts only into views marked valid: without prompts no view is
    # marked (every prompt stays empty, the depth range falls back to the fixed one), and the
    # prompt mode unmarks the views it drops (the range then comes from the kept prompts).
    build_valid = valid & keep[None, :] if frames.has_prompts else np.zeros_like(valid)
    out = transforms.build_sample(rows, build_valid, data_cfg, source_cfg,
                                  np.random.default_rng(0), False, int(lidar_beams), names,
                                  synth_cfg=synth_cfg)
    out["view_valid"] = valid.astype(bool)
    return {k: np.asarray(out[k]) for k in batch_lib.REQUIRED_KEYS}

  pending: dict[int, list[Any]] = {}  # frame -> [sum of log depth | depth, sky sum | sky, count]
  name = getattr(predictor, "name", type(predictor).__name__)
  bar = tqdm.tqdm(total=len(starts), desc="windows", disable=not progress)
  try:
    for first in range(0, len(starts), int(batch_size)):
      group = starts[first:first + int(batch_size)]
      samples = [sample(s) for s in group]
      arrays = {k: np.stack([s[k] for s in samples]) for k in batch_lib.REQUIRED_KEYS}
      batch_lib.validate_batch(arrays)
      out = predictor.predict(arrays, sky=True) if sky else predictor.predict(arrays)
      depth = np.asarray(out["depth"], np.float32)
      if depth.ndim != 4 or depth.shape[:2] != (len(group), window):
        raise ValueError(f"predictor {name!r}: depth expected [{len(group)},{window},h,w], "
                         f"found {depth.shape}")
      sky_prob = np.asarray(out["sky_prob"], np.float32) if sky else None
      for b, start in enumerate(group):
        if not np.all(np.isfinite(depth[b])) or np.any(depth[b] <= 0):
          raise FloatingPointError(f"predictor {name!r}: non-finite or non-positive depth in "
                                   f"window starting at frame {start}")
        for t in range(window):
          r = start + t
          s = None if sky_prob is None else sky_prob[b, t].astype(np.float64)
          if combine == "mean":
            acc = pending.setdefault(r, [0.0, 0.0, 0])
            acc[0] = acc[0] + np.log(depth[b, t].astype(np.float64))
            acc[1] = acc[1] + (0.0 if s is None else s)
            acc[2] += 1
          else:  # the latest window wins; kept as is (no log round trip)
            pending[r] = [depth[b, t], s, 1]
        w = first + b
        next_start = starts[w + 1] if w + 1 < len(starts) else plan.num_frames
        for r in sorted(k for k in pending if k < next_start):
          value, sky_value, count = pending.pop(r)
          model_depth = np.exp(value / count) if combine == "mean" else value
          native_depth = to_native(model_depth.astype(np.float32), plan.crop_box, plan.image_hw)
          native_sky = None
          if sky_prob is not None:
            model_sky = sky_value / count if combine == "mean" else sky_value
            # The sky head may be coarser than the depth: to the depth's grid, then as it.
            model_sky = metrics_lib.nearest_resize(model_sky.astype(np.float32), depth.shape[2:])
            native_sky = to_native(model_sky, plan.crop_box, plan.image_hw)
          yield r, native_depth, native_sky
        bar.update(1)
  finally:
    bar.close()


# ------------------------------------------------------------------------------------------
# Arrays as a clip
# ------------------------------------------------------------------------------------------


def _array(value: Any, name: str) -> np.ndarray:
  try:
    return np.asarray(value)
  except Exception as e:  # pylint: disable=broad-except
    raise InputError(f"{name}: not an array ({type(value).__name__}: {e})") from None


def _check_rigid(poses: np.ndarray, name: str) -> None:
  """InputError naming `name[i]` unless every `[...,4,4]` pose is a finite rigid transform."""
  if not np.all(np.isfinite(poses)):
    i = int(np.nonzero(~np.isfinite(poses).reshape(len(poses), -1).all(-1))[0][0])
    raise InputError(f"{name}[{i}]: non-finite values")
  bottom = np.abs(poses[:, 3] - [0.0, 0.0, 0.0, 1.0]).max(-1)
  rot = poses[:, :3, :3]
  err = np.abs(rot @ np.swapaxes(rot, -1, -2) - np.eye(3)).max(axis=(-1, -2))
  det = np.linalg.det(rot)
  bad = np.nonzero((err > _RIGID_TOL) | (det < 0.0) | (bottom > 1e-6))[0]
  if bad.size:
    i = int(bad[0])
    raise InputError(f"{name}[{i}]: not a rigid transform (|R R^T - I| = {err[i]:.3g}, det R = "
                     f"{det[i]:.3g}, last row {poses[i, 3].tolist()}); expected [R|t; 0 0 0 1] "
                     "with R a rotation and t in metres")


def _poses(value: Any, name: str, num_frames: int, allow_single: bool) -> np.ndarray:
  """`[T,4,4]` float64 from `[T,4,4]` / `[T,3,4]` (or one `[4,4]` / `[3,4]` if allowed)."""
  poses = _array(value, name).astype(np.float64) if value is not None else None
  if poses is None or poses.ndim not in (2, 3) or poses.shape[-2:] not in ((4, 4), (3, 4)) or (
      poses.ndim == 2 and not allow_single) or (poses.ndim == 3 and len(poses) != num_frames):
    found = None if poses is None else poses.shape
    single = " or [4,4]" if allow_single else ""
    raise InputError(f"{name}: expected [T,4,4]{single} with T={num_frames} (rows [R|t]), found "
                     f"shape {found}")
  if poses.ndim == 2:
    poses = np.broadcast_to(poses, (num_frames,) + poses.shape)
  if poses.shape[-2] == 3:
    bottom = np.broadcast_to(np.array([0.0, 0.0, 0.0, 1.0]), poses.shape[:-2] + (1, 4))
    poses = np.concatenate([poses, bottom], axis=-2)
  poses = np.ascontiguousarray(poses)
  _check_rigid(poses, name)
  return poses


def _images(value: Any) -> np.ndarray:
  images = _array(value, "images")
  if images.ndim != 4 or images.shape[-1] != 3 or images.shape[0] < 1 or min(
      images.shape[1:3]) < 2:
    raise InputError(f"images: expected [T,H,W,3] RGB with T >= 1, found shape {images.shape}")
  if images.dtype == np.uint8:
    return images
  if not np.issubdtype(images.dtype, np.floating):
    raise InputError(f"images: dtype {images.dtype}; expected uint8 (0-255) or float in [0, 1]")
  lo, hi = float(np.min(images)), float(np.max(images))
  if not (np.isfinite(lo) and np.isfinite(hi)) or lo < -1e-3 or hi > 1.0 + 1e-3:
    raise InputError(f"images: float values in [{lo:.4g}, {hi:.4g}]; expected RGB in [0, 1] "
                     "(divide 0-255 values by 255, or pass uint8)")
  # The network reads 8-bit images (as clip folders hold them): quantised the same way.
  return np.round(np.clip(images, 0.0, 1.0) * 255.0).astype(np.uint8)


def _intrinsics(value: Any, num_frames: int, image_hw: tuple[int, int]) -> np.ndarray:
  K = _array(value, "K").astype(np.float64) if value is not None else None
  if K is None or K.shape not in ((3, 3), (num_frames, 3, 3)):
    raise InputError(f"K: expected [T,3,3] or [3,3] with T={num_frames}, found shape "
                     f"{None if K is None else K.shape}")
  K = np.ascontiguousarray(np.broadcast_to(K, (num_frames, 3, 3)))
  h, w = image_hw
  for i, k in enumerate(K):
    where = f"K[{i}]" if value is not None and np.ndim(value) == 3 else "K"
    if not np.all(np.isfinite(k)) or np.abs(k[2] - [0.0, 0.0, 1.0]).max() > 1e-6 or abs(
        k[1, 0]) > 1e-9:
      raise InputError(f"{where}: {k.tolist()} is not a pinhole matrix [[fx,s,cx],[0,fy,cy],"
                       "[0,0,1]]")
    if k[0, 0] <= 0 or k[1, 1] <= 0:
      raise InputError(f"{where}: focal lengths fx={k[0, 0]:.4g}, fy={k[1, 1]:.4g}; expected > 0")
    if k[0, 0] < 2.0 and k[1, 1] < 2.0:  # a field of view beyond ~170 degrees on any image
      raise InputError(f"{where}: fx={k[0, 0]:.4g}, fy={k[1, 1]:.4g} px: normalised by the image "
                       f"size? expected K in pixels of the {w}x{h} images")
    if not (0.0 <= k[0, 2] <= w and 0.0 <= k[1, 2] <= h):
      raise InputError(f"{where}: principal point ({k[0, 2]:.4g}, {k[1, 2]:.4g}) outside the "
                       f"{w}x{h} images; expected K in pixels of images (normalised or for "
                       "another image size?)")
  return K


def _lidar(value: Any, num_frames: int) -> list[np.ndarray]:
  if isinstance(value, np.ndarray) and value.dtype != object and value.ndim != 3:
    raise InputError(f"lidar: expected a list of T={num_frames} arrays [P,3|4] (one sweep per "
                     f"frame), found one array of shape {value.shape}")
  sweeps = list(value)
  if len(sweeps) != num_frames:
    raise InputError(f"lidar: {len(sweeps)} sweeps for T={num_frames} frames; expected one "
                     "[P,3|4] array per frame")
  out = []
  for i, sweep in enumerate(sweeps):
    points = _array(sweep, f"lidar[{i}]")
    if points.ndim != 2 or points.shape[1] not in (3, 4) or points.shape[0] == 0:
      raise InputError(f"lidar[{i}]: expected points [P,3|4] with P > 0 (x y z [intensity] in "
                       f"the LiDAR frame), found shape {points.shape}")
    points = points.astype(np.float32)
    if not np.all(np.isfinite(points[:, :3])):
      raise InputError(f"lidar[{i}]: non-finite coordinates")
    reach = float(np.median(np.linalg.norm(points[:, :3], axis=1)))
    if reach > MAX_LIDAR_RANGE_M:
      raise InputError(f"lidar[{i}]: median range {reach:.4g} from the sensor; expected metres "
                       "(millimetres?)")
    out.append(points)
  return out


def _checked_prompt_depth(value: Any, num_frames: int, image_hw: tuple[int, int]
                          ) -> np.ndarray:
  """`prompt_depth [T,H,W]` checked, as float32 metres (0 = no return)."""
  prompt = _array(value, "prompt_depth")
  if prompt.shape != (num_frames,) + tuple(image_hw):
    raise InputError(f"prompt_depth: expected [T,H,W] = {[num_frames, *image_hw]} (sparse "
                     f"metres in the images' pixels, 0 = no return), found shape {prompt.shape}")
  prompt = prompt.astype(np.float32)
  if not np.all(np.isfinite(prompt)) or np.any(prompt < 0):
    raise InputError("prompt_depth: expected finite values >= 0 (metres, 0 = no return)")
  if prompt.max(initial=0.0) > MAX_PROMPT_DEPTH_M:
    raise InputError(f"prompt_depth: values up to {prompt.max():.4g}; expected metres "
                     "(millimetres, or a uint16 PNG not divided by its depth scale?)")
  return prompt


class ArrayFrames:
  """A clip held in arrays, checked, as a `FrameSource` (`predict_clip`'s arguments)."""

  def __init__(self, images, K, world_T_cam, lidar=None, cam_T_lidar=None, prompt_depth=None):
    self.images = _images(images)
    num_frames = len(self.images)
    self.image_hw = tuple(int(v) for v in self.images.shape[1:3])
    self.K = _intrinsics(K, num_frames, self.image_hw)
    world_T_cam = _poses(world_T_cam, "world_T_cam", num_frames, allow_single=False)
    steps = np.linalg.norm(np.diff(world_T_cam[:, :3, 3], axis=0), axis=-1)
    if steps.size and float(np.median(steps)) > MAX_FRAME_STEP_M:
      raise InputError(f"world_T_cam: consecutive cameras {float(np.median(steps)):.4g} apart "
                       "(median); expected translations in metres (millimetres?)")
    self.cam_T_world = cameras.invert_pose(world_T_cam)
    if lidar is not None and prompt_depth is not None:
      raise InputError("lidar and prompt_depth: give one of them (a LiDAR sweep per frame, or "
                       "sparse depth already in the images' pixels)")
    self.lidar: list[np.ndarray] | None = None
    self.cam_T_lidar: np.ndarray | None = None
    if lidar is not None:
      if cam_T_lidar is None:
        raise InputError("cam_T_lidar: required with lidar (LiDAR-to-camera extrinsics [4,4] "
                         "or [T,4,4])")
      self.lidar = _lidar(lidar, num_frames)
      self.cam_T_lidar = _poses(cam_T_lidar, "cam_T_lidar", num_frames, allow_single=True)
    elif cam_T_lidar is not None:
      raise InputError("cam_T_lidar: given without lidar")
    self.prompt_depth: np.ndarray | None = None
    if prompt_depth is not None:
      # The clip folder's prompt/ images take the same path: build_sample resamples them with
      # the image's crop as their returns would project (transforms.crop_resize_sparse).
      self.prompt_depth = _checked_prompt_depth(prompt_depth, num_frames, self.image_hw)
    self.has_prompts = self.lidar is not None or self.prompt_depth is not None

  def __len__(self) -> int:
    return len(self.images)

  def poses(self) -> np.ndarray:
    return self.cam_T_world.copy()

  def frame(self, i: int) -> dict[str, Any]:
    out = {"image": self.images[i], "K": self.K[i].copy(),
           "cam_T_world": self.cam_T_world[i].copy()}
    if self.lidar is not None:
      out["lidar_points"] = self.lidar[i]
      out["cam_T_lidar"] = np.array(self.cam_T_lidar[i])
    if self.prompt_depth is not None:
      out["prompt_depth"] = self.prompt_depth[i]
    return out

  def frame_name(self, i: int) -> str:
    return f"frame {i}"


def data_parallel(predictor, devices: int | None, batch_size: int) -> tuple[Any, int, int | None]:
  """`(predictor, windows per call, device count)` of a run on `devices` local devices.

  A `DepthModel` runs each call's windows data parallel (`evaluate.DataParallelStep`) on N
  local devices: N = `devices`; None: the model's own setting (`config.eval.devices`,
  default 0); 0 (auto): every local device when `batch_size` is 1, else the most local
  devices that divide `batch_size`. With N > 1, `batch_size` 1 becomes N: one window per
  device and forward. Other predictors (numpy baselines) run as they are, device count None.
  """
  from drivemvs_jax import eval as evaluate  # pylint: disable=g-import-not-at-top
  batch_size = int(batch_size)
  if not isinstance(predictor, DepthModel):
    return predictor, batch_size, None
  requested = (predictor.devices if devices is None
               else evaluate.check_devices(devices, "devices", InputError))
  n = evaluate.resolve_devices(requested, None if batch_size == 1 else batch_size, "devices",
                               InputError)
  if n > 1 and batch_size == 1:
    batch_size = n
  return predictor.on_devices(n), batch_size, n


def predict_arrays(predictor, frames: FrameSource, config: ml_collections.ConfigDict | None = None,
                   *, stride: int = 0, combine: str = "mean", prompt_mode: str = "both",
                   beams: int = 0, lidar_beams: int = 64, batch_size: int = 1,
                   devices: int | None = None, return_sky: bool = False, progress: bool = False
                   ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
  """Depth `[T,H,W]` float32 metres of every frame of `frames` (and sky probability `[T,H,W]`
  with `return_sky`) from any predictor; `DepthModel.predict_clip` documents the options
  (`devices`: `data_parallel`)."""
  check_options(combine, prompt_mode, stride, batch_size)
  predictor, batch_size, _ = data_parallel(predictor, devices, batch_size)
  data_cfg = (config.data if config is not None and "data" in config
              else data_config_lib.default_data_config())
  plan = plan_windows(len(frames), frames.image_hw, data_cfg, stride)
  depth = np.zeros((len(frames),) + tuple(frames.image_hw), np.float32)
  sky = np.zeros_like(depth) if return_sky else None
  for i, frame_depth, frame_sky in run_windows(
      predictor, frames, data_cfg, plan, combine=combine, beams=beams, lidar_beams=lidar_beams,
      prompt_mode=prompt_mode, batch_size=batch_size, sky=return_sky, progress=progress):
    depth[i] = frame_depth
    if sky is not None:
      sky[i] = frame_sky
  return (depth, sky) if return_sky else depth


# ------------------------------------------------------------------------------------------
# The model
# ------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=8)
def _eval_step(model_json: str, eval_json: str):
  """(model, jitted eval step) of a model config: shared by every load of the same model, so a
  workdir and its export compile once per input shape."""
  from drivemvs_jax import eval as evaluate  # pylint: disable=g-import-not-at-top
  from drivemvs_jax.models import drivemvs  # pylint: disable=g-import-not-at-top
  model = drivemvs.build_model(ml_collections.ConfigDict(json.loads(model_json)))
  config = ml_collections.ConfigDict({"eval": json.loads(eval_json)})
  return model, evaluate.make_eval_step(model, config)


class DepthModel:
  """A loaded model: config, variables and a jitted forward (`load` builds it).

  Attributes:
    config: the experiment config (its `data` gives T, N, the input size and the range rules,
      its `eval` the in-graph range rule and refinement steps); `model_config` the model's.
    variables: {'params', 'batch_stats'} host arrays.
    name: the folder's name (`@step` when a step was asked for).
    path, step: where the variables came from (step None: the latest / the export's).
    devices: the local devices `predict` splits a batch over (0: auto; `config.eval.devices`;
      `on_devices(n)` is the same model on n).
  It is also an `evaluate.Predictor` (`predict(arrays)` on one batch of windows).
  """

  def __init__(self, model_config: ml_collections.ConfigDict, variables: Mapping[str, Any],
               config: ml_collections.ConfigDict, name: str = "model",
               path: os.PathLike | None = None, step: int | None = None):
    from drivemvs_jax import eval as evaluate  # pylint: disable=g-import-not-at-top
    self.model_config = model_config
    self.config = evaluate.with_defaults(config)
    self.variables = variables
    self.name = name
    self.path = path
    self.step = step
    self._model_json = json.dumps(json.loads(model_config.to_json()), sort_keys=True)
    self._eval = json.loads(self.config.eval.to_json())
    # Where the forward runs is not part of the program's config: every device count shares
    # one jitted step (one compilation per device count).
    self.devices = evaluate.check_devices(self._eval.pop("devices", 0), "eval.devices",
                                          InputError)
    # requested devices -> evaluate.DataParallelStep; shared with the `on_devices` views.
    self._runners: dict[int, Any] = {}

  @property
  def has_sky(self) -> bool:
    return bool(self.model_config.decoder.get("sky_heads", False))

  def _step(self):
    # One program with the sky heads' output too (the model computes them anyway): asking
    # for the sky probability compiles nothing new; only what is asked for is copied back.
    keys = ["depth"] + (["sky_prob"] if self.has_sky else [])
    return _eval_step(self._model_json, json.dumps(dict(self._eval, output_keys=keys),
                                                   sort_keys=True))[1]

  def predict(self, arrays: Mapping[str, np.ndarray], sky: bool = False
              ) -> dict[str, np.ndarray]:
    """The model on one batch (`batch.REQUIRED_KEYS`, `[B,T,V,...]`): `depth [B,T,h,w]`
    (`sky_prob [B,T,h,w]`, the finest sky head, with `sky`).

    A batch smaller than the largest seen is padded by repeating its last element, so the
    forward compiles once per batch size, and the outputs trimmed. The batch runs data
    parallel on `self.devices` local devices (0: the most that divide the first batch;
    `on_devices`, `evaluate.DataParallelStep`), padded to a multiple of their count.
    """
    import jax  # pylint: disable=g-import-not-at-top
    from drivemvs_jax import eval as evaluate  # pylint: disable=g-import-not-at-top
    if sky and not self.has_sky:
      raise InputError(f"return_sky: model {self.name!r} has no sky heads "
                       "(model.decoder.sky_heads=False)")
    inputs = {k: np.asarray(arrays[k]) for k in batch_lib.REQUIRED_KEYS}
    runner = self._runners.get(self.devices)
    if runner is None:
      runner = self._runners[self.devices] = evaluate.DataParallelStep(
          self._step(), self.devices, key="devices", error=InputError)
    outputs, b = runner(self.variables, inputs)
    out = {"depth": np.asarray(jax.device_get(outputs["depth"]))[:b]}
    if sky:
      out["sky_prob"] = np.asarray(jax.device_get(outputs["sky_prob"][0]))[:b]  # finest first
    return out

  def on_devices(self, devices: int) -> "DepthModel":
    """This model with its forward on `devices` local devices (0: auto, `predict`), sharing
    the variables and the compiled programs."""
    from drivemvs_jax import eval as evaluate  # pylint: disable=g-import-not-at-top
    view = copy.copy(self)
    view.devices = evaluate.check_devices(devices, "devices", InputError)
    return view

  def predict_clip(self, images, K, world_T_cam, lidar: Sequence[Any] | None = None,
                   cam_T_lidar=None, prompt_depth=None, *, prompt_mode: str = "both",
                   stride: int = 0, combine: str = "mean", beams: int = 0,
                   lidar_beams: int = 64, batch_size: int = 1, devices: int | None = None,
                   return_sky: bool = False, progress: bool = False
                   ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Metric depth of every frame of a clip (module docstring: windows, input fit, prompts).

    Args:
      images: `[T,H,W,3]` RGB, uint8 or float in [0, 1]; any H, W.
      K: `[T,3,3]` or `[3,3]` intrinsics in pixels of `images`.
      world_T_cam: `[T,4,4]` (or `[T,3,4]`) camera-to-world rigid poses, metres.
      lidar: optional list of T sweeps `[P,3|4]` (x y z [intensity], LiDAR frame, metres).
      cam_T_lidar: `[4,4]` or `[T,4,4]` LiDAR-to-camera extrinsics (with `lidar`).
      prompt_depth: optional `[T,H,W]` sparse depth in metres in the images' pixels (0 = no
        return), instead of `lidar`.
      prompt_mode: 'both', 'cur_only', 'src_only' or 'none' (which views keep their prompt).
      stride: frames between window starts (0: max(T_model // 2, 1)).
      combine: 'mean' (geometric mean over the windows holding a frame) or 'last'.
      beams, lidar_beams: keep `beams` of the sweep's `lidar_beams` beams (0 = all).
      batch_size: windows per forward call (a larger batch is faster on accelerators); with
        more than one device and batch_size 1, one window per device (batch_size = devices).
      devices: local devices each forward's windows are split over (data parallel; the depth
        equals the one-device depth to float32 rounding). None: `config.eval.devices`
        (default 0); 0: every local device when batch_size is 1, else the most that divide
        batch_size; N: N devices, each batch padded to a multiple of N.
      return_sky: also return the sky probability.
      progress: tqdm progress bar.

    Returns:
      depth `[T,H,W]` float32 metres at every pixel (0 outside the crop box under
      `data.eval_fit='crop'`), or `(depth, sky_prob)` with `return_sky` (sky probability
      `[T,H,W]` float32, likewise).
    """
    frames = ArrayFrames(images, K, world_T_cam, lidar, cam_T_lidar, prompt_depth)
    return predict_arrays(self, frames, self.config, stride=stride, combine=combine,
                          prompt_mode=prompt_mode, beams=beams, lidar_beams=lidar_beams,
                          batch_size=batch_size, devices=devices, return_sky=return_sky,
                          progress=progress)

  def __repr__(self) -> str:
    return (f"DepthModel({self.name!r}, path={str(self.path)!r}, step={self.step}, "
            f"image_hw={tuple(self.config.data.image_hw)})")


def load(path: str | os.PathLike, step: int | None = None,
         config: ml_collections.ConfigDict | None = None, *,
         model_config: ml_collections.ConfigDict | None = None) -> DepthModel:
  """A `DepthModel` from a training run's workdir (its latest checkpoint, or `step`) or an
  exported weights folder (`python -m drivemvs_jax.convert --kind export`).

  `config` (optional) sets the data and evaluation sections (input size, T, N, range rules);
  the model comes from the folder's `config.json` (as `eval.py` does), or is `model_config`
  when given (the folder's model with settings the weights do not fix changed, e.g.
  `dtype='bfloat16'`: what `predict --config.model.dtype=bfloat16` passes). The compute dtype
  is then `config.eval.dtype`'s (`evaluate.inference_model_config`): 'auto' (the default)
  runs bfloat16 on a GPU or TPU and the model's own dtype on CPU; 'float32' or 'bfloat16'
  forces one.
  """
  from drivemvs_jax import eval as evaluate  # pylint: disable=g-import-not-at-top
  from drivemvs_jax.convert import export  # pylint: disable=g-import-not-at-top
  from drivemvs_jax.train import checkpoint  # pylint: disable=g-import-not-at-top
  folder = paths.as_path(path)      # any epath: a run on gs://bucket/run loads too
  if not folder.is_dir():
    raise FileNotFoundError(f"load: {folder} is not a folder; expected a training run's workdir "
                            f"(config.json, checkpoints/) or an exported weights folder "
                            f"({export.WEIGHTS_FILE}, {export.CONFIG_FILE})")
  if not (folder / checkpoint.CONFIG_FILE).is_file() and config is None:
    raise FileNotFoundError(f"load: {folder}: no {checkpoint.CONFIG_FILE}; pass config= (a "
                            "config with the run's model section)")
  run_config = (checkpoint.read_config(folder) if (folder / checkpoint.CONFIG_FILE).is_file()
                else config)
  config = evaluate.with_defaults(config if config is not None else run_config)
  if model_config is None:
    model_config = evaluate.run_model_config(folder, config)
  try:
    model_config = evaluate.inference_model_config(model_config, config)
  except evaluate.EvalConfigError as e:
    raise InputError(str(e)) from None
  variables = evaluate.load_variables(folder, step)
  name = paths.display_name(path) + (f"@{step}" if step is not None else "")
  return DepthModel(model_config, variables, config, name, folder, step)


__all__ = ["ArrayFrames", "COMBINE_MODES", "DepthModel", "FrameSource", "InputError",
           "PROMPT_MODES", "WindowPlan", "data_parallel", "load", "plan_windows",
           "predict_arrays", "run_windows", "sliding_windows", "to_native"]
