"""`config.eval`: defaults, checks and the one error type of the evaluation switches.

Config keys (`config.eval`, defaults in `default_eval_config`):
suites, batch_size, devices (0 = auto: the most local devices that divide `batch_size`),
max_frames (0 = all; rounded up to whole batches), num_pictures,
prompt_mode ('both' | 'cur_only' | 'src_only' | 'none' | 'all'), depth_range ('auto':
prompts when the clip has any, else the pose heuristic | 'prompt' | 'heuristic' | 'gt' | 'fixed'
| 'mvsanywhere': the model's in-graph pose heuristic | 'release': the model's in-graph release
rule, the release's own per-clip 0.002/0.998 quantiles of the reference and transferred prompts;
`drivemvs_jax.data.depth_ranges`),
dtype ('auto': bfloat16 on GPU/TPU, the run's model.dtype on CPU | 'float32' | 'bfloat16': what
the model computes in; `inference_dtype`), np_radius (2 px), tae_release_tolerance (0.25),
num_refinement_steps, output_keys, tae, seed, sweep_base, beams_sweep, occlusion_sweep,
synthetic.{num_sequences, num_frames, render_hw, beams, gt ('dense' | 'lidar64')}, clips_dir,
clips_beams, clips_prompt, clips_gt, clips_source_beams, kitti_root, kitti_split, kitti_lines
(64 | 32 | 16 | 8: the prompt keeps every 64/lines-th ring), kitti_gt ('lidar' | 'annotated'), kitti_annotated_root, ddad_root,
ddad_beams, waymo_root, waymo_beams, `kitti` / `ddad` / `waymo`.{image_hw, num_sources,
frames_per_clip} (per-suite input size, N and T; 0 = the data config's; defaults in
`suites.py`), crop ('none' | 'garg' | 'eigen': scoring rectangle), max_depth (-1: the suite's
default, KITTI 80 m, others none; 0: none; > 0: GT beyond it is not scored), read_threads,
worker_count, vis_depth_range, vis_error_max. A bad value of a switch raises `EvalConfigError`
(a ValueError) naming the key and the choices; eval.py prints it without a traceback and exits
with status 2.
"""

from __future__ import annotations

import copy
from typing import Any

import ml_collections
import numpy as np

from drivemvs_jax import cli
from drivemvs_jax import metrics as metrics_lib
from drivemvs_jax import visualize
from drivemvs_jax.data import config as data_config_lib
from drivemvs_jax.data import depth_ranges
from drivemvs_jax.data import prompt_modes

# `eval.synthetic.gt` -> the source's `gt`: dense rendered depth, or the full 64-beam sweep.
SYNTHETIC_GT_VIEWS = {"dense": "depth", "lidar64": "lidar"}
# `eval.kitti_gt`: the paper's single-frame velodyne projection, or the release's
# depth-completion `proj_depth/groundtruth/image_02` PNGs.
KITTI_GT = ("lidar", "annotated")
# `eval.kitti_lines`: rings of the HDL-64E kept for the prompt (every 64/lines-th).
KITTI_LINES = (64, 32, 16, 8)
# `eval.crop`: the scoring rectangle (`scoring.CROPS`).
CROPS = ("none", "garg", "eigen")
# `eval.dtype`: what a model computes in when evaluated or run by `predict` (parameters stay
# float32). 'auto': bfloat16 on a GPU or TPU (tools/parity_bf16.py and the README's bfloat16
# rows measure what it costs), the run's own `model.dtype` on CPU (where bfloat16 is slower).
EVAL_DTYPES = ("auto", "float32", "bfloat16")
# Suites with a per-suite section (`eval.<suite>.image_hw` etc.).
REAL_SUITES = ("kitti", "ddad", "waymo")


class EvalConfigError(ValueError):
  """A bad `config.eval` value or command-line choice; the message is one line naming it."""


def _suite_section() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.image_hw = (-1, -1)      # (-1, -1): the suite's protocol default (suites.py); (0, 0): data's
  c.num_sources = -1         # -1: the suite's protocol default (7); 0: data.num_sources
  c.frames_per_clip = -1     # -1: the suite's protocol default (6); 0: data.frames_per_clip
  return c


def default_eval_config() -> ml_collections.ConfigDict:
  """Defaults of `config.eval` (the module docstring lists what each key does)."""
  c = ml_collections.ConfigDict()
  c.suites = ("synthetic",)
  c.batch_size = 1
  c.devices = 0                     # local devices per batch; 0: the most that divide batch_size
  c.dtype = "auto"                  # 'auto' | 'float32' | 'bfloat16' (EVAL_DTYPES)
  c.max_frames = 0
  c.num_pictures = 4
  c.prompt_mode = "both"            # 'both' | 'cur_only' | 'src_only' | 'none' | 'all'
  # 'auto' | 'prompt' | 'heuristic' | 'gt' | 'fixed' | 'mvsanywhere' | 'release'
  # (data/depth_ranges.py); with prompts present 'auto' is 'prompt', in both model forms.
  c.depth_range = "auto"
  c.np_radius = metrics_lib.NEAR_PROMPT_RADIUS
  c.num_refinement_steps = 0
  c.output_keys = ("depth",)
  c.tae = True
  c.tae_release_tolerance = metrics_lib.RELEASE_TAE_TOLERANCE
  c.seed = 0
  c.read_threads = 2
  c.worker_count = 0
  c.sweep_base = "synthetic"
  c.beams_sweep = (64, 32, 16, 8, 4)
  c.occlusion_sweep = (0.0, 0.25, 0.5, 0.75)
  c.synthetic = ml_collections.ConfigDict()
  c.synthetic.num_sequences = 8     # multiple of 4: two scenes per condition
  c.synthetic.num_frames = 24
  c.synthetic.render_hw = (0, 0)    # (0, 0): render at config.data.image_hw
  c.synthetic.beams = 16            # prompts: 16 of the 64 beams, as KITTI
  c.synthetic.gt = "dense"          # 'dense' | 'lidar64' (pixels of the full 64-beam sweep)
  c.clips_dir = ""
  c.clips_beams = 0                 # 0 keeps every beam of the clips' LiDAR
  c.clips_source_beams = 64
  c.clips_prompt = "auto"           # 'lidar' | 'synthesize' (from GT depth) | 'auto'
  c.clips_gt = "depth"              # 'depth' (depth/ PNGs) | 'lidar'
  c.kitti_root = ""
  c.kitti_split = ""                # '' = <kitti_root>/splits/val.txt
  c.kitti_lines = 16                # the paper's 16 of 64 (the release's default is 32)
  c.kitti_gt = "lidar"              # 'lidar' (paper) | 'annotated' (release)
  c.kitti_annotated_root = ""       # '' = <kitti_root>/data_depth_annotated
  c.ddad_root = ""
  c.ddad_beams = 16
  c.waymo_root = ""
  c.waymo_beams = 8
  for suite in REAL_SUITES:
    c[suite] = _suite_section()
  c.crop = "none"                   # 'none' | 'garg' | 'eigen' (scoring rectangle)
  c.max_depth = -1.0                # -1: the suite's default (KITTI 80 m); 0: none
  c.vis_depth_range = visualize.VIS_DEPTH_RANGE
  c.vis_error_max = visualize.VIS_ERROR_MAX
  return c


def _fill_defaults(cfg: ml_collections.ConfigDict, defaults: ml_collections.ConfigDict) -> None:
  for key, value in defaults.items():
    if key not in cfg:
      cfg[key] = copy.deepcopy(value)
    elif isinstance(value, ml_collections.ConfigDict) and isinstance(
        cfg[key], ml_collections.ConfigDict):
      _fill_defaults(cfg[key], value)


def with_defaults(config: ml_collections.ConfigDict | None) -> ml_collections.ConfigDict:
  """A copy of `config` with `data` and `eval` completed from the defaults (a run saved
  before `data.eval_fit` existed gets its default, so `--config.data.eval_fit=...` applies)."""
  config = ml_collections.ConfigDict() if config is None else copy.deepcopy(config)
  with config.unlocked():
    if "data" not in config:
      config.data = data_config_lib.default_data_config()
    elif "eval_fit" not in config.data:
      config.data.eval_fit = data_config_lib.resolve_eval_fit(config.data)
    if "eval" not in config:
      config.eval = default_eval_config()
    else:
      _fill_defaults(config.eval, default_eval_config())
  return config


def eval_config(config: ml_collections.ConfigDict | None) -> ml_collections.ConfigDict:
  """`config.eval` with defaults filled in."""
  return with_defaults(config).eval


def check_devices(value: Any, key: str = "eval.devices",
                  error: type[ValueError] = EvalConfigError) -> int:
  """`value` as a device count (`eval.devices`, predict's `--devices`): 0 = auto, else >= 1."""
  if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
    raise error(f"{key}={value!r}: expected 0 (auto: every local device that divides the batch) "
                "or a number of local devices >= 1")
  return int(value)


def inference_dtype(requested: Any, model_dtype: str, backend: str | None = None) -> str:
  """The compute dtype of a model at evaluation / prediction (`eval.dtype`, EVAL_DTYPES).

  'auto' is 'bfloat16' on an accelerator (`backend` other than 'cpu'; default
  `jax.default_backend()`) and `model_dtype` (the run's `model.dtype`) on CPU; 'float32' and
  'bfloat16' are themselves. EvalConfigError for anything else.
  """
  if isinstance(requested, bool) or requested not in EVAL_DTYPES:
    raise EvalConfigError(f"eval.dtype={requested!r}: expected one of {', '.join(EVAL_DTYPES)}")
  if requested != "auto":
    return requested
  if backend is None:
    import jax  # pylint: disable=g-import-not-at-top
    backend = jax.default_backend()
  return model_dtype if backend == "cpu" else "bfloat16"


def _choice(ecfg, key: str, allowed: tuple) -> None:
  value = ecfg[key]
  if isinstance(value, bool) or value not in allowed:
    raise EvalConfigError(f"eval.{key}={value!r}: expected one of "
                          f"{', '.join(str(a) for a in allowed)}")


def _check_suite_section(ecfg, suite: str) -> None:
  sec = ecfg[suite]
  hw = tuple(sec.image_hw)
  if len(hw) != 2 or not all(isinstance(v, (int, np.integer)) for v in hw) or not (
      hw in ((-1, -1), (0, 0)) or min(hw) > 0):
    raise EvalConfigError(f"eval.{suite}.image_hw={hw!r}: expected (H, W) > 0, (0, 0) for "
                          "data.image_hw or (-1, -1) for the suite's protocol default")
  for key in ("num_sources", "frames_per_clip"):
    v = sec[key]
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < -1:
      raise EvalConfigError(f"eval.{suite}.{key}={v!r}: expected -1 (the suite's protocol "
                            "default), 0 (the data config's) or a count >= 1")


def check_eval_config(config: ml_collections.ConfigDict | None) -> ml_collections.ConfigDict:
  """`config.eval` (defaults filled in) after checking the switches; EvalConfigError otherwise.

  Checked: `prompt_mode`, `depth_range`, `synthetic.gt`, `np_radius`, `tae_release_tolerance`,
  `devices` (its type; the count against the local devices when a model predictor is built),
  `kitti_gt`, `kitti_lines`, `crop`, `max_depth` and the per-suite sections.
  """
  ecfg = eval_config(config)
  try:
    prompt_modes.eval_modes(ecfg.prompt_mode, "eval.prompt_mode")
  except ValueError as e:
    raise EvalConfigError(f"{e} or all") from None
  try:
    depth_ranges.check_rule(ecfg.depth_range, "eval.depth_range")
  except ValueError as e:
    raise EvalConfigError(str(e)) from None
  if ecfg.synthetic.gt not in SYNTHETIC_GT_VIEWS:
    raise EvalConfigError(f"eval.synthetic.gt={ecfg.synthetic.gt!r}: expected one of "
                          f"{', '.join(SYNTHETIC_GT_VIEWS)}")
  if not isinstance(ecfg.np_radius, int) or ecfg.np_radius < 0:
    raise EvalConfigError(f"eval.np_radius={ecfg.np_radius!r}: expected an integer >= 0 (px)")
  tol = ecfg.tae_release_tolerance
  if not isinstance(tol, (int, float)) or not tol > 0:
    raise EvalConfigError(f"eval.tae_release_tolerance={tol!r}: expected a number > 0")
  check_devices(ecfg.devices)
  _choice(ecfg, "dtype", EVAL_DTYPES)
  _choice(ecfg, "kitti_gt", KITTI_GT)
  _choice(ecfg, "kitti_lines", KITTI_LINES)
  _choice(ecfg, "crop", CROPS)
  md = ecfg.max_depth
  if isinstance(md, bool) or not isinstance(md, (int, float)) or not (md == -1 or md >= 0):
    raise EvalConfigError(f"eval.max_depth={md!r}: expected -1 (the suite's default), 0 (no "
                          "limit) or a depth > 0 in metres")
  for suite in REAL_SUITES:
    _check_suite_section(ecfg, suite)
  if config is not None and config.get("data") is not None:
    data_config_lib.resolve_eval_fit(config.data, EvalConfigError)
  return ecfg


def load_config_file(spec: str) -> ml_collections.ConfigDict:
  """`path/to/config.py[:arg]` -> `get_config(arg)`: `cli.load_config_file`, the loader every
  command's `--config` shares."""
  return cli.load_config_file(spec)
