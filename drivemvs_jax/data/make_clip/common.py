"""What every importer shares: checked readers of the users' text files, placing frame files in
the clip folder (symlink, hard link or copy), and finishing the clip (its text files, then a
check by the clip reader).

Every problem with a user's input raises `MakeClipError` naming the file (and line) and what
was expected; the command line prints it as one line with exit status 2.
"""

from __future__ import annotations

import os
import pathlib
import re
import shutil
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from drivemvs_jax.data import clip_folder
from drivemvs_jax.data.sources.base import DataError
from drivemvs_jax.geometry import cameras

LINK_MODES = ("copy", "symlink", "hardlink")
POSE_FORMATS = ("kitti", "tum")
POSE_DIRECTIONS = ("world_T_cam", "cam_T_world")
# A 3x3 block is a rotation when |R R^T - I| and |det R - 1| stay below this (the clip reader's
# tolerance: 6-digit text files pass).
ROTATION_TOLERANCE = 1e-3


class MakeClipError(DataError):
  """An importer's input is missing or malformed; the message names the file and the field."""


# ------------------------------------------------------------------------------------------
# Text files.
# ------------------------------------------------------------------------------------------


def number_lines(path: pathlib.Path, widths: Sequence[int], what: str
                 ) -> tuple[list[np.ndarray], list[int]]:
  """Rows of whitespace- or comma-separated numbers, '#' comments and blank lines skipped.

  Args:
    path: the text file.
    widths: the numbers a line may hold.
    what: what a line holds, for messages.

  Returns:
    (rows float64 [width] each, their 1-based line numbers).
  """
  path = pathlib.Path(path)
  if not path.is_file():
    raise MakeClipError(f"{path}: missing file ({what})")
  rows, line_numbers = [], []
  with open(path, "r") as f:
    for line_no, line in enumerate(f, start=1):
      text = line.split("#", 1)[0].replace(",", " ").strip()
      if not text:
        continue
      parts = text.split()
      if len(parts) not in widths:
        expected = (" or ".join(str(w) for w in widths) if len(widths) <= 4
                    else f"{min(widths)} to {max(widths)}")
        raise MakeClipError(f"{path}:{line_no}: expected {expected} numbers ({what}), found "
                            f"{len(parts)}: {text[:80]!r}")
      try:
        values = np.array([float(p) for p in parts], np.float64)
      except ValueError as e:
        raise MakeClipError(f"{path}:{line_no}: not a number in {text[:80]!r} ({what})") from e
      if not np.all(np.isfinite(values)):
        raise MakeClipError(f"{path}:{line_no}: non-finite value in {text[:80]!r} ({what})")
      rows.append(values)
      line_numbers.append(line_no)
  if not rows:
    raise MakeClipError(f"{path}: empty; expected {what}")
  return rows, line_numbers


def rigid_error(rotation: np.ndarray) -> float:
  """How far a 3x3 matrix is from a rotation: max |R R^T - I|, or |det R - 1| if larger."""
  rotation = np.asarray(rotation, np.float64)
  return float(max(np.abs(rotation @ rotation.T - np.eye(3)).max(),
                   abs(np.linalg.det(rotation) - 1.0)))


def check_rigid(pose: np.ndarray, where: str) -> np.ndarray:
  """`pose` [4,4] float64, or MakeClipError naming `where` when its 3x3 is no rotation."""
  err = rigid_error(pose[:3, :3])
  if err > ROTATION_TOLERANCE:
    raise MakeClipError(
        f"{where}: not a rigid transform (|R R^T - I|, |det R - 1| up to {err:.3g}, tolerance "
        f"{ROTATION_TOLERANCE:g}); expected a rotation and a translation")
  return pose


def quaternion_to_rotation(q_xyzw: np.ndarray) -> np.ndarray:
  """[3,3] rotation of a unit quaternion (x, y, z, w), Hamilton convention (TUM, ROS)."""
  from scipy.spatial.transform import Rotation  # pylint: disable=g-import-not-at-top
  return Rotation.from_quat(np.asarray(q_xyzw, np.float64)).as_matrix()


def read_poses(path: pathlib.Path, pose_format: str = "kitti",
               direction: str = "world_T_cam") -> tuple[np.ndarray, np.ndarray | None]:
  """A trajectory file: one pose per line.

  Args:
    path: the file.
    pose_format: 'kitti' (12 numbers: the 3x4 matrix row-major, KITTI odometry) or 'tum'
      (8 numbers: timestamp tx ty tz qx qy qz qw, TUM RGB-D / ORB-SLAM / evo).
    direction: what a line holds: 'world_T_cam' (camera to world, both formats' convention)
      or 'cam_T_world'.

  Returns:
    (world_T_cam [F,4,4] float64, timestamps [F] float64 seconds or None).
  """
  path = pathlib.Path(path)
  if pose_format not in POSE_FORMATS:
    raise ValueError(f"pose_format {pose_format!r}: expected one of {POSE_FORMATS}")
  if direction not in POSE_DIRECTIONS:
    raise ValueError(f"direction {direction!r}: expected one of {POSE_DIRECTIONS}")
  if pose_format == "kitti":
    rows, lines = number_lines(path, (12,), "3x4 pose row-major, KITTI odometry style")
  else:
    rows, lines = number_lines(path, (8,), "TUM pose: timestamp tx ty tz qx qy qz qw")
  poses = np.tile(np.eye(4), (len(rows), 1, 1))
  stamps = None
  for i, (row, line_no) in enumerate(zip(rows, lines)):
    where = f"{path}:{line_no}"
    if pose_format == "kitti":
      poses[i, :3, :4] = row.reshape(3, 4)
    else:
      q = row[4:8]
      norm = float(np.linalg.norm(q))
      if abs(norm - 1.0) > ROTATION_TOLERANCE:
        raise MakeClipError(f"{where}: quaternion (qx qy qz qw) {q.tolist()} has norm "
                            f"{norm:.6g}; expected a unit quaternion (a rotation)")
      poses[i, :3, :3] = quaternion_to_rotation(q / norm)
      poses[i, :3, 3] = row[1:4]
    check_rigid(poses[i], where)
  if pose_format == "tum":
    stamps = np.array([row[0] for row in rows], np.float64)
  if direction == "cam_T_world":
    poses = cameras.invert_pose(poses)
  return poses, stamps


def read_intrinsics(path: pathlib.Path, num_frames: int) -> np.ndarray:
  """`fx fy cx cy` on one line (all frames) or one line per frame: K [F,3,3] float64."""
  path = pathlib.Path(path)
  rows, lines = number_lines(path, (4,), "fx fy cx cy in pixels of the images")
  if len(rows) not in (1, num_frames):
    raise MakeClipError(f"{path}: frame count mismatch: {len(rows)} lines of intrinsics for "
                        f"{num_frames} frames; expected 1 line or {num_frames}")
  for row, line_no in zip(rows, lines):
    if row[0] <= 0 or row[1] <= 0:
      raise MakeClipError(f"{path}:{line_no}: focal lengths must be positive, found "
                          f"fx={row[0]:g} fy={row[1]:g}")
  intr = np.broadcast_to(np.stack(rows), (num_frames, 4))
  return np.stack([cameras.make_intrinsics(*row, dtype=np.float64) for row in intr])


def read_rigid_file(path: pathlib.Path, what: str) -> np.ndarray:
  """A rigid transform stored as 12 (3x4) or 16 (4x4) numbers row-major, over any number of
  lines: [4,4] float64."""
  path = pathlib.Path(path)
  rows, _ = number_lines(path, (3, 4, 12, 16), what)
  values = np.concatenate(rows)
  if values.size not in (12, 16):
    raise MakeClipError(f"{path}: expected 12 (3x4) or 16 (4x4) numbers row-major ({what}), "
                        f"found {values.size}")
  pose = np.eye(4)
  pose[:3, :4] = values[:12].reshape(3, 4)
  if values.size == 16 and not np.allclose(values[12:], [0, 0, 0, 1], atol=1e-9):
    raise MakeClipError(f"{path}: the last row of a 4x4 transform must be 0 0 0 1, found "
                        f"{values[12:].tolist()} ({what})")
  return check_rigid(pose, f"{path} ({what})")


# ------------------------------------------------------------------------------------------
# Frame files.
# ------------------------------------------------------------------------------------------


def natural_key(name: str) -> list[Any]:
  """Sort key comparing digit runs by value: frame_2.png before frame_10.png."""
  return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def list_frame_files(directory: pathlib.Path, extensions: Sequence[str], what: str
                     ) -> list[pathlib.Path]:
  """Files of `directory` with one of `extensions` (any case), in natural filename order."""
  directory = pathlib.Path(directory)
  if not directory.is_dir():
    raise MakeClipError(f"{directory}: missing folder ({what})")
  files = [p for p in directory.iterdir()
           if p.suffix.lower() in extensions and not p.name.startswith(".")]
  if not files:
    raise MakeClipError(f"{directory}: no {'/'.join(extensions)} files ({what})")
  return sorted(files, key=lambda p: natural_key(p.name))


def check_count(num: int, expected: int, path: pathlib.Path, what: str, frames_from: str
                ) -> None:
  if num != expected:
    raise MakeClipError(f"{path}: frame count mismatch: {num} {what} for {expected} frames "
                        f"({frames_from}); expected one per frame")


def prepare_out_dir(out: pathlib.Path, overwrite: bool) -> pathlib.Path:
  """Creates the clip folder; an existing non-empty one only with `overwrite` (then the files
  of a previous clip are removed, nothing else)."""
  out = pathlib.Path(out)
  if out.exists() and not out.is_dir():
    raise MakeClipError(f"{out}: exists and is not a folder (--out)")
  if out.is_dir() and any(out.iterdir()):
    if not overwrite:
      raise MakeClipError(f"{out}: exists and is not empty (--out); pass --overwrite to replace "
                          "a clip there")
    clip_folder._remove_clip_files(out)  # pylint: disable=protected-access
  (out / "images").mkdir(parents=True, exist_ok=True)
  return out


def place_file(src: pathlib.Path, dst: pathlib.Path, mode: str) -> None:
  """Puts `src` at `dst`: an absolute symlink, a hard link or a copy."""
  if mode not in LINK_MODES:
    raise ValueError(f"link mode {mode!r}: expected one of {LINK_MODES}")
  dst.parent.mkdir(parents=True, exist_ok=True)
  if dst.is_symlink() or dst.exists():
    dst.unlink()
  if mode == "symlink":
    os.symlink(os.path.abspath(src), dst)
  elif mode == "hardlink":
    try:
      os.link(src, dst)
    except OSError as e:  # e.g. another file system
      raise MakeClipError(f"{src}: cannot hard-link it into {dst.parent} ({e.strerror}); use "
                          "--link copy or --link symlink") from e
  else:
    shutil.copyfile(src, dst)


def place_frames(files: Iterable[pathlib.Path], out: pathlib.Path, sub: str, mode: str,
                 suffix: str | None = None) -> None:
  """`out/sub/000000.ext ...` from `files` in order (ext: the file's own, lower case)."""
  for i, src in enumerate(files):
    ext = suffix or src.suffix.lower()
    place_file(src, out / sub / f"{i:06d}{ext}", mode)


def image_sizes(files: Sequence[pathlib.Path]) -> tuple[int, int]:
  """Decodes every image (8-bit RGB) and returns their common (H, W); MakeClipError naming
  the first image of another size."""
  hw = None
  for path in files:
    image = clip_folder.read_rgb_image(path)
    if hw is None:
      hw, first = image.shape[:2], path
    elif image.shape[:2] != hw:
      raise MakeClipError(f"{path}: image size mismatch: {image.shape[0]}x{image.shape[1]} "
                          f"differs from {first.name}'s {hw[0]}x{hw[1]}; all frames must "
                          "share one size")
  return hw


def check_lidar_files(files: Sequence[pathlib.Path]) -> None:
  """Reads every LiDAR file (.npy float32 [P,3|4] or KITTI .bin); the clip reader's errors."""
  for path in files:
    clip_folder.read_lidar_file(path)


def check_depth_files(files: Sequence[pathlib.Path], image_hw: tuple[int, int],
                      depth_scale: float, what: str) -> None:
  """Reads every uint16 depth PNG and checks it has the images' size."""
  for path in files:
    clip_folder.read_depth_png(path, depth_scale, image_hw, what)


def finish_clip(out: pathlib.Path, *, image_hw: tuple[int, int], K: np.ndarray,
                world_T_cam: np.ndarray, cam_T_lidar: np.ndarray | None, fps: float,
                depth_scale: float, metadata: Mapping[str, Any]) -> clip_folder.ClipSequence:
  """Writes the clip's text files (clip.json last) and opens it with the clip reader."""
  clip_folder.write_clip_text(out, image_hw=image_hw, K=K, world_T_cam=world_T_cam,
                              cam_T_lidar=cam_T_lidar, fps=fps, depth_scale=depth_scale,
                              metadata=metadata)
  return clip_folder.read_clip(out)


def fps_from_timestamps(stamps: np.ndarray | None) -> float | None:
  """1 / median frame interval of increasing timestamps (seconds), or None."""
  if stamps is None or len(stamps) < 2:
    return None
  steps = np.diff(np.asarray(stamps, np.float64))
  if not np.all(steps > 0):
    return None
  return float(1.0 / np.median(steps))
