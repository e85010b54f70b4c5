r"""`make_clip kitti_raw`: one KITTI raw drive (synced + rectified) as a clip folder.

  python -m drivemvs_jax.data.make_clip kitti_raw \
      --drive ROOT/2011_09_26/2011_09_26_drive_0001_sync --camera 2 --out CLIP \
      [--start I --end J] [--no_lidar] [--link copy|symlink|hardlink]

Reads the drive as the KITTI raw reader does (`drivemvs_jax.data.sources.kitti_raw`: its
calibration parser and oxts poses): the rectified colour camera 02 or 03 (image_02/ or
image_03/, K from P_rect_0c), its pose from the oxts packets (world = the first frame's IMU,
x east, y north, z up), and the velodyne sweeps (velodyne_points/*.bin, kept as KITTI .bin)
with cam_T_velo = shift(P_rect_0c) R_rect_00 velo_to_cam. The calibration files sit in the
drive's parent (the date folder). Frames are the drive's frame numbers START..END-1 (default
all).
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np

from drivemvs_jax.data import clip_folder
from drivemvs_jax.data.make_clip import common
from drivemvs_jax.data.sources import base
from drivemvs_jax.data.sources import kitti_raw as kitti_reader
from drivemvs_jax.geometry import cameras


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--drive", required=True, metavar="DIR",
                      help="the drive folder, ROOT/<date>/<date>_drive_XXXX_sync")
  parser.add_argument("--camera", type=int, choices=(2, 3), default=2,
                      help="rectified colour camera: 2 (left, default) or 3 (right)")
  parser.add_argument("--start", type=int, default=0, help="first frame number (default 0)")
  parser.add_argument("--end", type=int, default=None,
                      help="one past the last frame number (default: all)")
  parser.add_argument("--no_lidar", action="store_true", help="leave the velodyne sweeps out")
  parser.add_argument("--fps", type=float, default=10.0, help="frames per second (10)")
  parser.add_argument("--link", choices=common.LINK_MODES, default="copy",
                      help="how images and sweeps get into the clip (default copy)")


def _rigid_from_calib(path: pathlib.Path) -> np.ndarray:
  calib = kitti_reader.read_calib(path)
  if "R" not in calib or "T" not in calib or calib["R"].size != 9 or calib["T"].size != 3:
    raise common.MakeClipError(f"{path}: expected 'R:' (9 values) and 'T:' (3 values)")
  pose = cameras.pose_from_rt(calib["R"].reshape(3, 3), calib["T"])
  return common.check_rigid(pose, f"{path} (R, T)")


def camera_calibration(date_dir: pathlib.Path, camera: int) -> tuple[np.ndarray, np.ndarray,
                                                                     np.ndarray]:
  """(K [3,3], cam_T_velo [4,4], velo_T_imu [4,4]) of rectified camera `camera` (2 or 3).

  The rectified camera c is camera 0 rectified (R_rect_00), then shifted by
  K^-1 P_rect_0c[:, 3], so that P_rect_0c R_rect_00 velo_to_cam = K cam_T_velo[:3].
  """
  cam_path = date_dir / "calib_cam_to_cam.txt"
  if not cam_path.is_file():
    raise common.MakeClipError(f"{cam_path}: missing (KITTI raw calibration, in the drive's "
                               "date folder)")
  calib = kitti_reader.read_calib(cam_path)
  key = f"P_rect_{camera:02d}"
  for name, size in ((key, 12), ("R_rect_00", 9)):
    if calib.get(name) is None or calib[name].size != size:
      raise common.MakeClipError(f"{cam_path}: expected '{name}:' with {size} values")
  p_rect = calib[key].reshape(3, 4)
  K = base.check_intrinsics(p_rect[:, :3], f"{cam_path} {key}")
  rect = np.eye(4)
  rect[:3, :3] = calib["R_rect_00"].reshape(3, 3)
  shift = np.eye(4)
  shift[:3, 3] = np.linalg.solve(K, p_rect[:, 3])
  cam0_T_velo = _rigid_from_calib(date_dir / "calib_velo_to_cam.txt")
  velo_T_imu = _rigid_from_calib(date_dir / "calib_imu_to_velo.txt")
  return K, shift @ rect @ cam0_T_velo, velo_T_imu


def run(args: argparse.Namespace) -> clip_folder.ClipSequence:
  """Builds the clip of `make_clip kitti_raw` (arguments: `add_arguments`)."""
  drive = pathlib.Path(args.drive)
  if not drive.is_dir():
    raise common.MakeClipError(f"{drive}: missing folder (--drive expects "
                               "ROOT/<date>/<date>_drive_XXXX_sync)")
  image_dir = drive / f"image_{args.camera:02d}" / "data"
  images = {int(p.stem): p for p in common.list_frame_files(image_dir, (".png",),
                                                              "KITTI rectified images")
            if p.stem.isdigit()}
  end = max(images) + 1 if args.end is None else args.end
  frame_ids = [f for f in sorted(images) if args.start <= f < end]
  if not frame_ids:
    raise common.MakeClipError(f"{image_dir}: no frames numbered {args.start}..{end - 1} "
                               "(--start, --end)")
  K, cam_T_velo, velo_T_imu = camera_calibration(drive.parent, args.camera)

  oxts = []
  for f in frame_ids:
    path = drive / "oxts" / "data" / f"{f:010d}.txt"
    rows, _ = common.number_lines(path, range(6, 100),
                                  "oxts packet: lat lon alt roll pitch yaw ...")
    oxts.append(rows[0][:6])
  # World = the first kept frame's IMU, x east, y north, z up (the reader's Mercator rule).
  world_T_imu = kitti_reader.oxts_to_world_T_imu(np.stack(oxts))
  world_T_cam = world_T_imu @ cameras.invert_pose(cam_T_velo @ velo_T_imu)[None]

  image_files = [images[f] for f in frame_ids]
  image_hw = common.image_sizes(image_files)
  lidar_files = None
  if not args.no_lidar:
    lidar_files = []
    for f in frame_ids:
      path = drive / "velodyne_points" / "data" / f"{f:010d}.bin"
      if not path.is_file():
        raise common.MakeClipError(f"{path}: missing velodyne sweep of frame {f} (--no_lidar "
                                   "leaves the sweeps out)")
      lidar_files.append(path)
    common.check_lidar_files(lidar_files)

  out = common.prepare_out_dir(pathlib.Path(args.out), args.overwrite)
  common.place_frames(image_files, out, "images", args.link)
  if lidar_files is not None:
    common.place_frames(lidar_files, out, "lidar", args.link)
  metadata = {"source": "drivemvs_jax.data.make_clip kitti_raw",
              "drive": str(drive.resolve()), "camera": f"image_{args.camera:02d}",
              "frame_ids": frame_ids, "lidar": "velodyne HDL-64E, 64 beams",
              "world": "IMU of the first frame, x east, y north, z up (oxts)"}
  return common.finish_clip(out, image_hw=image_hw, K=K, world_T_cam=world_T_cam,
                            cam_T_lidar=None if lidar_files is None else cam_T_velo,
                            fps=args.fps, depth_scale=clip_folder.DEFAULT_DEPTH_SCALE,
                            metadata=metadata)
