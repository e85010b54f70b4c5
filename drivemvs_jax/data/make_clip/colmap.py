r"""`make_clip colmap`: a COLMAP sparse model and its undistorted images as a clip folder.

  python -m drivemvs_jax.data.make_clip colmap --model dense/sparse --images dense/images \
      --out CLIP (--scale S | --lidar DIR --cam_T_lidar FILE) [--camera_id ID] \
      [--link copy|symlink|hardlink] [--fps F]

* `--model`: the text model (cameras.txt, images.txt, points3D.txt; the documented format,
  read directly) or the binary one (cameras.bin, ...; read with pycolmap, `pip install
  drivemvs_jax[colmap]`, or convert it: `colmap model_converter --input_path M --output_path M
  --output_type TXT`). Cameras must be pinhole (PINHOLE, SIMPLE_PINHOLE, or a distortion
  model whose coefficients are all 0): run `colmap image_undistorter` first and pass its
  sparse/ and images/.
* Frames: the registered images (of `--camera_id`, if given) in natural NAME order; each
  image's size must be its camera's WIDTH x HEIGHT.
* Poses: COLMAP's world-to-camera (QW QX QY QZ, TX TY TZ), OpenCV camera axes like ours.
  COLMAP's world has no scale: `--scale S` gives metres per model unit; with `--lidar` (one
  .npy/.bin sweep per frame, same order, and `--cam_T_lidar` in metres) and no `--scale`, S is
  the median over the model's 3D points of LiDAR depth / model depth at the pixel where an
  image observes the point (the sweep projected into that image), and the sweeps go into the
  clip.
"""

from __future__ import annotations

import argparse
import pathlib
import shutil
import sys
from typing import Any

import numpy as np

from drivemvs_jax.data import clip_folder
from drivemvs_jax.data.make_clip import common
from drivemvs_jax.geometry import cameras
from drivemvs_jax.geometry import lidar as lidar_lib

# Parameters of COLMAP's camera models (src/colmap/sensor/models.h): the pinhole part and the
# number of distortion coefficients after it.
_PINHOLE_MODELS = {
    "SIMPLE_PINHOLE": ("f cx cy", 0),
    "PINHOLE": ("fx fy cx cy", 0),
    "SIMPLE_RADIAL": ("f cx cy", 1),
    "RADIAL": ("f cx cy", 2),
    "OPENCV": ("fx fy cx cy", 4),
    "FULL_OPENCV": ("fx fy cx cy", 8),
}
MIN_SCALE_MATCHES = 10


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--model", required=True, metavar="DIR",
                      help="COLMAP sparse model folder (cameras/images/points3D .txt or .bin)")
  parser.add_argument("--images", required=True, metavar="DIR",
                      help="the (undistorted) images the model's NAMEs are relative to")
  parser.add_argument("--scale", type=float, default=None,
                      help="metres per model unit (default: from --lidar)")
  parser.add_argument("--lidar", metavar="DIR",
                      help="one .npy (float32 [P,3|4]) or KITTI .bin sweep per frame, NAME order")
  parser.add_argument("--cam_T_lidar", metavar="FILE",
                      help="LiDAR-to-camera transform in metres, 12 or 16 numbers row-major")
  parser.add_argument("--camera_id", type=int, default=None,
                      help="keep only the images of this COLMAP camera (multi-camera models)")
  parser.add_argument("--fps", type=float, default=10.0, help="frames per second (10)")
  parser.add_argument("--link", choices=common.LINK_MODES, default="copy",
                      help="how images and sweeps get into the clip (default copy)")


# ------------------------------------------------------------------------------------------
# The text model.
# ------------------------------------------------------------------------------------------


def _data_lines(path: pathlib.Path) -> list[tuple[int, str]]:
  """(line number, text) of the non-comment lines; images.txt's empty POINTS2D lines kept."""
  if not path.is_file():
    raise common.MakeClipError(f"{path}: missing (COLMAP text model)")
  return [(n, line.rstrip("\n")) for n, line in enumerate(path.read_text().splitlines(True), 1)
          if not line.startswith("#")]


def _numbers(text: str, where: str, what: str) -> list[float]:
  try:
    return [float(v) for v in text.split()]
  except ValueError as e:
    raise common.MakeClipError(f"{where}: not a number in {text[:80]!r} ({what})") from e


def read_cameras_txt(path: pathlib.Path) -> dict[int, dict[str, Any]]:
  """cameras.txt: `CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]` -> {id: {K [3,3], hw, where}}."""
  out = {}
  for line_no, text in _data_lines(path):
    if not text.strip():
      continue
    where = f"{path}:{line_no}"
    parts = text.split()
    if len(parts) < 4:
      raise common.MakeClipError(f"{where}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]")
    model = parts[1]
    if model not in _PINHOLE_MODELS:
      raise common.MakeClipError(
          f"{where}: camera model {model} is not a pinhole model; undistort the images first "
          f"(colmap image_undistorter) and pass its sparse/ and images/ (accepted: "
          f"{', '.join(_PINHOLE_MODELS)} with zero distortion)")
    names, num_distortion = _PINHOLE_MODELS[model]
    values = _numbers(" ".join(parts[2:]), where, "WIDTH HEIGHT PARAMS")
    width, height, params = int(values[0]), int(values[1]), values[2:]
    num_pinhole = len(names.split())
    if len(params) != num_pinhole + num_distortion:
      raise common.MakeClipError(f"{where}: {model} has {num_pinhole + num_distortion} "
                                 f"parameters ({names} + {num_distortion} distortion), found "
                                 f"{len(params)}")
    if any(v != 0.0 for v in params[num_pinhole:]):
      raise common.MakeClipError(
          f"{where}: camera {parts[0]} ({model}) has distortion {params[num_pinhole:]}; "
          "undistort the images first (colmap image_undistorter) and pass its sparse/ and "
          "images/")
    if num_pinhole == 3:
      f, cx, cy = params[:3]
      fx = fy = f
    else:
      fx, fy, cx, cy = params[:4]
    if fx <= 0 or fy <= 0:
      raise common.MakeClipError(f"{where}: focal lengths must be positive")
    out[int(parts[0])] = {"K": cameras.make_intrinsics(fx, fy, cx, cy, dtype=np.float64),
                          "hw": (height, width), "where": where}
  if not out:
    raise common.MakeClipError(f"{path}: no cameras")
  return out


def read_images_txt(path: pathlib.Path) -> list[dict[str, Any]]:
  """images.txt: per image two lines, `IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME` and
  `X Y POINT3D_ID ...` -> [{name, camera_id, cam_T_world [4,4] (model units), points2d [N,2],
  point_ids [N]}]."""
  lines = _data_lines(path)
  out = []
  i = 0
  while i < len(lines):
    line_no, text = lines[i]
    if not text.strip():
      i += 1
      continue
    where = f"{path}:{line_no}"
    parts = text.split(maxsplit=9)
    if len(parts) != 10:
      raise common.MakeClipError(f"{where}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID "
                                 f"NAME, found {text[:80]!r}")
    values = _numbers(" ".join(parts[1:9]), where, "QW QX QY QZ TX TY TZ CAMERA_ID")
    qw, qx, qy, qz = values[:4]
    q = np.array([qx, qy, qz, qw])
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > common.ROTATION_TOLERANCE:
      raise common.MakeClipError(f"{where}: quaternion QW QX QY QZ has norm {norm:.6g}; "
                                 "expected a unit quaternion")
    pose = cameras.pose_from_rt(common.quaternion_to_rotation(q / norm), np.array(values[4:7]))
    obs_text = lines[i + 1][1] if i + 1 < len(lines) else ""
    obs = _numbers(obs_text, f"{path}:{line_no + 1}", "X Y POINT3D_ID triples")
    if len(obs) % 3:
      raise common.MakeClipError(f"{path}:{line_no + 1}: expected X Y POINT3D_ID triples, "
                                 f"found {len(obs)} numbers")
    obs = np.asarray(obs, np.float64).reshape(-1, 3)
    out.append({"name": parts[9].strip(), "camera_id": int(values[7]), "cam_T_world": pose,
                "points2d": obs[:, :2], "point_ids": obs[:, 2].astype(np.int64),
                "where": where})
    i += 2
  if not out:
    raise common.MakeClipError(f"{path}: no images")
  return out


def read_points3d_txt(path: pathlib.Path) -> dict[int, np.ndarray]:
  """points3D.txt: `POINT3D_ID X Y Z R G B ERROR TRACK[]` -> {id: xyz [3]} (model units)."""
  out = {}
  for line_no, text in _data_lines(path):
    if not text.strip():
      continue
    values = _numbers(" ".join(text.split()[:4]), f"{path}:{line_no}", "POINT3D_ID X Y Z")
    if len(values) < 4:
      raise common.MakeClipError(f"{path}:{line_no}: expected POINT3D_ID X Y Z R G B ERROR "
                                 "TRACK[]")
    out[int(values[0])] = np.array(values[1:4])
  return out


def _text_model(model: pathlib.Path, out: pathlib.Path) -> tuple[pathlib.Path, bool]:
  """The folder holding the text model: `model` itself, or (binary model) a text copy written
  by pycolmap under `out` (removed after reading). Returns (folder, is_temporary)."""
  if (model / "cameras.txt").is_file():
    return model, False
  if not (model / "cameras.bin").is_file():
    raise common.MakeClipError(f"{model}: no COLMAP model (expected cameras.txt, images.txt, "
                               "points3D.txt or their .bin)")
  try:
    import pycolmap  # pylint: disable=g-import-not-at-top
  except ImportError as e:
    raise common.MakeClipError(
        f"{model}: a binary COLMAP model needs pycolmap (pip install drivemvs_jax[colmap]); or "
        f"convert it: colmap model_converter --input_path {model} --output_path {model} "
        "--output_type TXT") from e
  text_dir = out / ".colmap_text"
  text_dir.mkdir(parents=True, exist_ok=True)
  pycolmap.Reconstruction(str(model)).write_text(str(text_dir))
  return text_dir, True


# ------------------------------------------------------------------------------------------
# Scale from LiDAR.
# ------------------------------------------------------------------------------------------


def lidar_scale(images: list[dict[str, Any]], K: np.ndarray, image_hw: tuple[int, int],
                points3d: dict[int, np.ndarray], sweeps: list[np.ndarray],
                cam_T_lidar: np.ndarray) -> tuple[float, int, float]:
  """Metres per model unit from LiDAR: (median ratio, matches, relative MAD of the ratios).

  Per image, its sweep is projected into it (z-buffer, `lidar.lidar_to_prompt`); at the pixel
  of each observation (x, y) of a 3D point (COLMAP: pixel centres at +0.5, like ours) with a
  LiDAR return, ratio = LiDAR depth / the point's depth in the model's camera.
  """
  ratios = []
  for image, K_i, sweep in zip(images, K, sweeps):
    prompt = lidar_lib.lidar_to_prompt(sweep, cam_T_lidar, K_i, image_hw)
    for xy, pid in zip(image["points2d"], image["point_ids"]):
      if pid < 0 or pid not in points3d:
        continue
      col, row = int(np.floor(xy[0])), int(np.floor(xy[1]))
      if not (0 <= row < image_hw[0] and 0 <= col < image_hw[1]) or prompt[row, col] <= 0:
        continue
      pose = image["cam_T_world"]
      z_model = float(pose[2, :3] @ points3d[pid] + pose[2, 3])
      if z_model > 0:
        ratios.append(float(prompt[row, col]) / z_model)
  if len(ratios) < MIN_SCALE_MATCHES:
    raise common.MakeClipError(
        f"--lidar: only {len(ratios)} model points observed where a LiDAR return lands "
        f"(need {MIN_SCALE_MATCHES}) to find the scale; check --cam_T_lidar, or pass --scale")
  ratios = np.asarray(ratios)
  scale = float(np.median(ratios))
  return scale, len(ratios), float(np.median(np.abs(ratios - scale)) / scale)


# ------------------------------------------------------------------------------------------
# The importer.
# ------------------------------------------------------------------------------------------


def run(args: argparse.Namespace) -> clip_folder.ClipSequence:
  """Builds the clip of `make_clip colmap` (arguments: `add_arguments`)."""
  model = pathlib.Path(args.model)
  image_root = pathlib.Path(args.images)
  if not model.is_dir():
    raise common.MakeClipError(f"{model}: missing folder (--model: a COLMAP sparse model)")
  if not image_root.is_dir():
    raise common.MakeClipError(f"{image_root}: missing folder (--images: the undistorted "
                               "images)")
  if (args.lidar is None) != (args.cam_T_lidar is None):
    given, needed = ("--lidar", "--cam_T_lidar") if args.lidar else ("--cam_T_lidar", "--lidar")
    raise common.MakeClipError(f"{given} needs {needed} too")
  if args.scale is None and args.lidar is None:
    raise common.MakeClipError("COLMAP models have no metric scale: pass --scale (metres per "
                               "model unit) or --lidar with --cam_T_lidar to measure it")
  if args.scale is not None and not args.scale > 0:
    raise common.MakeClipError(f"--scale {args.scale}: expected a positive number")

  out = pathlib.Path(args.out)
  if out.is_dir() and any(out.iterdir()) and not args.overwrite:
    common.prepare_out_dir(out, False)  # raises the usual message
  text_dir, temporary = _text_model(model, out)
  try:
    cams = read_cameras_txt(text_dir / "cameras.txt")
    images = read_images_txt(text_dir / "images.txt")
    points3d = read_points3d_txt(text_dir / "points3D.txt")
  finally:
    if temporary:
      shutil.rmtree(text_dir)
  where_model = model if not temporary else f"{model} (binary, read with pycolmap)"
  if args.camera_id is not None:
    images = [im for im in images if im["camera_id"] == args.camera_id]
    if not images:
      raise common.MakeClipError(f"{where_model}: no images of --camera_id {args.camera_id} "
                                 f"(cameras: {sorted(cams)})")
  images.sort(key=lambda im: common.natural_key(im["name"]))
  for im in images:
    if im["camera_id"] not in cams:
      raise common.MakeClipError(f"{im['where']}: camera {im['camera_id']} is not in "
                                 "cameras.txt")
  image_files = [image_root / im["name"] for im in images]
  for path, im in zip(image_files, images):
    if not path.is_file():
      raise common.MakeClipError(f"{path}: missing (image {im['name']!r} of the model, under "
                                 "--images)")
  image_hw = common.image_sizes(image_files)
  for path, im in zip(image_files, images):
    cam_hw = cams[im["camera_id"]]["hw"]
    if tuple(cam_hw) != tuple(image_hw):
      raise common.MakeClipError(
          f"{path}: image size mismatch: {image_hw[0]}x{image_hw[1]} but its camera "
          f"({cams[im['camera_id']]['where']}) is {cam_hw[1]}x{cam_hw[0]} (WIDTH HEIGHT); pass "
          "the images the model was made from (undistorted)")
  K = np.stack([cams[im["camera_id"]]["K"] for im in images])

  cam_T_lidar = lidar_files = None
  scale = args.scale
  scale_note: dict[str, Any] = {"scale": scale, "scale_from": "--scale"}
  if args.lidar:
    cam_T_lidar = common.read_rigid_file(pathlib.Path(args.cam_T_lidar),
                                         "cam_T_lidar: LiDAR to camera, metres")
    lidar_files = common.list_frame_files(pathlib.Path(args.lidar),
                                          clip_folder.LIDAR_EXTENSIONS,
                                          "--lidar: one sweep per image, NAME order")
    common.check_count(len(lidar_files), len(images), pathlib.Path(args.lidar), "LiDAR files",
                       f"{len(images)} images in {where_model}")
    sweeps = [clip_folder.read_lidar_file(p) for p in lidar_files]
    if scale is None:
      scale, matches, spread = lidar_scale(images, K, image_hw, points3d, sweeps, cam_T_lidar)
      scale_note = {"scale": scale, "scale_from": "lidar", "scale_matches": matches,
                    "scale_relative_mad": spread}
      print(f"scale from LiDAR: {scale:.6g} m per model unit ({matches} points, relative "
            f"spread {spread:.2g})", file=sys.stderr)

  cam_T_world = np.stack([im["cam_T_world"] for im in images])
  cam_T_world[:, :3, 3] *= scale
  out = common.prepare_out_dir(out, args.overwrite)
  common.place_frames(image_files, out, "images", args.link)
  if lidar_files is not None:
    common.place_frames(lidar_files, out, "lidar", args.link)
  metadata = {"source": "drivemvs_jax.data.make_clip colmap", "model": str(model.resolve()),
              "images": str(image_root.resolve()), "names": [im["name"] for im in images],
              **scale_note}
  return common.finish_clip(out, image_hw=image_hw, K=K,
                            world_T_cam=cameras.invert_pose(cam_T_world),
                            cam_T_lidar=cam_T_lidar, fps=args.fps,
                            depth_scale=clip_folder.DEFAULT_DEPTH_SCALE, metadata=metadata)
