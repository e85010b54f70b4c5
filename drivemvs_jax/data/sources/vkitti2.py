"""Virtual KITTI 2 reader (REFERENCE §13.1), both stereo cameras as separate sequences.

Layout (the rgb, depth, classSegmentation and textgt archives merged into one root):
  ROOT/SceneXX/<variation>/frames/rgb/Camera_{0,1}/rgb_%05d.jpg
  ROOT/SceneXX/<variation>/frames/depth/Camera_{0,1}/depth_%05d.png   uint16, centimetres,
                                                                     65535 = invalid (sky/far)
  ROOT/SceneXX/<variation>/frames/classSegmentation/Camera_{0,1}/classgt_%05d.png (optional)
  ROOT/SceneXX/<variation>/intrinsic.txt   header, then `frame cameraID fx fy cx cy`
  ROOT/SceneXX/<variation>/extrinsic.txt   header, then `frame cameraID` + 16 values of the
                                           row-major 4x4 cam_T_world
DriveMVS trains on both cameras (MVSAnywhere reads only Camera_0, REFERENCE §19.13).
"""

from __future__ import annotations

import pathlib

import numpy as np

from drivemvs_jax.data.sources import base

# Sky in the class-segmentation images, RGB (VKITTI2 colors.txt: Sky 90 200 255).
SKY_RGB = (90, 200, 255)
INVALID_DEPTH_CM = 65535


class VKITTI2Sequence(base.FrameSequence):
  """One camera of one VKITTI2 scene variation."""

  def __init__(self, scene_dir: pathlib.Path, camera: int, scene_id: str):
    self.dir = scene_dir
    self.camera = camera
    self.scene_id = scene_id
    ext_path = scene_dir / "extrinsic.txt"
    int_path = scene_dir / "intrinsic.txt"
    ext = {}
    for row in base.read_text_rows(ext_path, 18, skip_header=True):
      if int(row[1]) == camera:
        ext[int(row[0])] = np.array(row[2:18], np.float64).reshape(4, 4)
    intr = {}
    for row in base.read_text_rows(int_path, 6, skip_header=True):
      if int(row[1]) == camera:
        intr[int(row[0])] = [float(v) for v in row[2:6]]
    if not ext:
      raise base.DataError(f"{ext_path}: no rows for camera {camera}")
    self.frame_ids = sorted(ext)
    missing = [f for f in self.frame_ids if f not in intr]
    if missing:
      raise base.DataError(f"{int_path}: no intrinsics for camera {camera} frame {missing[0]}")
    self._poses = np.stack([base.check_pose(ext[f], f"{ext_path} frame {f} camera {camera}")
                            for f in self.frame_ids])
    self._K = np.stack([base.intrinsics(*intr[f]) for f in self.frame_ids])

  def __len__(self) -> int:
    return len(self.frame_ids)

  def poses(self) -> np.ndarray:
    return self._poses

  def frame(self, i: int) -> base.Frame:
    f = self.frame_ids[i]
    cam = f"Camera_{self.camera}"
    frames = self.dir / "frames"
    image = base.read_image_rgb(frames / "rgb" / cam / f"rgb_{f:05d}.jpg")
    depth_path = frames / "depth" / cam / f"depth_{f:05d}.png"
    depth_cm = base.read_png_unchanged(depth_path, np.uint16)
    if depth_cm.shape != image.shape[:2]:
      raise base.DataError(f"{depth_path}: depth {depth_cm.shape} != image {image.shape[:2]}")
    depth = np.where(depth_cm < INVALID_DEPTH_CM, depth_cm.astype(np.float32) / 100.0, 0.0)
    out = {"image": image, "K": self._K[i].copy(), "cam_T_world": self._poses[i].copy(),
           "depth": depth.astype(np.float32), "condition": self.dir.name}
    seg_path = frames / "classSegmentation" / cam / f"classgt_{f:05d}.png"
    if seg_path.is_file():
      seg = base.read_image_rgb(seg_path)
      out["sky"] = np.all(seg == np.array(SKY_RGB, np.uint8), axis=-1)
    else:
      out["sky"] = depth_cm >= INVALID_DEPTH_CM
    return out


def read_vkitti2(root: str, cameras=(0, 1), scenes=()) -> list[base.FrameSequence]:
  """All `ROOT/SceneXX/<variation>` folders with an extrinsic.txt, one sequence per camera."""
  root_path = pathlib.Path(root)
  if not root_path.is_dir():
    raise base.DataError(f"{root}: VKITTI2 root is not a directory")
  cameras = tuple(cameras) or (0, 1)
  sequences = []
  for ext in sorted(root_path.glob("Scene*/*/extrinsic.txt")):
    scene_dir = ext.parent
    name = f"{scene_dir.parent.name}/{scene_dir.name}"
    if scenes and not any(name.startswith(s) for s in scenes):
      continue
    for cam in cameras:
      sequences.append(VKITTI2Sequence(scene_dir, int(cam), f"vkitti2/{name}/Camera_{cam}"))
  if not sequences:
    raise base.DataError(f"{root}: no VKITTI2 scenes (expected SceneXX/<variation>/extrinsic.txt)")
  return sequences
