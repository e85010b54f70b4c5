r"""Evaluates checkpoints and baselines on benchmark suites and robustness sweeps:
`drivemvs-eval` (or `python eval.py` from a checkout).

  python eval.py --config configs/tiny.py --workdir runs/tiny --out out/tiny --suite synthetic
  python eval.py --config configs/tiny.py --baseline densify_linear --out out/lin \
      --suite synthetic --suite beams --suite occlusion --suite blind
  python eval.py --config configs/tiny.py --workdir runs/tiny --baseline densify_linear \
      --out out/cmp --suite synthetic_dark          # one comparison table
  python eval.py --config configs/tiny.py --baseline densify_nearest --out out/x \
      --config.eval.max_frames=16 --config.eval.clips_dir=my_clips --suite clips

  python eval.py --config configs/tiny.py --workdir runs/tiny --out out/modes \
      --suite synthetic --config.eval.prompt_mode=all --config.eval.depth_range=heuristic \
      --config.eval.synthetic.gt=lidar64    # one row per prompt mode, LiDAR-pixel GT

`--workdir` (repeatable) loads the latest checkpoint of a run (or `--step N`); `--baseline`
(repeatable: densify_nearest, densify_linear, constant, densify_*_ref) needs no network and no
workdir. Without `--suite` the config's `eval.suites` run. Suite names, config keys under
`config.eval` (prompt_mode, depth_range, synthetic.gt, ...) and the output files are
documented in `drivemvs_jax/eval/`. A bad suite, baseline or eval switch value prints one
line naming it and the choices (no traceback) and exits with status 2, as do a config field
that does not exist (`--config.eval.nonexistent=1`) and a --workdir that is no run.
"""

from absl import app
from absl import flags
from ml_collections import config_flags

from drivemvs_jax import cli
from drivemvs_jax import eval as drive_eval

PROG = "eval.py"


def define_flags(flag_values: flags.FlagValues = flags.FLAGS) -> None:
  """Defines the flags in `flag_values` (process-global in absl: `run` defines them, not the
  import; see train_main)."""
  config_flags.DEFINE_config_file(
      "config", None, "Experiment config file (e.g. configs/tiny.py); default: data/eval "
      "defaults.", lock_config=False, flag_values=flag_values)
  flags.DEFINE_multi_string("workdir", [], "Training run(s) to evaluate.",
                            flag_values=flag_values)
  flags.DEFINE_multi_string("baseline", [], "Baseline(s): densify_nearest, densify_linear, "
                            "constant, densify_nearest_ref, densify_linear_ref.",
                            flag_values=flag_values)
  flags.DEFINE_string("out", None, "Output folder (metrics.json, frames.csv, pictures).",
                      flag_values=flag_values)
  flags.DEFINE_multi_string("suite", [], "Suite(s); sweeps as NAME or NAME:BASE.",
                            flag_values=flag_values)
  flags.DEFINE_integer("step", None, "Checkpoint step (default: latest).",
                       flag_values=flag_values)
  flags.mark_flag_as_required("out", flag_values=flag_values)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  f = flags.FLAGS
  try:
    drive_eval.main(f.config, f.out, workdirs=f.workdir, baselines=f.baseline, suites=f.suite,
                    step=f.step)
  except (drive_eval.EvalConfigError, FileNotFoundError) as e:
    # A bad switch, or the user's --workdir / --config.eval.*_dir that is not there (the
    # messages name them): one line, status 2, as predict.
    cli.usage_error(cli.prog_name(PROG), e)


def run() -> None:
  """The `drivemvs-eval` console script and eval.py."""
  define_flags()
  cli.absl_help_shows(__doc__, ("config", "workdir", "baseline", "out", "suite", "step"))
  # A misspelt `--config.eval.x=v` fails inside absl's flag parsing, before main.
  app.run(main, flags_parser=cli.config_flags_parser(cli.prog_name(PROG)))


if __name__ == "__main__":
  run()
