"""Ablation (paper Table 4): no temporal gradient-matching loss (beta = 0).

  python train.py --config configs/ablations/no_temporal_loss.py --workdir runs/abl_no_tgm
"""

from drivemvs_jax.config_lib import ablation_config


def get_config(arg=None):
  return ablation_config(arg, lambda c: c.loss.update(beta=0.0))
