"""Ablation: the prompt refiner without our nearest-prompt map (`prompt_refiner.nearest_fill`).

The refiner as the release builds it: its pyramid of prompt residuals can only shift the
prediction by the offset seen at the nearest beams, so above the LiDAR's top beam a pixel the
image calls far stays far (README "Where the prompt still loses"). `configs/tiny.py` before
the map became its default.

  python train.py --config configs/ablations/nearest_fill_off.py --workdir runs/abl_fill_off
Arguments as configs/tiny.py (`base=full` for the paper model).
"""

from drivemvs_jax.config_lib import ablation_config


def get_config(arg=None):
  return ablation_config(arg, lambda c: c.model.prompt_refiner.update(nearest_fill=False))
