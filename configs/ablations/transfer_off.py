"""Ablation: source prompts are not transferred into the reference view.

The prompt encoder and the PACV then see only the reference frame's own prompt (and the PACV
its per-source lookups), as in the paper.

  python train.py --config configs/ablations/transfer_off.py --workdir runs/abl_transfer_off
Arguments as configs/tiny.py (`base=full` ablates the paper model instead).
"""

from drivemvs_jax.config_lib import ablation_config


def get_config(arg=None):
  return ablation_config(arg, lambda c: c.model.update(transfer_source_prompts=False))
