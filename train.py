"""Trains DriveMVS: `python train.py --config configs/tiny.py --workdir runs/tiny`.

Kept short on purpose: the loop is `drivemvs_jax.train.loop.train_and_evaluate`. Override any
config field from the command line (`--config.train.num_steps=100`); running again with the
same `--workdir` resumes from its latest checkpoint. Multi-host: set JAX_COORDINATOR_ADDRESS,
JAX_NUM_PROCESSES and JAX_PROCESS_ID (or launch under SLURM/MPI/TPU), same command everywhere.
"""

import logging

from absl import app
from absl import flags
from absl import logging as absl_logging
from ml_collections import config_flags

from drivemvs_jax.train import loop

_CONFIG = config_flags.DEFINE_config_file("config", None, "Experiment config file.",
                                          lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "Output directory (checkpoints, metrics).")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  # Our progress at INFO; library chatter (Orbax logs every save at INFO) at WARNING.
  absl_logging.set_verbosity(absl_logging.WARNING)
  logging.getLogger("drivemvs_jax").setLevel(logging.INFO)
  loop.train_and_evaluate(_CONFIG.value, _WORKDIR.value)


if __name__ == "__main__":
  app.run(main)
