"""Evaluation: benchmark suites, robustness sweeps and baselines, all through one loop (DESIGN §9).

    from drivemvs_jax import eval as drive_eval
    drive_eval.run_evaluation({"tiny": ModelPredictor(...), "densify_linear": DensifyPredictor()},
                              ["synthetic", "beams", "blind"], config, "out/")

One module per concern; this package re-exports their public names:
  config.py       `config.eval`: defaults, checks, `EvalConfigError` (every key documented there)
  predictors.py   the `Predictor` protocol, `ModelPredictor`, `DataParallelStep`, devices,
                  loading a run's variables and model config, `build_predictors`
  suites.py       the suite names, each suite's `Protocol` record (frames, crop, input size,
                  N, T, LiDAR lines, GT, range rule, max depth, TAE) and data config, and the
                  data each real benchmark expects on disk
  degraded.py     the occlusion sweep's degraded-LiDAR reader
  prompts.py      prompt-mode and depth-range preparation of each batch
  scoring.py      the scored GT pixels: Garg / Eigen crop, max depth
  runner.py       `evaluate_setting`, `run_evaluation`, the streaming TAE
  report.py       metrics.json nesting, the comparison table, pictures (the outputs)
  command.py      `main`, what `eval.py` runs (drivemvs_jax/eval_main.py)
"""

from drivemvs_jax.eval.command import main
from drivemvs_jax.eval.config import (CROPS, KITTI_GT, KITTI_LINES, SYNTHETIC_GT_VIEWS,
                                      EvalConfigError, check_devices, check_eval_config,
                                      default_eval_config, eval_config, inference_dtype,
                                      load_config_file, with_defaults)
from drivemvs_jax.eval.degraded import DEGRADED_READER, DegradedLidarSequence
from drivemvs_jax.eval.predictors import (DataParallelStep, ModelPredictor, Predictor,
                                          build_model_predictor, build_predictors,
                                          inference_model_config, load_variables,
                                          make_eval_step, resolve_devices, run_model_config)
from drivemvs_jax.eval.prompts import (SuitePromptMode, blind_reference, no_prompts,
                                       prepare_batch, recompute_depth_range, with_prompt_mode)
from drivemvs_jax.eval.report import comparison_table, suite_key
from drivemvs_jax.eval.runner import evaluate_setting, run_evaluation
from drivemvs_jax.eval.scoring import CROP_FRACTIONS, crop_mask, scored_gt
from drivemvs_jax.eval.suites import (BENCHMARK_SUITES, PROMPT_SUITES, PROTOCOL_DEFAULTS,
                                      SUITES, SWEEP_SUITES, Protocol, Setting, suite_protocol,
                                      suite_settings)

__all__ = [
    "BENCHMARK_SUITES", "CROPS", "CROP_FRACTIONS", "DEGRADED_READER", "DataParallelStep",
    "DegradedLidarSequence", "EvalConfigError", "KITTI_GT", "KITTI_LINES", "ModelPredictor",
    "PROMPT_SUITES", "PROTOCOL_DEFAULTS", "Predictor", "Protocol", "SUITES", "SWEEP_SUITES",
    "SYNTHETIC_GT_VIEWS", "Setting", "SuitePromptMode", "blind_reference",
    "build_model_predictor", "build_predictors", "check_devices", "check_eval_config",
    "comparison_table", "crop_mask", "default_eval_config", "eval_config", "evaluate_setting",
    "inference_dtype", "inference_model_config",
    "load_config_file", "load_variables", "main", "make_eval_step", "no_prompts",
    "prepare_batch", "recompute_depth_range", "resolve_devices", "run_evaluation",
    "run_model_config", "scored_gt", "suite_key", "suite_protocol", "suite_settings",
    "with_defaults", "with_prompt_mode",
]
