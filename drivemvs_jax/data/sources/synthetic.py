"""The built-in synthetic driving world as a source (frames rendered on the fly).

Scenes of the train and eval splits come from disjoint seed ranges defined once in
`drivemvs_jax.data.config` (SYNTHETIC_*_SEED_BASE). Sequence k of a split has seed
`base + k` and condition `conditions[k % len(conditions)]`, so the eval split holds the same
number of day/dark/rain/static scenes when `num_sequences` is a multiple of 4.
"""

from __future__ import annotations

import inspect

import numpy as np

from drivemvs_jax.data import config as config_lib
from drivemvs_jax.data.sources import base


def _sequence_class():
  """`SyntheticSequence`, exported by the package or defined in its `sequence` module."""
  from drivemvs_jax.data import synthetic  # pylint: disable=g-import-not-at-top
  if hasattr(synthetic, "SyntheticSequence"):
    return synthetic.SyntheticSequence
  from drivemvs_jax.data.synthetic import sequence  # pylint: disable=g-import-not-at-top
  return sequence.SyntheticSequence


class SyntheticWorldSequence(base.FrameSequence):
  """`SyntheticSequence(seed, condition, num_frames, image_hw)` as a `FrameSequence`."""

  lidar_beams = 64

  def __init__(self, seed: int, condition: str, num_frames: int, image_hw, scene_id: str):
    self.seed = int(seed)
    self.condition = condition
    self.scene_id = scene_id
    cls = _sequence_class()
    kwargs = dict(seed=self.seed, condition=condition, num_frames=int(num_frames),
                  image_hw=tuple(int(v) for v in image_hw))
    params = inspect.signature(cls).parameters
    self._seq = cls(**{k: v for k, v in kwargs.items() if k in params})
    self._poses = None

  def __len__(self) -> int:
    return len(self._seq)

  def poses(self) -> np.ndarray:
    if self._poses is None:
      seq = self._seq
      for name in ("poses", "cam_T_world", "cam_T_world_all"):
        value = getattr(seq, name, None)
        if value is not None:
          value = value() if callable(value) else value
          break
      else:  # no cheap pose access: render each frame once (slow, but correct)
        value = [seq.frame(i)["cam_T_world"] for i in range(len(seq))]
      self._poses = np.asarray(value, np.float64).reshape(len(seq), 4, 4)
    return self._poses

  def frame(self, i: int) -> base.Frame:
    out = dict(self._seq.frame(i))
    out.setdefault("condition", self.condition)
    return out


def read_synthetic(source_cfg, split: str) -> list[base.FrameSequence]:
  """The split's synthetic scenes (train seeds and eval seeds never overlap)."""
  seed_base = (config_lib.SYNTHETIC_EVAL_SEED_BASE if split == "eval"
               else config_lib.SYNTHETIC_TRAIN_SEED_BASE)
  num = int(source_cfg.num_sequences)
  if num > config_lib.SYNTHETIC_SEED_RANGE:
    raise ValueError(f"synthetic num_sequences={num} exceeds the split's seed range")
  conditions = tuple(source_cfg.conditions) or config_lib.SYNTHETIC_CONDITIONS
  bad = [c for c in conditions if c not in config_lib.SYNTHETIC_CONDITIONS]
  if bad:
    raise ValueError(f"synthetic conditions {bad}: expected a subset of "
                     f"{config_lib.SYNTHETIC_CONDITIONS}")
  sequences = []
  for k in range(num):
    condition = conditions[k % len(conditions)]
    seed = seed_base + k
    sequences.append(SyntheticWorldSequence(
        seed, condition, source_cfg.num_frames, source_cfg.image_hw,
        f"synthetic/{split}/{seed:07d}-{condition}"))
  return sequences
