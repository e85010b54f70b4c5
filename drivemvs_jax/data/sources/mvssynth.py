"""MVS-Synth reader (REFERENCE §13.3).

Layout (GTAV_540 or GTAV_1080):
  ROOT/<scene %04d>/images/%04d.png
  ROOT/<scene %04d>/depths/%04d.exr    float depth in metres, +inf = sky
  ROOT/<scene %04d>/poses/%04d.json    {"extrinsic": 4x4 cam_T_world, "f_x", "f_y", "c_x", "c_y"}

Depth is valid where finite, > 0 and below the 95th percentile of the finite depths (the
farthest 5% are dropped, as MVSAnywhere does; `far_quantile=None` keeps them). Sky = inf.

Intrinsics (an assumption; the dataset's documentation and MVSAnywhere disagree, REFERENCE
§13.3): the JSON's f_x, f_y, c_x, c_y are taken to describe an image whose principal point is
its centre, i.e. of size (2 c_y, 2 c_x); they are scaled to the size of the PNG actually on
disk. For the 1920x1080 and 960x540 releases whose JSON matches the images this is the
identity. MVSAnywhere's extra `f_x * 2 * 810 / 1920` correction is not applied
(`mvsa_fx_fix=True` turns it on).
"""

from __future__ import annotations

import json
import pathlib

import numpy as np

from drivemvs_jax.data.sources import base
from drivemvs_jax.geometry import cameras


class MVSSynthSequence(base.FrameSequence):
  """One MVS-Synth scene."""

  def __init__(self, scene_dir: pathlib.Path, scene_id: str, far_quantile: float | None = 0.95,
               mvsa_fx_fix: bool = False):
    self.dir = scene_dir
    self.scene_id = scene_id
    self.far_quantile = far_quantile
    self.frame_ids = sorted(int(p.stem) for p in (scene_dir / "poses").glob("*.json"))
    self._poses, self._intr = [], []
    for f in self.frame_ids:
      path = scene_dir / "poses" / f"{f:04d}.json"
      try:
        meta = json.loads(path.read_text())
        pose = np.array(meta["extrinsic"], np.float64)
        intr = [float(meta[k]) for k in ("f_x", "f_y", "c_x", "c_y")]
      except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise base.DataError(f"{path}: expected JSON with extrinsic, f_x, f_y, c_x, c_y ({e})"
                             ) from e
      if mvsa_fx_fix:
        intr[0] *= 2 * 810 / 1920
      self._poses.append(base.check_pose(pose, str(path)))
      self._intr.append(intr)
    self._poses = np.stack(self._poses)

  def __len__(self) -> int:
    return len(self.frame_ids)

  def poses(self) -> np.ndarray:
    return self._poses

  def frame(self, i: int) -> base.Frame:
    f = self.frame_ids[i]
    image = base.read_image_rgb(self.dir / "images" / f"{f:04d}.png")
    exr_path = self.dir / "depths" / f"{f:04d}.exr"
    chans = base.read_exr(exr_path)
    name = next((c for c in ("Y", "Z", "R", "depth") if c in chans), sorted(chans)[0])
    raw = chans[name]
    if raw.shape != image.shape[:2]:
      raise base.DataError(f"{exr_path}: depth {raw.shape} != image {image.shape[:2]}")
    finite = np.isfinite(raw) & (raw > 0)
    valid = finite
    if self.far_quantile is not None and finite.any():
      valid = finite & (raw < np.quantile(raw[finite], self.far_quantile))
    fx, fy, cx, cy = self._intr[i]
    K = cameras.resize_intrinsics(base.intrinsics(fx, fy, cx, cy), (2 * cy, 2 * cx),
                                  image.shape[:2])
    return {"image": image, "K": base.check_intrinsics(K, str(exr_path)),
            "cam_T_world": self._poses[i].copy(),
            "depth": np.where(valid, raw, 0.0).astype(np.float32),
            "sky": np.isposinf(raw), "condition": ""}


def read_mvssynth(root: str, scenes=(), far_quantile: float | None = 0.95
                  ) -> list[base.FrameSequence]:
  """Every `ROOT/<scene>/poses/*.json` scene folder."""
  root_path = pathlib.Path(root)
  if not root_path.is_dir():
    raise base.DataError(f"{root}: MVS-Synth root is not a directory")
  sequences = []
  for scene_dir in sorted(p for p in root_path.iterdir() if (p / "poses").is_dir()):
    if scenes and not any(scene_dir.name.startswith(s) for s in scenes):
      continue
    sequences.append(MVSSynthSequence(scene_dir, f"mvssynth/{scene_dir.name}", far_quantile))
  if not sequences:
    raise base.DataError(f"{root}: no MVS-Synth scenes (expected <scene>/poses/*.json)")
  return sequences
