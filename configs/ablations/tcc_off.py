"""Ablation (paper Table 4): no Triple-Cues Combiner branches (MVSAnywhere's fuser only).

Drops the prompt encoder, the metric self/cross-attention and the mono refinement.
  python train.py --config configs/ablations/tcc_off.py --workdir runs/abl_tcc_off
"""

from drivemvs_jax.config_lib import ablation_config


def _off(c):
  c.model.combiner.update(metric=False, mono_refine=False)
  c.model.prompt_encoder.enabled = False
  c.model.modality_dropout.metric = 0.0


def get_config(arg=None):
  return ablation_config(arg, _off)
