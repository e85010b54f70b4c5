"""`python train.py --config configs/tiny.py --workdir runs/tiny`: drivemvs_jax/train_main.py
(installed as `drivemvs-train`) run from a checkout."""

from drivemvs_jax import train_main

if __name__ == "__main__":
  train_main.run()
