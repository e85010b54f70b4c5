"""Predict metric depth on your own clip folder, with bounded memory however long the clip is.

    python -m drivemvs_jax.predict --workdir runs/tiny --clip my_clip/ --out out/
    python -m drivemvs_jax.predict --baseline densify_linear --clip my_clip/ --out out/ --video

The clip is a clip folder (DESIGN §8; `drivemvs_jax.data.clip_folder.read_clip` validates it and
its errors name the offending file). LiDAR is optional: without `lidar/` every prompt is empty
(the model runs without prompts) and the depth range is the config's fixed range
(`data.depth_range.fixed`). Ground truth (`depth/`) is never read.

How it runs
-----------
* Sliding temporal windows of T = `data.frames_per_clip` consecutive frames, starting every
  `stride` frames (default T // 2, at least 1); a last window is added so the clip's last frame
  is covered. Each reference frame gets N = `data.num_sources` source frames by the data
  pipeline's pose-distance rule (`data/tuples.py`), and each window becomes one batch element
  through the pipeline's eval transforms (`data/transforms.build_sample`: centre crop to the
  model's aspect ratio, resize to `data.image_hw`, K changed with the image, prompts projected
  from each view's own LiDAR sweep, depth range from the prompts).
* A frame that appears in several windows gets `combine='mean'`: the geometric mean of its
  predictions (mean in log depth, so scale errors average symmetrically), or `'last'`: the
  prediction of the latest window that holds it (the most future context). A frame is written
  as soon as no later window can contain it, so at most T frames of predictions are held;
  decoded frames live in an LRU cache of 2 T (N + 1) entries.
* Depth is predicted at the model's input size and resized back with **nearest** (PyTorch's
  rule, as the metrics do) into the crop box in the clip's own image size; outside the box (when
  the aspect ratios differ) depth is 0 = invalid. The clip's own K then applies unchanged.

Outputs in `--out`, per frame `NNNNNN` (the clip's frame index)
---------------------------------------------------------------
  depth/NNNNNN.png   uint16, metres x 256 (KITTI convention), 0 = invalid
  depth/NNNNNN.npy   float32 [H,W] metres
  vis/NNNNNN.png     image | colourised depth (fixed inverse-depth scale 1-80 m)
  ply/NNNNNN.ply     binary little-endian point cloud in the clip's world frame (the frame of
                     poses.txt), coloured by the image, every `ply_stride`-th pixel per axis
  depth.mp4          with --video: the vis pictures at the clip's fps (cv2 'mp4v')
  predict.json       what was run (predictor, windows, stride, combine, crop box, sizes)
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import os
import pathlib
import sys
from typing import Any, Sequence

import cv2
import ml_collections
import numpy as np
import tqdm

from drivemvs_jax import batch as batch_lib
from drivemvs_jax import metrics as metrics_lib
from drivemvs_jax import visualize
from drivemvs_jax.data import clip_folder
from drivemvs_jax.data import config as data_config_lib
from drivemvs_jax.data import transforms
from drivemvs_jax.data import tuples
from drivemvs_jax.geometry import cameras

_log = logging.getLogger(__name__)

COMBINE_MODES = ("mean", "last")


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
  """Model-size depth `[h,w]` nearest-resized into crop `box` (x0, y0, w, h) of an image_hw map."""
  x0, y0, w, h = box
  out = np.zeros(tuple(image_hw), np.float32)
  out[y0:y0 + h, x0:x0 + w] = metrics_lib.nearest_resize(np.asarray(depth, np.float32), (h, w))
  return out


class _Writer:
  """Writes the per-frame outputs (and the optional video) of one clip."""

  def __init__(self, out_dir: pathlib.Path, seq: clip_folder.ClipSequence, ply: bool,
               ply_stride: int, ply_max_depth: float | None, video: bool):
    self.out = out_dir
    self.seq = seq
    self.ply = ply
    self.ply_stride = ply_stride
    self.ply_max_depth = ply_max_depth
    self.video = None
    self.video_path = out_dir / "depth.mp4"
    self.want_video = video
    for sub in ("depth", "vis") + (("ply",) if ply else ()):
      (out_dir / sub).mkdir(parents=True, exist_ok=True)

  def write(self, index: int, depth: np.ndarray) -> None:
    name = f"{index:06d}"
    visualize.write_depth_png(self.out / "depth" / f"{name}.png", depth)
    np.save(self.out / "depth" / f"{name}.npy", depth.astype(np.float32))
    image = self.seq.image(index)
    vis = np.concatenate([image, visualize.colourise_depth(depth)], axis=1)
    visualize.write_rgb(self.out / "vis" / f"{name}.png", vis)
    if self.ply:
      world_T_cam = cameras.invert_pose(np.asarray(self.seq.cam_T_world[index], np.float64))
      xyz, rgb = visualize.depth_to_points(depth, self.seq.K[index], world_T_cam, image,
                                           self.ply_stride, self.ply_max_depth)
      visualize.write_ply(self.out / "ply" / f"{name}.ply", xyz, rgb)
    if self.want_video:
      if self.video is None:
        fourcc = cv2.VideoWriter_fourcc(*"mp4v")
        self.video = cv2.VideoWriter(str(self.video_path), fourcc, float(self.seq.fps),
                                     (vis.shape[1], vis.shape[0]))
        if not self.video.isOpened():
          _log.warning("%s: cv2.VideoWriter cannot write mp4 here; no video", self.video_path)
          self.want_video = False
          self.video = None
          return
      self.video.write(cv2.cvtColor(vis, cv2.COLOR_RGB2BGR))

  def close(self) -> None:
    if self.video is not None:
      self.video.release()


def open_clip(clip_dir: str | os.PathLike) -> clip_folder.ClipSequence:
  """`read_clip` with the command's context added to its validation error."""
  try:
    return clip_folder.read_clip(clip_dir)
  except clip_folder.ClipFormatError as e:
    raise clip_folder.ClipFormatError(
        f"predict: {clip_dir} is not a valid clip folder (DESIGN §8 format): {e}") from e


def predict_clip(predictor, clip_dir: str | os.PathLike, out_dir: str | os.PathLike,
                 config: ml_collections.ConfigDict | None = None, *, stride: int = 0,
                 combine: str = "mean", beams: int = 0, lidar_beams: int = 64,
                 ply: bool = True, ply_stride: int = 2, ply_max_depth: float | None = None,
                 video: bool = False, max_frames: int = 0, progress: bool = True
                 ) -> dict[str, Any]:
  """Runs `predictor` over a clip folder in sliding windows and writes the outputs.

  Args:
    predictor: a `drivemvs_jax.evaluate.Predictor`.
    clip_dir: the clip folder.
    out_dir: output folder (created; nothing is written elsewhere).
    config: experiment config; its `data` block gives T, N, the image size, tuple rules and
      the depth-range rule (defaults: `default_data_config()`).
    stride: first frames of consecutive windows are this far apart (0: max(T // 2, 1)).
    combine: 'mean' (geometric mean over windows) or 'last' (the latest window).
    beams: keep this many LiDAR beams (0 = all).
    lidar_beams: beams of the clip's LiDAR (for beam downsampling).
    ply, ply_stride, ply_max_depth: point-cloud export, pixel subsampling, far cut.
    video: also write depth.mp4.
    max_frames: only the first max_frames frames (0 = all).
    progress: tqdm progress bar.

  Returns:
    The summary written to predict.json.
  """
  if combine not in COMBINE_MODES:
    raise ValueError(f"combine: expected one of {COMBINE_MODES}, found {combine!r}")
  data_cfg = (config.data if config is not None and "data" in config
              else data_config_lib.default_data_config())
  seq = open_clip(clip_dir)
  num_frames = len(seq) if max_frames <= 0 else min(len(seq), int(max_frames))
  window = min(int(data_cfg.frames_per_clip), num_frames)
  stride = int(stride) or max(window // 2, 1)
  starts = sliding_windows(num_frames, window, stride)
  out_hw = tuple(int(v) for v in data_cfg.image_hw)
  box = transforms.crop_box(seq.image_hw, out_hw, None)
  poses = np.asarray(seq.cam_T_world[:num_frames], np.float64)
  num_sources = int(data_cfg.num_sources)
  source_cfg = data_config_lib.source_config("clip", root=str(clip_dir), prompt="lidar",
                                             beams=int(beams), source_beams=int(lidar_beams))
  synth_cfg = transforms.synthesis_config(data_cfg.prompt_synthesis)
  cache: collections.OrderedDict[int, dict[str, Any]] = collections.OrderedDict()
  # Consecutive windows share most of their frames; a few windows' worth bounds the memory.
  cache_size = max(2 * window * (num_sources + 1), 8)
  sources: dict[int, tuple[np.ndarray, np.ndarray]] = {}

  def load(i: int) -> dict[str, Any]:
    if i in cache:
      cache.move_to_end(i)
      return cache[i]
    fr = {"image": seq.image(i), "K": seq.K[i].copy(), "cam_T_world": seq.cam_T_world[i].copy()}
    if seq.has_lidar:
      fr["lidar_points"] = seq.lidar(i)
      fr["cam_T_lidar"] = seq.cam_T_lidar.copy()
    cache[i] = fr
    while len(cache) > cache_size:
      cache.popitem(last=False)
    return fr

  writer = _Writer(pathlib.Path(out_dir), seq, ply, ply_stride, ply_max_depth, video)
  pending: dict[int, np.ndarray] = {}  # frame -> sum of log depth ('mean') or depth ('last')
  counts: dict[int, int] = {}
  written = 0
  try:
    for w, start in enumerate(tqdm.tqdm(starts, desc="windows", disable=not progress)):
      refs = list(range(start, start + window))
      for r in refs:
        if r not in sources:
          sources[r] = tuples.select_sources(poses, r, num_sources, data_cfg.tuples)
      for r in [r for r in sources if r < start]:
        del sources[r]
      ids = np.stack([np.concatenate([[r], sources[r][0]]) for r in refs])
      valid = np.stack([np.concatenate([[True], sources[r][1]]) for r in refs])
      frames = [[load(int(i)) for i in row] for row in ids]
      names = [[f"{clip_dir}#{int(i)}" for i in row] for row in ids]
      # build_sample projects prompts only into views marked valid; without LiDAR no view is
      # marked, so every prompt stays empty (and the depth range falls back to the fixed one).
      build_valid = valid if seq.has_lidar else np.zeros_like(valid)
      sample = transforms.build_sample(frames, build_valid, data_cfg, source_cfg,
                                       np.random.default_rng(0), False, int(lidar_beams), names,
                                       synth_cfg=synth_cfg)
      sample["view_valid"] = valid.astype(bool)
      arrays = {k: np.asarray(sample[k])[None] for k in batch_lib.REQUIRED_KEYS}
      batch_lib.validate_batch(arrays)
      out = predictor.predict(arrays)
      depth = np.asarray(out["depth"], np.float32)
      if depth.ndim != 4 or depth.shape[:2] != (1, window):
        raise ValueError(f"predictor {predictor.name!r}: depth expected [1,{window},h,w], "
                         f"found {depth.shape}")
      if not np.all(np.isfinite(depth)) or np.any(depth <= 0):
        raise FloatingPointError(f"predictor {predictor.name!r}: non-finite or non-positive "
                                 f"depth in window starting at frame {start}")
      for t, r in enumerate(refs):
        if combine == "mean":
          pending[r] = pending.get(r, 0.0) + np.log(depth[0, t].astype(np.float64))
          counts[r] = counts.get(r, 0) + 1
        else:  # the latest window wins; kept as is (no log round trip)
          pending[r], counts[r] = depth[0, t], 1
      next_start = starts[w + 1] if w + 1 < len(starts) else num_frames
      for r in sorted(k for k in pending if k < next_start):
        value, count = pending.pop(r), counts.pop(r)
        model_depth = (np.exp(value / count) if combine == "mean" else value).astype(np.float32)
        writer.write(r, to_native(model_depth, box, seq.image_hw))
        written += 1
  finally:
    writer.close()
  summary = {
      "clip": str(clip_dir), "predictor": getattr(predictor, "name", type(predictor).__name__),
      "frames": written, "window": window, "stride": stride, "windows": len(starts),
      "combine": combine, "num_sources": num_sources, "model_hw": list(out_hw),
      "image_hw": list(seq.image_hw), "crop_box_xywh": list(box), "lidar": seq.has_lidar,
      "beams": int(beams), "depth_png_scale": visualize.KITTI_DEPTH_SCALE,
      "ply": ply, "ply_stride": ply_stride, "video": bool(video and writer.want_video),
  }
  (pathlib.Path(out_dir) / "predict.json").write_text(json.dumps(summary, indent=1))
  return summary


def _load_config(config_path: str | None, workdir: str | None) -> ml_collections.ConfigDict:
  from drivemvs_jax import evaluate  # pylint: disable=g-import-not-at-top
  if config_path:
    return evaluate.with_defaults(evaluate.load_config_file(config_path))
  if workdir:
    from drivemvs_jax.train import checkpoint  # pylint: disable=g-import-not-at-top
    if not (pathlib.Path(workdir) / checkpoint.CONFIG_FILE).is_file():
      raise FileNotFoundError(f"--workdir {workdir}: no config.json; pass --config")
    return evaluate.with_defaults(checkpoint.read_config(workdir))
  return evaluate.with_defaults(None)


def main(argv: Sequence[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog="python -m drivemvs_jax.predict",
                                   description=__doc__.split("\n\n")[0])
  parser.add_argument("--clip", required=True, help="clip folder (DESIGN §8)")
  parser.add_argument("--out", required=True, help="output folder")
  parser.add_argument("--workdir", help="training run to load (latest or --step checkpoint)")
  parser.add_argument("--config", help="config file[:arg] (default: WORKDIR/config.json)")
  parser.add_argument("--baseline", help="densify_nearest | densify_linear | constant")
  parser.add_argument("--step", type=int, default=None)
  parser.add_argument("--stride", type=int, default=0, help="window stride (0: T // 2)")
  parser.add_argument("--combine", choices=COMBINE_MODES, default="mean")
  parser.add_argument("--beams", type=int, default=0, help="keep this many LiDAR beams")
  parser.add_argument("--lidar_beams", type=int, default=64, help="beams of the clip's LiDAR")
  parser.add_argument("--ply_stride", type=int, default=2)
  parser.add_argument("--ply_max_depth", type=float, default=None)
  parser.add_argument("--no_ply", action="store_true")
  parser.add_argument("--video", action="store_true", help="also write depth.mp4")
  parser.add_argument("--max_frames", type=int, default=0)
  parser.add_argument("--quiet", action="store_true")
  args = parser.parse_args(argv)
  if bool(args.workdir) == bool(args.baseline):
    parser.error("give exactly one of --workdir and --baseline")
  config = _load_config(args.config, args.workdir)
  from drivemvs_jax import evaluate  # pylint: disable=g-import-not-at-top
  predictor = evaluate.build_predictors(config, [args.workdir] if args.workdir else [],
                                        [args.baseline] if args.baseline else [],
                                        args.step).popitem()[1]
  summary = predict_clip(predictor, args.clip, args.out, config, stride=args.stride,
                         combine=args.combine, beams=args.beams, lidar_beams=args.lidar_beams,
                         ply=not args.no_ply, ply_stride=args.ply_stride,
                         ply_max_depth=args.ply_max_depth, video=args.video,
                         max_frames=args.max_frames, progress=not args.quiet)
  print(f"wrote {summary['frames']} frames ({summary['windows']} windows of "
        f"{summary['window']}) to {args.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
