"""Trains DriveMVS: `drivemvs-train --config configs/tiny.py --workdir runs/tiny` (or
`python train.py ...` from a checkout).

Kept short on purpose: the loop is `drivemvs_jax.train.loop.train_and_evaluate`. Override any
config field from the command line (`--config.train.num_steps=100`); running again with the
same `--workdir` resumes from its latest checkpoint. Multi-host: the same command on every
host, launched under SLURM / Open MPI / a TPU VM (`jax.distributed.initialize` detects it;
`--config.distributed=auto|on|off`) or with JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES and
JAX_PROCESS_ID set. A config field that does not exist, data that cannot be read, or a mesh /
batch that does not fit the devices prints one line naming it (no traceback) and exits with
status 2.
"""

import logging

from absl import app
from absl import flags
from absl import logging as absl_logging
from ml_collections import config_flags

from drivemvs_jax import cli
from drivemvs_jax.data import sources
from drivemvs_jax.train import checkpoint
from drivemvs_jax.train import loop
from drivemvs_jax.train import sharding

PROG = "train.py"


def define_flags(flag_values: flags.FlagValues = flags.FLAGS) -> None:
  """Defines the flags in `flag_values` (absl's are process-global: `run` defines them, not
  the import, so that importing this module beside eval_main defines no `--config` twice)."""
  config_flags.DEFINE_config_file("config", None, "Experiment config file.", lock_config=True,
                                  flag_values=flag_values)
  flags.DEFINE_string("workdir", None, "Output directory (checkpoints, metrics).",
                      flag_values=flag_values)
  flags.mark_flags_as_required(["config", "workdir"], flag_values=flag_values)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  # Our progress at INFO; library chatter (Orbax logs every save at INFO) at WARNING.
  absl_logging.set_verbosity(absl_logging.WARNING)
  logging.getLogger("drivemvs_jax").setLevel(logging.INFO)
  try:
    loop.train_and_evaluate(flags.FLAGS.config, flags.FLAGS.workdir)
  except (sources.DataError, sharding.LayoutError, checkpoint.ResumeMismatchError) as e:
    # The user's data (or where the config looks for it; clip folders' ClipFormatError too),
    # a mesh / batch / cluster setting that does not fit the devices, or a checkpoint to
    # resume saved by another model config: the message names the file or the flag to set, a
    # traceback would only bury it.
    cli.usage_error(cli.prog_name(PROG), e)


def run() -> None:
  """The `drivemvs-train` console script and train.py."""
  define_flags()
  cli.absl_help_shows(__doc__, ("config", "workdir"))
  # A misspelt `--config.a.b=v` fails inside absl's flag parsing, before main.
  app.run(main, flags_parser=cli.config_flags_parser(cli.prog_name(PROG)))


if __name__ == "__main__":
  run()
