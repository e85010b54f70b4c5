"""`python eval.py --config configs/tiny.py --workdir W --out O`: drivemvs_jax/eval_main.py
(installed as `drivemvs-eval`) run from a checkout."""

from drivemvs_jax import eval_main

if __name__ == "__main__":
  eval_main.run()
