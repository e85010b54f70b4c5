"""Ablation (paper Table 4): no spatio-temporal decoder layers (MVSAnywhere's DPT head).

  python train.py --config configs/ablations/std_off.py --workdir runs/abl_std_off
"""

from drivemvs_jax.config_lib import ablation_config


def get_config(arg=None):
  return ablation_config(arg, lambda c: c.model.decoder.update(temporal=False, motion=False))
