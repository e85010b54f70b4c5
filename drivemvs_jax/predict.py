"""Predict metric depth on your own clip folder, with bounded memory however long the clip is.

    python -m drivemvs_jax.predict --workdir runs/tiny --clip my_clip/ --out out/
    python -m drivemvs_jax.predict --baseline densify_linear --clip my_clip/ --out out/ --video
    drivemvs-predict --workdir runs/tiny --clip my_clip/ --out out/ \
        --config.model.dtype=bfloat16 --config.data.image_hw='(96,128)'

`--workdir` is a training run (its latest checkpoint, or `--step`) or a weights folder exported
by `python -m drivemvs_jax.convert --kind export`. The config is its config.json (`--config
FILE[:arg]` replaces the data and evaluation sections; the model section is always the
folder's), and `--config.a.b=v` overrides any field of it (`build_config`), as train.py's
do. This command is a thin layer over the Python API (`drivemvs_jax.api`): the windows,
sources, prompts, input fit and combination are `api.run_windows`'s, so
`api.load(W).predict_clip(...)` on the clip's arrays gives the same depth.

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
  through the pipeline's eval transforms (`data/transforms.build_sample`: the whole frame
  resized to `data.image_hw`, K scaled with the image, prompts projected from each view's own
  LiDAR sweep, depth range from the prompts). `--prompt_mode` keeps the
  prompts of every view (`both`), the reference only, the sources only or none; the range then
  comes from the kept prompts. `--batch_size` windows go through the model at once.
* `--devices N` splits each call's windows over N local devices (data parallel: the batch
  sharded along its batch axis, the weights replicated, one jitted program on all N; the depth
  equals the one-device run's to float32 rounding). By default (the config's `eval.devices`,
  0 = auto) every local device when `--batch_size` is 1 (which then becomes N: one window per
  device per call), else the most local devices that divide `--batch_size`; a batch is padded
  to a multiple of N. On a one-device machine nothing changes; `--devices 1` keeps one device.
  Baselines ignore it. `predict.json` records the `devices` and `batch_size` that ran.
* The model computes in bfloat16 on a GPU or TPU and in its run's `model.dtype` on CPU
  (`eval.dtype='auto'`; `--config.eval.dtype=float32` or `bfloat16` forces one; the
  parameters stay float32); `predict.json` records it as `model_dtype`.
* A frame that appears in several windows gets `combine='mean'`: the geometric mean of its
  predictions (mean in log depth, so scale errors average symmetrically), or `'last'`: the
  prediction of the latest window that holds it (the most future context). A frame is written
  as soon as no later window can contain it, so at most T frames of predictions are held;
  decoded frames live in an LRU cache of 2 T (N + 1) x batch_size entries.
* Every pixel of every frame gets a depth, whatever the clip's aspect ratio. The frame becomes
  the model's input by `data.eval_fit` (`transforms.fit_box`): 'resize' (default) the whole
  frame, each axis scaled on its own, K alike; 'pad' centred in zero padding of the model's
  aspect, then resized; 'crop' (`--config.data.eval_fit=crop`, MVSAnywhere's protocol) the
  largest centred crop of the model's aspect, depth 0 = invalid outside it (a 1242x375 frame
  at 4:3 keeps 500 columns). Depth is predicted at the model's input size and resized back with
  **nearest** (PyTorch's rule, as the metrics do) onto that box in the clip's own image size,
  so the clip's own K applies unchanged.

Outputs in `--out`, per frame `NNNNNN` (the clip's frame index), then per clip
-------------------------------------------------------------------------------
  depth/NNNNNN.png   uint16, metres x 256 (KITTI convention), 0 = invalid
  depth/NNNNNN.npy   float32 [H,W] metres
  vis/NNNNNN.png     image | colourised depth (fixed inverse-depth scale 1-80 m)
  ply/NNNNNN.ply     binary little-endian point cloud in the clip's world frame (the frame of
                     poses.txt), coloured by the image, every `ply_stride`-th pixel per axis,
                     depth <= `ply_max_depth`
  depth.npz          the whole clip (np.load): `depth` [T,H,W] float32 metres (0 = invalid),
                     `sky_prob` [T,H,W] float32 (a model with sky heads only), `frame_index`
                     [T] int64, `K` [T,3,3] and `world_T_cam` [T,4,4] float64 (the clip's own,
                     which the depth uses); memory-mapped while it is written
  points_world.ply   every frame's points of ply/ fused on a world-aligned voxel grid of
                     `fuse_voxel` metres (`visualize.VoxelCloud`: one point per occupied
                     voxel, the mean position and colour of its points; 0 or --no_ply: none)
  depth.mp4          with --video: the vis pictures at the clip's fps, H.264 when
                     imageio-ffmpeg is installed (the [video] extra), else OpenCV's 'mp4v'
                     with a warning
  predict.json       what was run (predictor, windows, stride, combine, sizes, `eval_fit` and
                     its box `crop_box_xywh` in the clip's pixels, batch_size and devices as
                     run, model_dtype, fuse_voxel and fused_points, the npz keys, video_codec)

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
import zipfile
from typing import Any, Sequence

import ml_collections
import numpy as np
import tqdm

from drivemvs_jax import api
from drivemvs_jax import cli
from drivemvs_jax import paths
from drivemvs_jax import visualize
from drivemvs_jax.data import clip_folder
from drivemvs_jax.data import config as data_config_lib
from drivemvs_jax.data import prompt_modes
from drivemvs_jax.geometry import cameras

_log = logging.getLogger(__name__)

NPZ_FILE = "depth.npz"
FUSED_PLY_FILE = "points_world.ply"
VIDEO_FILE = "depth.mp4"
DEFAULT_FUSE_VOXEL = 0.2  # metres

COMBINE_MODES = api.COMBINE_MODES
sliding_windows = api.sliding_windows
to_native = api.to_native


class _Writer:
  """Writes the outputs of one clip: per frame as it comes, per clip at `finish`.

  The clip-level arrays stay out of host memory however long the clip is: depth (and sky)
  go into memory-mapped `.npy` files in `out_dir` that `finish` stores into depth.npz, and
  the fused cloud keeps one point per occupied voxel (`visualize.VoxelCloud`).
  """

  def __init__(self, out_dir: pathlib.Path, seq: clip_folder.ClipSequence, num_frames: int,
               ply: bool, ply_stride: int, ply_max_depth: float | None, fuse_voxel: float,
               video: bool, sky: bool):
    self.out = out_dir
    self.seq = seq
    self.num_frames = num_frames
    self.ply = ply
    self.ply_stride = ply_stride
    self.ply_max_depth = ply_max_depth
    self.fused = visualize.VoxelCloud(fuse_voxel) if ply and fuse_voxel > 0 else None
    self.video = visualize.VideoWriter(out_dir / VIDEO_FILE, seq.fps) if video else None
    for sub in ("depth", "vis") + (("ply",) if ply else ()):
      (out_dir / sub).mkdir(parents=True, exist_ok=True)
    frames_hw = (num_frames,) + tuple(seq.image_hw)
    self.arrays = {"depth": self._memmap("depth", frames_hw)}
    if sky:
      self.arrays["sky_prob"] = self._memmap("sky_prob", frames_hw)

  def _memmap(self, key: str, shape: tuple[int, ...]) -> np.memmap:
    return np.lib.format.open_memmap(self.out / f".{key}.tmp.npy", mode="w+",
                                     dtype=np.float32, shape=shape)

  def write(self, index: int, depth: np.ndarray, sky: np.ndarray | None) -> None:
    name = f"{index:06d}"
    visualize.write_depth_png(self.out / "depth" / f"{name}.png", depth)
    np.save(self.out / "depth" / f"{name}.npy", depth.astype(np.float32))
    self.arrays["depth"][index] = depth
    if "sky_prob" in self.arrays:
      self.arrays["sky_prob"][index] = sky
    image = self.seq.image(index)
    vis = np.concatenate([image, visualize.colourise_depth(depth)], axis=1)
    visualize.write_rgb(self.out / "vis" / f"{name}.png", vis)
    if self.ply:
      xyz, rgb = visualize.depth_to_points(depth, self.seq.K[index], self.world_T_cam(index),
                                           image, self.ply_stride, self.ply_max_depth,
                                           dtype=np.float64)
      visualize.write_ply(self.out / "ply" / f"{name}.ply", xyz, rgb)
      if self.fused is not None:
        try:
          self.fused.add(xyz, rgb)
        except ValueError as e:  # the clip spans more voxels than the grid indexes
          raise api.InputError(f"--fuse_voxel {self.fused.voxel}: frame {index}: {e}") from e
    if self.video is not None:
      self.video.write(vis)

  def world_T_cam(self, index: int) -> np.ndarray:
    return cameras.invert_pose(np.asarray(self.seq.cam_T_world[index], np.float64))

  def finish(self) -> None:
    """Writes depth.npz (and points_world.ply) once every frame is written."""
    if self.video is not None:
      self.video.close()
    frames = np.arange(self.num_frames)
    small = {"frame_index": frames, "K": np.asarray(self.seq.K, np.float64)[frames],
             "world_T_cam": np.stack([self.world_T_cam(i) for i in frames])}
    # np.savez's layout (one .npy member per key, stored), the big members copied from their
    # memory-mapped files in chunks rather than through host memory.
    with zipfile.ZipFile(self.out / NPZ_FILE, "w", zipfile.ZIP_STORED, allowZip64=True) as npz:
      for key, array in self.arrays.items():
        array.flush()
        npz.write(array.filename, f"{key}.npy")
      for key, value in small.items():
        with npz.open(f"{key}.npy", "w") as member:
          np.lib.format.write_array(member, value)
    if self.fused is not None:
      visualize.write_ply(self.out / FUSED_PLY_FILE, *self.fused.points())

  def close(self) -> None:
    """Releases the video and removes the memory-mapped temporaries (also after a failure)."""
    if self.video is not None:
      self.video.close()
    files = [pathlib.Path(array.filename) for array in self.arrays.values()]
    self.arrays = {}
    for path in files:
      path.unlink(missing_ok=True)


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
                 fuse_voxel: float = DEFAULT_FUSE_VOXEL, video: bool = False,
                 max_frames: int = 0, progress: bool = True) -> dict[str, Any]:
  """Runs `predictor` over a clip folder in sliding windows and writes the outputs.

  The windows, sources, prompts, depth range and combination are `api.run_windows`'s, the
  same as `DepthModel.predict_clip` on the clip's arrays.

  Args:
    predictor: a `drivemvs_jax.eval.Predictor` (e.g. an `api.DepthModel`).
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
    fuse_voxel: voxel size (metres) of the fused cloud points_world.ply (0: none; needs ply).
    video: also write depth.mp4 (H.264 with imageio-ffmpeg installed, else mp4v).
    max_frames: only the first max_frames frames (0 = all).
    progress: tqdm progress bar.

  Returns:
    The summary written to predict.json.
  """
  api.check_options(combine, prompt_mode, stride, batch_size)
  if not fuse_voxel >= 0:
    raise api.InputError(f"fuse_voxel={fuse_voxel}: expected a voxel size >= 0 metres "
                         "(0: no fused point cloud)")
  predictor, batch_size, num_devices = api.data_parallel(predictor, devices, batch_size)
  data_cfg = (config.data if config is not None and "data" in config
              else data_config_lib.default_data_config())
  seq = open_clip(clip_dir)
  frames = _ClipFrames(seq, clip_dir)
  num_frames = len(seq) if max_frames <= 0 else min(len(seq), int(max_frames))
  plan = api.plan_windows(num_frames, seq.image_hw, data_cfg, stride)
  # A model with sky heads computes the sky probability in the same forward: into depth.npz.
  sky = isinstance(predictor, api.DepthModel) and predictor.has_sky
  writer = _Writer(pathlib.Path(out_dir), seq, num_frames, ply, ply_stride, ply_max_depth,
                   fuse_voxel, video, sky)
  written = 0
  try:
    for index, depth, sky_prob in api.run_windows(
        predictor, frames, data_cfg, plan, combine=combine, beams=beams,
        lidar_beams=lidar_beams, prompt_mode=prompt_mode, batch_size=batch_size, sky=sky,
        progress=progress):
      writer.write(index, depth, sky_prob)
      written += 1
    writer.finish()
  finally:
    writer.close()
  summary = {
      "clip": str(clip_dir), "predictor": getattr(predictor, "name", type(predictor).__name__),
      "frames": written, "window": plan.window, "stride": plan.stride,
      "windows": len(plan.starts), "combine": combine, "prompt_mode": prompt_mode,
      "num_sources": int(data_cfg.num_sources), "model_hw": list(plan.model_hw),
      "image_hw": list(seq.image_hw), "eval_fit": plan.fit,
      "crop_box_xywh": list(plan.crop_box),
      "lidar": seq.has_lidar, "prompt_images": seq.has_prompt, "beams": int(beams),
      "batch_size": int(batch_size), "devices": num_devices,
      "depth_png_scale": visualize.KITTI_DEPTH_SCALE,
      "ply": ply, "ply_stride": ply_stride, "ply_max_depth": ply_max_depth,
      "fuse_voxel": float(fuse_voxel) if writer.fused is not None else 0.0,
      "fused_points": len(writer.fused) if writer.fused is not None else 0,
      "model_dtype": (predictor.model_config.dtype if isinstance(predictor, api.DepthModel)
                      else None),
      "npz": NPZ_FILE, "npz_keys": sorted(["frame_index", "K", "world_T_cam", "depth"]
                                          + (["sky_prob"] if sky else [])),
      "video": bool(video and writer.video.codec is not None),
      "video_codec": writer.video.codec if video else None,
  }
  (pathlib.Path(out_dir) / "predict.json").write_text(json.dumps(summary, indent=1))
  return summary


PROG = "python -m drivemvs_jax.predict"


def build_config(workdir: str | None, config_path: str | None = None,
                 overrides: Sequence[str] = (), prog: str = PROG
                 ) -> ml_collections.ConfigDict | None:
  """The config `predict` runs with, `--config.a.b=v` overrides applied last
  (`cli.apply_overrides`: typed as the field, one line for a field that does not exist).

  With `workdir`: its config.json (the run's or the export's), the data and evaluation
  sections replaced by `--config`'s when given; the model section is always the folder's, so
  `--config.model.dtype=bfloat16` changes what the weights run in and
  `--config.data.image_hw='(96,128)'` the input size. None when the folder has no config.json
  and no `--config` is given (`api.load` then says what the folder lacks). Without `workdir`
  (a baseline): `--config` or the default data and evaluation sections.
  """
  from drivemvs_jax import eval as evaluate  # pylint: disable=g-import-not-at-top
  from drivemvs_jax.train import checkpoint  # pylint: disable=g-import-not-at-top
  file_config = cli.load_config_file(config_path) if config_path else None
  run_config = None
  if workdir and (paths.as_path(workdir) / checkpoint.CONFIG_FILE).is_file():
    run_config = cli.json_config(checkpoint.read_config(workdir))
  if workdir and file_config is None and run_config is None:
    return None
  config = evaluate.with_defaults(file_config if file_config is not None else run_config)
  with config.unlocked():
    if run_config is not None and "model" in run_config:
      config.model = run_config.model
  return cli.apply_overrides(config, overrides, prog)


def build_predictor(workdir: str | None, baseline: str | None, config_path: str | None = None,
                    step: int | None = None, overrides: Sequence[str] = (), prog: str = PROG
                    ) -> tuple[Any, ml_collections.ConfigDict]:
  """(predictor, config) of the command line: `api.load(workdir, step)` (a training run or an
  exported weights folder) or a baseline, under `build_config`'s config."""
  from drivemvs_jax import eval as evaluate  # pylint: disable=g-import-not-at-top
  config = build_config(workdir, config_path, overrides, prog)
  if workdir:
    model_config = config.get("model") if config is not None else None
    model = api.load(workdir, step, config, model_config=model_config)
    return model, model.config
  return evaluate.build_predictors(config, [], [baseline]).popitem()[1], config


def main(argv: Sequence[str] | None = None) -> int:
  prog = cli.prog_name(PROG)
  overrides, argv = cli.split_overrides(sys.argv[1:] if argv is None else list(argv))
  parser = argparse.ArgumentParser(
      prog=prog, description=__doc__.split("\n\n")[0],
      epilog="--config.a.b=v overrides any field of the config (the workdir's config.json, or "
             "--config), e.g. --config.model.dtype=bfloat16 "
             "--config.data.image_hw='(96,128)'")
  parser.add_argument("--clip", required=True, help="clip folder (DESIGN §8)")
  parser.add_argument("--out", required=True, help="output folder")
  parser.add_argument("--workdir", help="training run (latest or --step checkpoint) or an "
                                        "exported weights folder (convert --kind export)")
  parser.add_argument("--config", help="config file[:arg] for the data and evaluation sections "
                                       "(default: WORKDIR/config.json; the model is always the "
                                       "workdir's)")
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
  parser.add_argument("--fuse_voxel", type=float, default=DEFAULT_FUSE_VOXEL,
                      help="voxel size in metres of the fused cloud points_world.ply (0: none)")
  parser.add_argument("--no_ply", action="store_true",
                      help="no point clouds (per frame or fused)")
  parser.add_argument("--video", action="store_true",
                      help="also write depth.mp4 (H.264 with the [video] extra, else mp4v)")
  parser.add_argument("--max_frames", type=int, default=0)
  parser.add_argument("--quiet", action="store_true")
  args = parser.parse_args(argv)
  if bool(args.workdir) == bool(args.baseline):
    parser.error("give exactly one of --workdir and --baseline")
  from drivemvs_jax import eval as evaluate  # pylint: disable=g-import-not-at-top
  try:
    predictor, config = build_predictor(args.workdir, args.baseline, args.config, args.step,
                                        overrides, prog)
    summary = predict_clip(predictor, args.clip, args.out, config, stride=args.stride,
                           combine=args.combine, beams=args.beams, lidar_beams=args.lidar_beams,
                           prompt_mode=args.prompt_mode, batch_size=args.batch_size,
                           devices=args.devices, ply=not args.no_ply, ply_stride=args.ply_stride,
                           ply_max_depth=args.ply_max_depth, fuse_voxel=args.fuse_voxel,
                           video=args.video,
                           max_frames=args.max_frames, progress=not args.quiet)
  except (api.InputError, clip_folder.ClipFormatError, evaluate.EvalConfigError,
          cli.ConfigFileError, FileNotFoundError) as e:
    # The user's folders, files and options (the messages name them): one line, status 2.
    cli.usage_error(prog, e)
  print(f"wrote {summary['frames']} frames ({summary['windows']} windows of "
        f"{summary['window']}) to {args.out}")
  return 0


def run() -> None:
  """The `drivemvs-predict` console script."""
  sys.exit(main())


if __name__ == "__main__":
  run()
