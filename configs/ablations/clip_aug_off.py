"""Ablation: the old per-image augmentation (a new crop and virtual LiDAR per image and view).

Consecutive reference frames of a training clip are then not pixel-aligned and every image
gets its own scan pattern and colour jitter (`data.clip_consistent=False`).

  python train.py --config configs/ablations/clip_aug_off.py --workdir runs/abl_clip_aug_off
Arguments as configs/tiny.py (`base=full` ablates the paper model instead).
"""

from drivemvs_jax.config_lib import ablation_config


def get_config(arg=None):
  return ablation_config(arg, lambda c: c.data.update(clip_consistent=False))
