"""Ablation: no output-space prompt refiner (the release's design; on in configs/tiny.py).

  python train.py --config configs/ablations/refiner_off.py --workdir runs/abl_refiner_off
Arguments as configs/tiny.py (`base=full` ablates the paper model instead).
"""

from drivemvs_jax.config_lib import ablation_config


def get_config(arg=None):
  return ablation_config(arg, lambda c: c.model.prompt_refiner.update(enabled=False))
