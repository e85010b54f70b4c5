r"""`make_clip folder`: a folder of images (or a video), a pose file and intrinsics.

  python -m drivemvs_jax.data.make_clip folder --images DIR|VIDEO --poses FILE \
      --intrinsics FILE --out CLIP [--lidar DIR --cam_T_lidar FILE] [--prompt DIR] \
      [--depth DIR] [--pose_format kitti|tum] [--fps F] [--link copy|symlink|hardlink]

* `--images`: .png/.jpg/.jpeg files in natural filename order (frame_2 before frame_10), or a
  video file whose frames are decoded (OpenCV's FFmpeg backend) to images/NNNNNN.png.
* `--poses`: one line per frame, camera to world (`world_T_cam`; `--pose_direction
  cam_T_world` for the inverse), OpenCV camera axes (x right, y down, z forward), metres:
  KITTI odometry 3x4 rows (12 numbers) or, with `--pose_format tum`, `t tx ty tz qx qy qz qw`.
* `--intrinsics`: `fx fy cx cy` in pixels of the images, one line or one per frame.
* `--lidar`: one .npy (float32 [P,3|4]) or KITTI .bin per frame, same order; needs
  `--cam_T_lidar` (12 or 16 numbers row-major, LiDAR to camera).
* `--prompt` / `--depth`: uint16 PNGs per frame (metres x `--depth_scale`): sparse prompt
  depth already in the camera, and ground truth.
"""

from __future__ import annotations

import argparse
import pathlib
from typing import Any

import cv2
import numpy as np

from drivemvs_jax.data import clip_folder
from drivemvs_jax.data.make_clip import common

VIDEO_PROBE_HINT = "a folder of .png/.jpg images or a video file OpenCV can open"


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--images", required=True, metavar="DIR|VIDEO",
                      help="folder of .png/.jpg images (natural filename order) or a video file")
  parser.add_argument("--poses", required=True, metavar="FILE",
                      help="one pose per frame (see --pose_format, --pose_direction)")
  parser.add_argument("--intrinsics", required=True, metavar="FILE",
                      help="fx fy cx cy in pixels of the images: one line, or one per frame")
  parser.add_argument("--lidar", metavar="DIR",
                      help="one .npy (float32 [P,3|4]) or KITTI .bin sweep per frame")
  parser.add_argument("--cam_T_lidar", metavar="FILE",
                      help="LiDAR-to-camera transform, 12 (3x4) or 16 (4x4) numbers row-major")
  parser.add_argument("--prompt", metavar="DIR",
                      help="uint16 PNG sparse prompt depth per frame (metres x depth_scale), "
                      "already in the camera; used instead of LiDAR points for prompts")
  parser.add_argument("--depth", metavar="DIR",
                      help="uint16 PNG ground-truth depth per frame (metres x depth_scale)")
  parser.add_argument("--depth_scale", type=float, default=clip_folder.DEFAULT_DEPTH_SCALE,
                      help="PNG value per metre of --prompt and --depth (default 256)")
  parser.add_argument("--pose_format", choices=common.POSE_FORMATS, default="kitti",
                      help="kitti: 12 numbers (3x4 row-major) per line; tum: t tx ty tz qx qy "
                      "qz qw (default kitti)")
  parser.add_argument("--pose_direction", choices=common.POSE_DIRECTIONS,
                      default="world_T_cam",
                      help="what a pose line maps: camera to world (default; KITTI and TUM) or "
                      "world to camera")
  parser.add_argument("--fps", type=float, default=None,
                      help="frames per second (default: the video's, TUM timestamps', or 10)")
  parser.add_argument("--link", choices=common.LINK_MODES, default="copy",
                      help="how image/LiDAR/PNG files get into the clip (default copy; video "
                      "frames are always written)")


def _decode_video(video: pathlib.Path, out: pathlib.Path) -> tuple[list[pathlib.Path], float]:
  """Writes every frame of `video` to out/images/NNNNNN.png: (the files, the video's fps)."""
  capture = cv2.VideoCapture(str(video))
  if not capture.isOpened():
    raise common.MakeClipError(f"{video}: cannot be opened as a video (--images expects "
                               f"{VIDEO_PROBE_HINT})")
  fps = float(capture.get(cv2.CAP_PROP_FPS) or 0.0)
  files = []
  try:
    while True:
      ok, frame_bgr = capture.read()
      if not ok:
        break
      path = out / "images" / f"{len(files):06d}.png"
      if not cv2.imwrite(str(path), frame_bgr):
        raise OSError(f"{path}: cv2.imwrite failed")
      files.append(path)
  finally:
    capture.release()
  if not files:
    raise common.MakeClipError(f"{video}: no frames could be decoded (--images expects "
                               f"{VIDEO_PROBE_HINT})")
  return files, fps


def run(args: argparse.Namespace) -> clip_folder.ClipSequence:
  """Builds the clip of `make_clip folder` (arguments: `add_arguments`)."""
  images = pathlib.Path(args.images)
  if not images.exists():
    raise common.MakeClipError(f"{images}: missing (--images expects {VIDEO_PROBE_HINT})")
  if (args.lidar is None) != (args.cam_T_lidar is None):
    given, needed = ("--lidar", "--cam_T_lidar") if args.lidar else ("--cam_T_lidar", "--lidar")
    raise common.MakeClipError(f"{given} needs {needed} too (LiDAR sweeps and their "
                               "LiDAR-to-camera transform)")
  if not args.depth_scale > 0:
    raise common.MakeClipError(f"--depth_scale {args.depth_scale}: expected a positive number")
  # Everything cheap to check is read before the clip folder is touched.
  image_files = None
  if images.is_dir():
    image_files = common.list_frame_files(images, clip_folder.IMAGE_EXTENSIONS,
                                          "--images: the frames")
  world_T_cam, stamps = common.read_poses(pathlib.Path(args.poses), args.pose_format,
                                          args.pose_direction)
  cam_T_lidar = None
  lidar_files = prompt_files = depth_files = None
  if args.lidar:
    cam_T_lidar = common.read_rigid_file(pathlib.Path(args.cam_T_lidar),
                                         "cam_T_lidar: LiDAR to camera")
    lidar_files = common.list_frame_files(pathlib.Path(args.lidar), clip_folder.LIDAR_EXTENSIONS,
                                          "--lidar: one sweep per frame")
  if args.prompt:
    prompt_files = common.list_frame_files(pathlib.Path(args.prompt), (".png",),
                                           "--prompt: one uint16 PNG per frame")
  if args.depth:
    depth_files = common.list_frame_files(pathlib.Path(args.depth), (".png",),
                                          "--depth: one uint16 PNG per frame")

  def check_frames(num: int, frames_from: str, image_hw: tuple[int, int]) -> np.ndarray:
    """Checks every per-frame input against the frames; returns K [F,3,3]."""
    _check_counts(num, frames_from, args, world_T_cam, lidar_files, prompt_files, depth_files)
    K = common.read_intrinsics(pathlib.Path(args.intrinsics), num)
    if lidar_files is not None:
      common.check_lidar_files(lidar_files)
    for files, what in ((prompt_files, "prompt"), (depth_files, "depth")):
      if files is not None:
        common.check_depth_files(files, image_hw, args.depth_scale, what)
    return K

  video_fps = None
  if image_files is not None:
    image_hw = common.image_sizes(image_files)
    K = check_frames(len(image_files), f"{len(image_files)} images in {images}", image_hw)
    out = common.prepare_out_dir(pathlib.Path(args.out), args.overwrite)
    common.place_frames(image_files, out, "images", args.link)
  else:
    out = common.prepare_out_dir(pathlib.Path(args.out), args.overwrite)
    image_files, video_fps = _decode_video(images, out)
    image_hw = tuple(cv2.imread(str(image_files[0]), cv2.IMREAD_UNCHANGED).shape[:2])
    K = check_frames(len(image_files), f"{len(image_files)} frames of {images}", image_hw)
  for files, sub in ((lidar_files, "lidar"), (prompt_files, "prompt"), (depth_files, "depth")):
    if files is not None:
      common.place_frames(files, out, sub, args.link)
  fps = args.fps or video_fps or common.fps_from_timestamps(stamps) or 10.0
  metadata: dict[str, Any] = {
      "source": "drivemvs_jax.data.make_clip folder",
      "inputs": {k: str(pathlib.Path(v).resolve()) for k, v in (
          ("images", args.images), ("poses", args.poses), ("intrinsics", args.intrinsics),
          ("lidar", args.lidar), ("cam_T_lidar", args.cam_T_lidar), ("prompt", args.prompt),
          ("depth", args.depth)) if v},
      "pose_format": args.pose_format, "pose_direction": args.pose_direction}
  if stamps is not None:
    metadata["timestamps"] = [float(t) for t in stamps]
  return common.finish_clip(out, image_hw=image_hw, K=K, world_T_cam=world_T_cam,
                            cam_T_lidar=cam_T_lidar, fps=fps, depth_scale=args.depth_scale,
                            metadata=metadata)


def _check_counts(num: int, frames_from: str, args: argparse.Namespace, world_T_cam: np.ndarray,
                  lidar_files, prompt_files, depth_files) -> None:
  common.check_count(len(world_T_cam), num, pathlib.Path(args.poses), "poses", frames_from)
  for files, flag, what in ((lidar_files, args.lidar, "LiDAR files"),
                            (prompt_files, args.prompt, "prompt PNGs"),
                            (depth_files, args.depth, "depth PNGs")):
    if files is not None:
      common.check_count(len(files), num, pathlib.Path(flag), what, frames_from)
