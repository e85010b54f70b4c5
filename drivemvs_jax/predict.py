"""Predict metric depth on your own clip folder, with bounded memory however long the clip is.

    python -m drivemvs_jax.predict --workdir runs/tiny --clip my_clip/ --out out/
    python -m drivemvs_jax.predict --baseline densify_linear --clip my_clip/ --out out/ --video

`--workdir` is a training run (its latest checkpoint, or `--step`) or a weights folder exported
by `python -m drivemvs_jax.convert --kind export`. This command is a thin layer over the Python
API (`drivemvs_jax.api`): the windows, sources, prompts and combination are
`api.run_windows`'s, so `api.load(W).predict_clip(...)` on the clip's arrays gives the same
depth.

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
  from each view's own LiDAR sweep, depth range from the prompts). `--prompt_mode` keeps the
  prompts of every view (`both`), the reference only, the sources only or none; the range then
  comes from the kept prompts. `--batch_size` windows go through the model at once.
* `--devices N` splits each call's windows over N local devices (data parallel: the batch
  sharded along its batch axis, the weights replicated, one jitted program on all N; the depth
  equals the one-device run's to float32 rounding). By default (the config's `eval.devices`,
  0 = auto) every local device when `--batch_size` is 1 (which then becomes N: one window per
  device per call), else the most local devices that divide `--batch_size`; a batch is padded
  to a multiple of N. On a one-device machine nothing changes; `--devices 1` keeps one device.
  Baselines ignore it. `predict.json` records the `devices` and `batch_size` that ran.
* A frame that appears in several windows gets `combine='mean'`: the geometric mean of its
  predictions (mean in log depth, so scale errors average symmetrically), or `'last'`: the
  prediction of the latest window that holds it (the most future context). A frame is written
  as soon as no later window can contain it, so at most T frames of predictions are held;
  decoded frames live in an LRU cache of 2 T (N + 1) x batch_size entries.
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
  predict.json       what was run (predictor, windows, stride, combine, crop box, sizes,
                     batch_size and devices as run)

A bad folder, file or option is one line `python -m drivemvs_jax.predict: error: ...` naming
it, exit status 2.
"""

from __future__ import annotations

import argparse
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

from drivemvs_jax import api
from drivemvs_jax import cli
from drivemvs_jax import visualize
from drivemvs_jax.data import clip_folder
from drivemvs_jax.data import config as data_config_lib
from drivemvs_jax.data import prompt_modes
from drivemvs_jax.geometry import cameras

_log = logging.getLogger(__name__)

COMBINE_MODES = api.COMBINE_MODES
sliding_windows = api.sliding_windows
to_native = api.to_native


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


class _ClipFrames:
  """A clip folder as an `api.FrameSource`: images, K, poses, LiDAR and prompt images (never
  the GT)."""

  def __init__(self, seq: clip_folder.ClipSequence, clip_dir: str | os.PathLike):
    self.seq = seq
    self.clip_dir = clip_dir
    self.image_hw = tuple(seq.image_hw)
    self.has_prompts = seq.has_lidar or seq.has_prompt

  def __len__(self) -> int:
    return len(self.seq)

  def poses(self) -> np.ndarray:
    return self.seq.poses()

  def frame(self, i: int) -> dict[str, Any]:
    seq = self.seq
    out = {"image": seq.image(i), "K": seq.K[i].copy(), "cam_T_world": seq.cam_T_world[i].copy()}
    if seq.has_lidar:
      out["lidar_points"] = seq.lidar(i)
      out["cam_T_lidar"] = seq.cam_T_lidar.copy()
    if seq.has_prompt:
      out["prompt_depth"] = seq.prompt(i)
    return out

  def frame_name(self, i: int) -> str:
    return f"{self.clip_dir}#{i}"


def predict_clip(predictor, clip_dir: str | os.PathLike, out_dir: str | os.PathLike,
                 config: ml_collections.ConfigDict | None = None, *, stride: int = 0,
                 combine: str = "mean", beams: int = 0, lidar_beams: int = 64,
                 prompt_mode: str = "both", batch_size: int = 1, devices: int | None = None,
                 ply: bool = True, ply_stride: int = 2, ply_max_depth: float | None = None,
                 video: bool = False, max_frames: int = 0, progress: bool = True
                 ) -> dict[str, Any]:
  """Runs `predictor` over a clip folder in sliding windows and writes the outputs.

  The windows, sources, prompts, depth range and combination are `api.run_windows`'s, the
  same as `DepthModel.predict_clip` on the clip's arrays.

  Args:
    predictor: a `drivemvs_jax.evaluate.Predictor` (e.g. an `api.DepthModel`).
    clip_dir: the clip folder.
    out_dir: output folder (created; nothing is written elsewhere).
    config: experiment config; its `data` block gives T, N, the image size, tuple rules and
      the depth-range rule (defaults: `default_data_config()`).
    stride: first frames of consecutive windows are this far apart (0: max(T // 2, 1)).
    combine: 'mean' (geometric mean over windows) or 'last' (the latest window).
    beams: keep this many LiDAR beams (0 = all).
    lidar_beams: beams of the clip's LiDAR (for beam downsampling).
    prompt_mode: which views keep their LiDAR prompt ('both', 'cur_only', 'src_only', 'none').
    batch_size: windows per predictor call; with a model on more than one device, 1 becomes
      the device count (one window per device).
    devices: local devices a model's calls are split over (`api.data_parallel`; None: the
      model's `config.eval.devices`, default 0 = every local device when batch_size is 1,
      else the most that divide it); baselines ignore it.
    ply, ply_stride, ply_max_depth: point-cloud export, pixel subsampling, far cut.
    video: also write depth.mp4.
    max_frames: only the first max_frames frames (0 = all).
    progress: tqdm progress bar.

  Returns:
    The summary written to predict.json.
  """
  api.check_options(combine, prompt_mode, stride, batch_size)
  predictor, batch_size, num_devices = api.data_parallel(predictor, devices, batch_size)
  data_cfg = (config.data if config is not None and "data" in config
              else data_config_lib.default_data_config())
  seq = open_clip(clip_dir)
  frames = _ClipFrames(seq, clip_dir)
  num_frames = len(seq) if max_frames <= 0 else min(len(seq), int(max_frames))
  plan = api.plan_windows(num_frames, seq.image_hw, data_cfg, stride)
  writer = _Writer(pathlib.Path(out_dir), seq, ply, ply_stride, ply_max_depth, video)
  written = 0
  try:
    for index, depth, _ in api.run_windows(predictor, frames, data_cfg, plan, combine=combine,
                                           beams=beams, lidar_beams=lidar_beams,
                                           prompt_mode=prompt_mode, batch_size=batch_size,
                                           progress=progress):
      writer.write(index, depth)
      written += 1
  finally:
    writer.close()
  summary = {
      "clip": str(clip_dir), "predictor": getattr(predictor, "name", type(predictor).__name__),
      "frames": written, "window": plan.window, "stride": plan.stride,
      "windows": len(plan.starts), "combine": combine, "prompt_mode": prompt_mode,
      "num_sources": int(data_cfg.num_sources), "model_hw": list(plan.model_hw),
      "image_hw": list(seq.image_hw), "crop_box_xywh": list(plan.crop_box),
      "lidar": seq.has_lidar, "prompt_images": seq.has_prompt, "beams": int(beams),
      "batch_size": int(batch_size), "devices": num_devices,
      "depth_png_scale": visualize.KITTI_DEPTH_SCALE,
      "ply": ply, "ply_stride": ply_stride, "video": bool(video and writer.want_video),
  }
  (pathlib.Path(out_dir) / "predict.json").write_text(json.dumps(summary, indent=1))
  return summary


PROG = "python -m drivemvs_jax.predict"


def build_predictor(workdir: str | None, baseline: str | None, config_path: str | None = None,
                    step: int | None = None) -> tuple[Any, ml_collections.ConfigDict]:
  """(predictor, config) of the command line: `api.load(workdir, step)` (a training run or an
  exported weights folder; `--config` then sets the data and evaluation sections only) or a
  baseline under `--config` (default: the default data and evaluation config)."""
  from drivemvs_jax import evaluate  # pylint: disable=g-import-not-at-top
  config = evaluate.load_config_file(config_path) if config_path else None
  if workdir:
    model = api.load(workdir, step, config)
    return model, model.config
  config = evaluate.with_defaults(config)
  return evaluate.build_predictors(config, [], [baseline]).popitem()[1], config


def main(argv: Sequence[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
  parser.add_argument("--clip", required=True, help="clip folder (DESIGN §8)")
  parser.add_argument("--out", required=True, help="output folder")
  parser.add_argument("--workdir", help="training run (latest or --step checkpoint) or an "
                                        "exported weights folder (convert --kind export)")
  parser.add_argument("--config", help="config file[:arg] for the data and evaluation sections "
                                       "(default: WORKDIR/config.json)")
  parser.add_argument("--baseline", help="densify_nearest | densify_linear | constant")
  parser.add_argument("--step", type=int, default=None)
  parser.add_argument("--stride", type=int, default=0, help="window stride (0: T // 2)")
  parser.add_argument("--combine", choices=COMBINE_MODES, default="mean")
  parser.add_argument("--prompt_mode", choices=prompt_modes.PROMPT_MODES, default="both",
                      help="which views keep their LiDAR prompt")
  parser.add_argument("--batch_size", type=int, default=1,
                      help="windows per forward call (1 with several devices: one per device)")
  parser.add_argument("--devices", type=int, default=None,
                      help="local devices each call's windows are split over (default: the "
                           "config's eval.devices, 0 = every local device when --batch_size "
                           "is 1, else the most that divide it)")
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
  from drivemvs_jax import evaluate  # pylint: disable=g-import-not-at-top
  try:
    predictor, config = build_predictor(args.workdir, args.baseline, args.config, args.step)
    summary = predict_clip(predictor, args.clip, args.out, config, stride=args.stride,
                           combine=args.combine, beams=args.beams, lidar_beams=args.lidar_beams,
                           prompt_mode=args.prompt_mode, batch_size=args.batch_size,
                           devices=args.devices, ply=not args.no_ply, ply_stride=args.ply_stride,
                           ply_max_depth=args.ply_max_depth, video=args.video,
                           max_frames=args.max_frames, progress=not args.quiet)
  except (api.InputError, clip_folder.ClipFormatError, evaluate.EvalConfigError,
          FileNotFoundError) as e:
    # The user's folders, files and options (the messages name them): one line, status 2.
    cli.usage_error(PROG, e)
  print(f"wrote {summary['frames']} frames ({summary['windows']} windows of "
        f"{summary['window']}) to {args.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
