r"""Evaluates checkpoints and baselines on benchmark suites and robustness sweeps.

  python eval.py --config configs/tiny.py --workdir runs/tiny --out out/tiny --suite synthetic
  python eval.py --config configs/tiny.py --baseline densify_linear --out out/lin \
      --suite synthetic --suite beams --suite occlusion --suite blind
  python eval.py --config configs/tiny.py --workdir runs/tiny --baseline densify_linear \
      --out out/cmp --suite synthetic_dark          # one comparison table
  python eval.py --config configs/tiny.py --baseline densify_nearest --out out/x \
      --config.eval.max_frames=16 --config.eval.clips_dir=my_clips --suite clips

`--workdir` (repeatable) loads the latest checkpoint of a run (or `--step N`); `--baseline`
(repeatable: densify_nearest, densify_linear, constant) needs no network and no workdir.
Without `--suite` the config's `eval.suites` run. Suite names, config keys under
`config.eval` and the output files are documented in `drivemvs_jax/evaluate.py`.
"""

from absl import app
from absl import flags
from ml_collections import config_flags

from drivemvs_jax import evaluate

_CONFIG = config_flags.DEFINE_config_file(
    "config", None, "Experiment config file (e.g. configs/tiny.py); default: data/eval defaults.",
    lock_config=False)
_WORKDIR = flags.DEFINE_multi_string("workdir", [], "Training run(s) to evaluate.")
_BASELINE = flags.DEFINE_multi_string("baseline", [], "Baseline(s): densify_nearest, "
                                      "densify_linear, constant.")
_OUT = flags.DEFINE_string("out", None, "Output folder (metrics.json, frames.csv, pictures).")
_SUITE = flags.DEFINE_multi_string("suite", [], "Suite(s); sweeps as NAME or NAME:BASE.")
_STEP = flags.DEFINE_integer("step", None, "Checkpoint step (default: latest).")
flags.mark_flag_as_required("out")


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  evaluate.main(_CONFIG.value, _OUT.value, workdirs=_WORKDIR.value, baselines=_BASELINE.value,
                suites=_SUITE.value, step=_STEP.value)


if __name__ == "__main__":
  app.run(main)
