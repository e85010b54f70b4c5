"""Clip-folder source (DESIGN §8): users' own clips and the DDAD / Waymo exports.

`ROOT` is either one clip folder (it holds clip.json) or a folder of clip folders (searched
recursively). Reading is `drivemvs_jax.data.clip_folder.read_clip`; this module only adapts it
to `FrameSequence`.
"""

from __future__ import annotations

import pathlib

import numpy as np

from drivemvs_jax.data import clip_folder
from drivemvs_jax.data.sources import base


class ClipFolderSequence(base.FrameSequence):
  """A clip folder as a `FrameSequence` (the clip reader opens lazily in each process)."""

  def __init__(self, clip_dir: pathlib.Path, scene_id: str, lidar_beams: int | None = None):
    self.dir = clip_dir
    self.scene_id = scene_id
    self._clip = clip_folder.read_clip(clip_dir)
    self.lidar_beams = lidar_beams if self._clip.has_lidar else None

  def __len__(self) -> int:
    return len(self._clip)

  def poses(self) -> np.ndarray:
    return np.asarray(self._clip.cam_T_world, np.float64)

  def frame(self, i: int) -> base.Frame:
    out = self._clip.frame(i)
    out.setdefault("condition", "")
    return out


def read_clips(root: str, scenes=(), lidar_beams: int | None = 64
               ) -> list[base.FrameSequence]:
  """One sequence per clip folder at or below `root`."""
  root_path = pathlib.Path(root)
  if (root_path / "clip.json").is_file():
    dirs = [root_path]
  elif root_path.is_dir():
    dirs = sorted(p.parent for p in root_path.rglob("clip.json"))
  else:
    raise base.DataError(f"{root}: clip root is not a directory")
  sequences = []
  for d in dirs:
    name = d.name if d == root_path else "/".join(d.relative_to(root_path).parts)
    if scenes and not any(name.startswith(s) for s in scenes):
      continue
    sequences.append(ClipFolderSequence(d, f"clip/{name}", lidar_beams))
  if not sequences:
    raise base.DataError(f"{root}: no clip folders (expected */clip.json)")
  return sequences
