r"""`make_clip nuscenes`: one scene of a nuScenes-format dataset as a clip folder.

  python -m drivemvs_jax.data.make_clip nuscenes --dataroot /data/nuscenes \
      --version v1.0-mini --scene scene-0061 --out CLIP [--camera CAM_FRONT] [--sweeps] \
      [--lidar_channel LIDAR_TOP] [--no_lidar] [--link copy|symlink|hardlink]

Reads the JSON tables of DATAROOT/VERSION/ directly (scene, sample, sample_data,
calibrated_sensor, ego_pose, sensor; the layout the nuScenes devkit documents; the devkit
itself is not needed, and its numpy<2 pin rules it out here):

* frames: the camera's key frames of the scene (2 Hz), or with `--sweeps` every image the
  camera took between the scene's first and last key frame (12 Hz); images linked or copied;
* K: the camera's calibrated `camera_intrinsic`; poses: world_T_cam = global_T_ego(t_cam)
  ego_T_cam, in nuScenes' global (map) frame; rotations are w x y z quaternions;
* LiDAR: per frame the sweep of `--lidar_channel` nearest in time (the key frame's own for
  key frames), its .pcd.bin (float32 x y z intensity ring) moved for the ego motion between
  the LiDAR's and the camera's timestamps: points are stored (x y z intensity, .npy) in the
  LiDAR's frame mounted on the ego at the camera's time, so one cam_T_lidar = cam_T_ego
  ego_T_lidar holds for every frame (LIDAR_TOP: a 32-beam sensor, x right, y forward, z up).
"""

from __future__ import annotations

import argparse
import bisect
import json
import pathlib
from typing import Any

import numpy as np

from drivemvs_jax.data import clip_folder
from drivemvs_jax.data.make_clip import common
from drivemvs_jax.geometry import cameras

TABLES = ("scene", "sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor")


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--dataroot", required=True, metavar="DIR",
                      help="the dataset root (holds samples/, sweeps/ and VERSION/)")
  parser.add_argument("--version", default="v1.0-trainval",
                      help="the folder of JSON tables under --dataroot (default v1.0-trainval)")
  parser.add_argument("--scene", required=True, help="scene name (scene-0061) or token")
  parser.add_argument("--camera", default="CAM_FRONT", help="camera channel (CAM_FRONT)")
  parser.add_argument("--lidar_channel", default="LIDAR_TOP", help="LiDAR channel (LIDAR_TOP)")
  parser.add_argument("--sweeps", action="store_true",
                      help="every camera image (12 Hz), not only the key frames (2 Hz)")
  parser.add_argument("--no_lidar", action="store_true", help="leave the LiDAR sweeps out")
  parser.add_argument("--link", choices=common.LINK_MODES, default="copy",
                      help="how images get into the clip (default copy; sweeps are written)")


def _load_tables(table_dir: pathlib.Path) -> dict[str, dict[str, dict[str, Any]]]:
  """{table: {token: record}} of the tables this importer reads."""
  if not table_dir.is_dir():
    raise common.MakeClipError(f"{table_dir}: missing folder (--dataroot/--version: the JSON "
                               "tables)")
  tables = {}
  for name in TABLES:
    path = table_dir / f"{name}.json"
    if not path.is_file():
      raise common.MakeClipError(f"{path}: missing (nuScenes table {name})")
    try:
      records = json.loads(path.read_text())
    except json.JSONDecodeError as e:
      raise common.MakeClipError(f"{path}: invalid JSON ({e})") from e
    if not isinstance(records, list) or not all(isinstance(r, dict) and "token" in r
                                                for r in records):
      raise common.MakeClipError(f"{path}: expected a JSON list of records with a 'token'")
    tables[name] = {r["token"]: r for r in records}
  return tables


def _get(tables, table: str, token: str, where: str) -> dict[str, Any]:
  record = tables[table].get(token)
  if record is None:
    raise common.MakeClipError(f"{where}: token {token!r} is not in {table}.json")
  return record


def _pose(record: dict[str, Any], where: str) -> np.ndarray:
  """A calibrated_sensor / ego_pose record's [4,4] (child to parent), quaternion w x y z."""
  try:
    t = np.asarray(record["translation"], np.float64).reshape(3)
    q = np.asarray(record["rotation"], np.float64).reshape(4)
  except (KeyError, ValueError) as e:
    raise common.MakeClipError(f"{where}: expected 'translation' [3] and 'rotation' [w,x,y,z] "
                               f"({e})") from e
  norm = float(np.linalg.norm(q))
  if abs(norm - 1.0) > common.ROTATION_TOLERANCE:
    raise common.MakeClipError(f"{where}: rotation quaternion {q.tolist()} has norm "
                               f"{norm:.6g}; expected a unit quaternion [w, x, y, z]")
  w, x, y, z = q / norm
  return cameras.pose_from_rt(common.quaternion_to_rotation([x, y, z, w]), t)


def _channel_data(tables, scene: dict[str, Any], channel: str) -> list[dict[str, Any]]:
  """The channel's sample_data of the scene (key frames and sweeps), sorted by time."""
  samples = {t for t, s in tables["sample"].items() if s.get("scene_token") == scene["token"]}
  sensors = {t for t, s in tables["sensor"].items() if s.get("channel") == channel}
  calibs = {t for t, c in tables["calibrated_sensor"].items() if c.get("sensor_token") in sensors}
  records = [r for r in tables["sample_data"].values()
             if r.get("sample_token") in samples and r.get("calibrated_sensor_token") in calibs]
  return sorted(records, key=lambda r: r["timestamp"])


def _read_pcd_bin(path: pathlib.Path) -> np.ndarray:
  """A nuScenes .pcd.bin: float32 x y z intensity ring -> [P,4] x y z intensity."""
  if not path.is_file():
    raise common.MakeClipError(f"{path}: missing LiDAR file")
  raw = np.fromfile(path, np.float32)
  if raw.size == 0 or raw.size % 5:
    raise common.MakeClipError(f"{path}: expected float32 x y z intensity ring records "
                               f"(5 per point), found {raw.size} floats")
  points = raw.reshape(-1, 5)[:, :4]
  if not np.all(np.isfinite(points[:, :3])):
    raise common.MakeClipError(f"{path}: non-finite LiDAR coordinates")
  return points


def run(args: argparse.Namespace) -> clip_folder.ClipSequence:
  """Builds the clip of `make_clip nuscenes` (arguments: `add_arguments`)."""
  root = pathlib.Path(args.dataroot)
  if not root.is_dir():
    raise common.MakeClipError(f"{root}: missing folder (--dataroot)")
  table_dir = root / args.version
  tables = _load_tables(table_dir)
  scenes = [s for s in tables["scene"].values()
            if args.scene in (s.get("name"), s.get("token"))]
  if not scenes:
    names = sorted(str(s.get("name")) for s in tables["scene"].values())
    raise common.MakeClipError(f"{table_dir / 'scene.json'}: no scene {args.scene!r} (scenes: "
                               f"{', '.join(names[:8])}{' ...' if len(names) > 8 else ''})")
  scene = scenes[0]
  cams = _channel_data(tables, scene, args.camera)
  if not cams:
    raise common.MakeClipError(f"{table_dir / 'sample_data.json'}: no {args.camera} images in "
                               f"scene {scene.get('name')} (--camera)")
  keys = [r for r in cams if r.get("is_key_frame")]
  if args.sweeps and keys:
    first, last = keys[0]["timestamp"], keys[-1]["timestamp"]
    frames = [r for r in cams if first <= r["timestamp"] <= last]
  else:
    frames = keys or cams
  sd_where = str(table_dir / "sample_data.json")
  image_files, K, world_T_cam, global_T_ego_cam, ego_T_cam = [], [], [], [], []
  for r in frames:
    where = f"{sd_where} ({r['token']})"
    calib = _get(tables, "calibrated_sensor", r["calibrated_sensor_token"], where)
    intr = np.asarray(calib.get("camera_intrinsic") or [], np.float64)
    if intr.shape != (3, 3):
      raise common.MakeClipError(f"{table_dir / 'calibrated_sensor.json'} ({calib['token']}): "
                                 f"expected camera_intrinsic 3x3 for {args.camera}")
    K.append(intr)
    ego = _pose(_get(tables, "ego_pose", r["ego_pose_token"], where),
                f"{table_dir / 'ego_pose.json'} ({r['ego_pose_token']})")
    global_T_ego_cam.append(ego)
    ego_T_cam.append(_pose(calib, f"{table_dir / 'calibrated_sensor.json'} ({calib['token']})"))
    world_T_cam.append(ego @ ego_T_cam[-1])
    image_files.append(root / r["filename"])
  for path in image_files:
    if not path.is_file():
      raise common.MakeClipError(f"{path}: missing image (sample_data filename under "
                                 "--dataroot)")
  image_hw = common.image_sizes(image_files)

  sweeps = cam_T_lidar = None
  if not args.no_lidar:
    lidars = _channel_data(tables, scene, args.lidar_channel)
    if not lidars:
      raise common.MakeClipError(f"{sd_where}: no {args.lidar_channel} data in scene "
                                 f"{scene.get('name')} (--lidar_channel, or --no_lidar)")
    stamps = [r["timestamp"] for r in lidars]
    sweeps = []
    # One clip holds one cam_T_lidar: the camera's mount must not change within the scene.
    for r, pose in zip(frames, ego_T_cam):
      if not np.allclose(pose, ego_T_cam[0], atol=1e-9):
        raise common.MakeClipError(f"{sd_where} ({r['token']}): {args.camera}'s calibration "
                                   "changes within the scene; a clip holds one cam_T_lidar "
                                   "(use --no_lidar)")
    lidar_calib = None
    for r, global_T_ego_c in zip(frames, global_T_ego_cam):
      same_sample = [rec for rec in lidars if rec.get("is_key_frame")
                     and rec.get("sample_token") == r.get("sample_token")]
      if r.get("is_key_frame") and same_sample:
        lidar = same_sample[0]
      else:
        j = bisect.bisect_left(stamps, r["timestamp"])
        lidar = min(lidars[max(j - 1, 0):j + 1],
                    key=lambda rec: abs(rec["timestamp"] - r["timestamp"]))
      where = f"{sd_where} ({lidar['token']})"
      calib = _pose(_get(tables, "calibrated_sensor", lidar["calibrated_sensor_token"], where),
                    where)
      if lidar_calib is None:
        lidar_calib = calib
      global_T_ego_l = _pose(_get(tables, "ego_pose", lidar["ego_pose_token"], where), where)
      # The LiDAR frame on the ego at the camera's time <- the LiDAR frame at its own time.
      lidar_c_T_lidar = (cameras.invert_pose(lidar_calib) @ cameras.invert_pose(global_T_ego_c)
                         @ global_T_ego_l @ calib)
      points = _read_pcd_bin(root / lidar["filename"])
      moved = points.astype(np.float64)
      moved[:, :3] = points[:, :3] @ lidar_c_T_lidar[:3, :3].T + lidar_c_T_lidar[:3, 3]
      sweeps.append(moved.astype(np.float32))
    cam_T_lidar = cameras.invert_pose(ego_T_cam[0]) @ lidar_calib

  out = common.prepare_out_dir(pathlib.Path(args.out), args.overwrite)
  common.place_frames(image_files, out, "images", args.link)
  if sweeps is not None:
    (out / "lidar").mkdir(exist_ok=True)
    for i, points in enumerate(sweeps):
      np.save(out / "lidar" / f"{i:06d}.npy", points)
  times = np.array([r["timestamp"] for r in frames], np.float64) * 1e-6
  metadata = {"source": "drivemvs_jax.data.make_clip nuscenes", "dataroot": str(root.resolve()),
              "version": args.version, "scene": scene.get("name"), "camera": args.camera,
              "sample_data_tokens": [r["token"] for r in frames],
              "timestamps": times.tolist(), "world": "nuScenes global (map) frame"}
  if sweeps is not None:
    metadata["lidar"] = f"{args.lidar_channel}, ego motion to the camera's time compensated"
  return common.finish_clip(out, image_hw=image_hw, K=np.stack(K),
                            world_T_cam=np.stack(world_T_cam), cam_T_lidar=cam_T_lidar,
                            fps=common.fps_from_timestamps(times) or 2.0,
                            depth_scale=clip_folder.DEFAULT_DEPTH_SCALE, metadata=metadata)
