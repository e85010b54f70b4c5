"""Ablation (paper Table 4): no prompt-anchored absolute branch in the cost volume.

  python train.py --config configs/ablations/pacv_off.py --workdir runs/abl_pacv_off
Arguments as configs/tiny.py (`base=full` ablates the paper model instead).
"""

from drivemvs_jax.config_lib import ablation_config


def get_config(arg=None):
  return ablation_config(arg, lambda c: c.model.cost_volume.update(pacv=False))
