"""Variant: the prompt refiner with our nearest-prompt map (`prompt_refiner.nearest_fill`).

Not an ablation but the one-switch addition the dark-suite diagnosis points to (README
"Where the prompt still loses"): above the LiDAR's top beam the refiner's pyramid only shifts
the prediction by the offset seen at the beams below, while densification copies the nearest
return. This map lets the refiner's blend take the nearest return's depth per pixel, and its
CNN sees how far that return is.

  python train.py --config configs/ablations/nearest_fill.py --workdir runs/var_nearest_fill
Arguments as configs/tiny.py (`base=full` for the paper model).
"""

from drivemvs_jax.config_lib import ablation_config


def get_config(arg=None):
  return ablation_config(arg, lambda c: c.model.prompt_refiner.update(nearest_fill=True))
