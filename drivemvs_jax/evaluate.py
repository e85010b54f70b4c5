"""Evaluation: benchmark suites, robustness sweeps and baselines, all through one loop (DESIGN §9).

    run_evaluation({"tiny": ModelPredictor(...), "densify_linear": DensifyPredictor()},
                   ["synthetic", "beams", "blind"], config, "out/")

For every suite and every setting of a sweep, the eval split of the data pipeline
(`drivemvs_jax.data`, non-overlapping clips, no augmentation) is read once and every predictor
runs on the same batches. Metrics come from `drivemvs_jax.metrics` (per image over GT > 0.5 m,
prediction nearest-upsampled to the GT size, then the mean over images; TAE over consecutive
frames of each scene, averaged over scenes).

Each batch then goes through, per prompt mode of `eval.prompt_mode` (RELEASE.md §7, §10):
  1. the mode (`data.prompt_modes.apply_prompt_mode`): `both` keeps every view's prompt,
     `cur_only` only the reference's, `src_only` only the sources', `none` none; `all` runs the
     four modes one after the other and reports one row per mode;
  2. the depth range of each clip, recomputed from the batch as the mode left it with the rule
     `eval.depth_range` (`drivemvs_jax.data.depth_ranges`: auto, prompt, heuristic, gt, fixed,
     mvsanywhere, release); frames.csv logs the range and the rule actually used per clip;
  3. the suite's own prompt change (`blind`: mode src_only on top, range re-derived;
     `noprompt`: mode none on top, range kept);
  4. every predictor; `*_np` metrics exclude GT pixels within `eval.np_radius` px of a valid
     reference prompt pixel of what the predictors got (equal to the plain metrics when the
     reference view has no prompt, as the release).

Predictors
----------
Anything with a `name` and `predict(arrays) -> {"depth": [B,T,H,W] float32 metres, ...}` (the
`Predictor` protocol; `arrays` is a numpy batch, DESIGN §3). `ModelPredictor` wraps a Flax
model and its variables behind a jitted `make_eval_step`; `drivemvs_jax.baselines` has the
prompt-densification baselines (`densify_nearest`, `densify_linear`) and `constant` / `oracle`.

Devices: a model's batches run data parallel over `eval.devices` local devices (0, the
default: the most local devices that divide `eval.batch_size`, so batches of 8 use all of an
8-GPU host and the default batch of 1 uses one device; N: exactly N, each batch padded to a
multiple of N). The batch of clips is split along its batch axis over the 'data' axis of an
N x 1 x 1 mesh (`train.sharding.local_data_mesh`, `batch_sharding`), the variables are
replicated (`NamedSharding(mesh, P())`)
and the one jitted step runs on all N (`DataParallelStep`); the metrics equal the
single-device run's to float32 rounding. On one device nothing changes.

Suites (`--suite` names)
------------------------
  synthetic            the held-out synthetic benchmark (eval seeds >= 1,000,000), all
                       conditions (scene k has condition day/dark/rain/static[k % 4])
  synthetic_day, synthetic_dark, synthetic_rain, synthetic_static
                       one condition each: `eval.synthetic.num_sequences` scenes of that
                       condition with the same eval seeds (not a subset of `synthetic`'s scenes)
  clips                every clip folder at or below `eval.clips_dir`
  kitti                KITTI raw drives of the official val split (see below), GT = single-frame
                       LiDAR, prompts = `eval.kitti_beams` (16) of its 64 beams
  ddad, waymo          clip folders exported by `data/export_ddad.py` / `export_waymo.py` from the
                       val split, GT = single-frame LiDAR, prompts = 16 of 128 / 8 of 64 beams
  beams[:BASE]         sweep: prompts of `eval.beams_sweep` = 64, 32, 16, 8, 4 beams
  occlusion[:BASE]     sweep: the lowest `ratio` of the (already downsampled) beams removed,
                       `eval.occlusion_sweep` = 0, 0.25, 0.5, 0.75 (paper Fig. 5b)
  blind[:BASE]         the reference view's prompt removed, prompts on sources only (prompt
                       mode src_only on top of `eval.prompt_mode`, range re-derived)
  noprompt[:BASE]      every prompt removed but the depth range kept (it still comes from the
                       prompts): isolates how much the network itself uses the LiDAR (mode
                       none on top of `eval.prompt_mode`; the mode `none` itself re-derives the
                       range without prompts instead)
BASE is any of the non-sweep suites (default `eval.sweep_base` = 'synthetic').

The synthetic suites score against the dense rendered depth (`eval.synthetic.gt = 'dense'`) or,
with `'lidar64'`, only at the pixels the frame's full 64-beam LiDAR sweep hits, projected into
the reference view (as KITTI and DDAD are scored); the prompts are `eval.synthetic.beams` of
those beams either way.

Expected data for the real benchmarks
-------------------------------------
* KITTI: `eval.kitti_root` is the KITTI raw root (`<date>/<date>_drive_XXXX_sync/{image_02,
  velodyne_points,oxts}` and the per-date calib files). `eval.kitti_split` (default
  `<kitti_root>/splits/val.txt`) lists the drive folder names of the val split, one per line:
  the drives of KITTI depth completion's `data_depth_annotated/val/` (13 drives;
  `ls data_depth_annotated/val > splits/val.txt` makes it).
* DDAD: `eval.ddad_root` holds the val scenes exported with
  `python -m drivemvs_jax.data.export_ddad --split val --out ROOT` (one clip folder per scene).
* Waymo: `eval.waymo_root` holds the validation segments exported with
  `python -m drivemvs_jax.data.export_waymo --tfrecords .../validation/*.tfrecord --out ROOT`.
A missing root, split file or drive raises FileNotFoundError naming it.

Outputs in `out_dir`
--------------------
* `metrics.json`. With one predictor: `{suite: metrics}`, sweeps `{suite: {setting: metrics}}`.
  With several predictors a predictor level is inserted under the suite: `{suite: {predictor:
  metrics}}`, sweeps `{suite: {predictor: {setting: metrics}}}`. With `eval.prompt_mode` other
  than `both` the suite keys carry the mode, `"synthetic[src_only]"` (with `all` one key per
  mode, `"synthetic[both]"` ... `"synthetic[none]"`). `metrics` holds `MAE` (m), `AbsRel` (%),
  `tau` (% of pixels with max(d/gt, gt/d) < 1.25), `MAE_np`, `AbsRel_np`, `tau_np` (the same
  away from the reference prompts), `TAE` (%, VDA-style: integer pixels, round-and-splat, as
  before; also under `TAE_vda`), `TAE_release` and `TAE_release_tol` (%, the release's
  corrected TAE without and with the 0.25 tolerance, the mean over all frame pairs with a
  comparable pixel, counted in `TAE_release_pairs`), `frames` (images with valid GT),
  `frames_skipped`, `frames_np`, `sequences`, `delta2`, `delta3` (%), `rmse` (m), `sq_rel`
  (m), `prompt_mode`, `depth_range` (the rule asked for), and for sweep settings the swept
  value (`beams` / `occlusion`). Setting keys are `"64"`, `"32"`, ... (beams) and `"0"`,
  `"0.25"`, ... (occlusion ratio).
* `frames.csv`: one row per (suite, setting, predictor, prompt mode, frame): source, scene,
  frame id, t, clip, condition, `d_min`, `d_max` and `range_rule` (the clip's depth range and
  the rule actually used: prompt / heuristic / gt / fixed; NaN and 'mvsanywhere' or 'release'
  for a model that computes its own range), the per-image metrics and their `*_np` twins.
* `pictures/<suite>[/<setting>]/<scene>_<frame>.png`: image | prompt overlay | GT on top, then
  per predictor: depth | relative-error map | numbers; fixed colour scales
  (`drivemvs_jax.visualize`: inverse depth on 1-80 m, error 0-25 %).
* `<suite>.png` for sweeps: AbsRel against the swept value, one line per predictor.
* `metrics.md`: the comparison table that is also printed.

Config keys (`config.eval`, defaults in `default_eval_config`)
----------------------------------------------------------------
suites, batch_size, devices (0 = auto, see Devices above), max_frames (0 = all; rounded up to
whole batches), num_pictures,
prompt_mode ('both' | 'cur_only' | 'src_only' | 'none' | 'all'), depth_range ('auto':
prompts when the clip has any, else the pose heuristic | 'prompt' | 'heuristic' | 'gt' | 'fixed'
| 'mvsanywhere': the model's in-graph pose heuristic | 'release': the model's in-graph release
rule, the release's own per-clip 0.002/0.998 quantiles of the reference and transferred prompts;
`drivemvs_jax.data.depth_ranges`),
np_radius (2 px), tae_release_tolerance (0.25), num_refinement_steps, output_keys, tae, seed,
sweep_base, beams_sweep, occlusion_sweep, synthetic.{num_sequences, num_frames, render_hw,
beams, gt ('dense' | 'lidar64')}, clips_dir, clips_beams, clips_prompt, clips_gt,
clips_source_beams, kitti_root, kitti_split, kitti_beams, ddad_root, ddad_beams, waymo_root,
waymo_beams, read_threads, worker_count, vis_depth_range, vis_error_max. A bad value of a switch
raises `EvalConfigError` (a ValueError) naming the key and the choices; eval.py prints it
without a traceback and exits with status 2.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import logging
import math
import os
import pathlib
import re
from typing import Any, Callable, Mapping, Protocol, Sequence, runtime_checkable

import grain
import ml_collections
import numpy as np
import tqdm

from drivemvs_jax import batch as batch_lib
from drivemvs_jax import cli
from drivemvs_jax.data import depth_ranges
from drivemvs_jax import metrics as metrics_lib
from drivemvs_jax import paths
from drivemvs_jax import visualize
from drivemvs_jax.data import config as data_config_lib
from drivemvs_jax.data import pipeline
from drivemvs_jax.data import prompt_modes
from drivemvs_jax.data import sources as sources_lib
from drivemvs_jax.data.sources import base as sources_base
from drivemvs_jax.geometry import lidar as lidar_lib

_log = logging.getLogger(__name__)

BENCHMARK_SUITES = ("synthetic", "synthetic_day", "synthetic_dark", "synthetic_rain",
                    "synthetic_static", "clips", "kitti", "ddad", "waymo")
SWEEP_SUITES = ("beams", "occlusion")
# Suites that modify the batches of a benchmark suite (`NAME[:BASE]`).
PROMPT_SUITES = ("blind", "noprompt")
SUITES = BENCHMARK_SUITES + SWEEP_SUITES + PROMPT_SUITES
# `eval.synthetic.gt` -> the source's `gt`: dense rendered depth, or the full 64-beam sweep.
SYNTHETIC_GT_VIEWS = {"dense": "depth", "lidar64": "lidar"}

Arrays = Mapping[str, np.ndarray]


class EvalConfigError(ValueError):
  """A bad `config.eval` value or command-line choice; the message is one line naming it."""


# ------------------------------------------------------------------------------------------
# Predictors
# ------------------------------------------------------------------------------------------


@runtime_checkable
class Predictor(Protocol):
  """What evaluation and prediction run: `name` and `predict(arrays) -> outputs`.

  `arrays` is a numpy batch (DESIGN §3, no metadata). The outputs hold `depth [B,T,H,W]`
  float32 metres (any H, W: evaluation nearest-upsamples to the GT size) and optionally
  `depth_scales` and `logits`.
  """

  name: str

  def predict(self, arrays: Arrays) -> dict[str, np.ndarray]:
    ...


def make_eval_step(model, config: ml_collections.ConfigDict | None = None
                   ) -> Callable[[Any, Arrays], dict[str, Any]]:
  """A jitted `(variables, arrays) -> outputs` running `model.apply(variables, arrays, train=False)`.

  `config.eval.depth_range` 'mvsanywhere' or 'release' (`depth_ranges.MODEL_RANGE_RULES`) is
  passed as `depth_range_mode` and `config.eval.num_refinement_steps > 0` as
  `num_refinement_steps` to the model; otherwise only `train=False` is passed. The outputs are the model's entries named in
  `config.eval.output_keys` (default `('depth',)`): fewer device-to-host copies, no `aux`.
  """
  ecfg = eval_config(config)
  kwargs: dict[str, Any] = {}
  if ecfg.depth_range in depth_ranges.MODEL_RANGE_RULES:
    kwargs["depth_range_mode"] = ecfg.depth_range
  if int(ecfg.num_refinement_steps) > 0:
    kwargs["num_refinement_steps"] = int(ecfg.num_refinement_steps)
  keys = tuple(ecfg.output_keys) or ("depth",)

  def eval_step(variables, arrays):
    outputs = model.apply(variables, arrays, train=False, **kwargs)
    if "depth" not in outputs:
      raise KeyError(f"model outputs lack 'depth' (found {sorted(outputs)})")
    return {k: outputs[k] for k in keys if k in outputs}

  import jax  # pylint: disable=g-import-not-at-top
  return jax.jit(eval_step)


def check_devices(value: Any, key: str = "eval.devices",
                  error: type[ValueError] = EvalConfigError) -> int:
  """`value` as a device count (`eval.devices`, predict's `--devices`): 0 = auto, else >= 1."""
  if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
    raise error(f"{key}={value!r}: expected 0 (auto: every local device that divides the batch) "
                "or a number of local devices >= 1")
  return int(value)


def resolve_devices(requested: Any, batch_size: int | None = None, key: str = "eval.devices",
                    error: type[ValueError] = EvalConfigError) -> int:
  """How many of this process's local devices a batch of `batch_size` rows runs on.

  `requested` N >= 1: N (at most the local device count). 0 (auto): the most local devices
  that divide `batch_size` (every one with `batch_size` None): 8 devices and batches of 2 run
  on 2, of 12 on 6, of 16 on 8.
  """
  import jax  # pylint: disable=g-import-not-at-top
  n = check_devices(requested, key, error)
  local = jax.local_device_count()
  if n == 0:
    if batch_size is None:
      return local
    return max(k for k in range(1, local + 1) if int(batch_size) % k == 0)
  if n > local:
    raise error(f"{key}={n}: this process has {local} local {jax.default_backend()} "
                f"device(s); expected 0 (auto) or 1..{local}")
  return n


class DataParallelStep:
  """A jitted eval step run on fixed-size batches, data parallel over local devices.

  `step(variables, arrays) -> outputs` (`make_eval_step`) runs on N local devices, N =
  `devices` or, with 0 (auto), `resolve_devices(0, B)` of the first batch's B. On one device
  the step gets the host arrays, as it always did. On N > 1 it runs on the 1-D data mesh of
  the first N local devices (`train.sharding.local_data_mesh`): the variables replicated on it
  once (`NamedSharding(mesh, P())`), every batch split along its batch axis B over 'data'
  (`sharding.batch_sharding`: P(('data', 'fsdp')), fsdp = 1), so the same jitted step runs
  SPMD with B / N rows per device. Each batch is padded by repeating its last row to the
  largest batch seen, rounded up to a multiple of N, so the step compiles once per device
  count (and batch size); callers drop the padding rows.
  """

  def __init__(self, step: Callable[[Any, Arrays], Any], devices: int = 0, *,
               key: str = "eval.devices", error: type[ValueError] = EvalConfigError):
    self.step = step
    self._key, self._error = key, error
    requested = check_devices(devices, key, error)
    self.num_devices: int | None = (resolve_devices(requested, None, key, error) if requested
                                    else None)
    self.batch_size: int | None = None     # the padded batch B of every call
    self._mesh = None
    self._variables: Any = None            # the host variables last placed, and their copies
    self._placed: Any = None

  def __call__(self, variables: Any, inputs: Mapping[str, np.ndarray]) -> tuple[Any, int]:
    """(the step's outputs on the padded batch, unfetched, [B_padded, ...]; the real B)."""
    import jax  # pylint: disable=g-import-not-at-top
    b = int(next(iter(inputs.values())).shape[0])
    if self.num_devices is None:
      self.num_devices = resolve_devices(0, b, self._key, self._error)
    n = self.num_devices
    self.batch_size = -(-max(b, self.batch_size or 0) // n) * n
    pad = self.batch_size - b
    if pad:
      inputs = {k: np.concatenate([v, np.repeat(v[-1:], pad, axis=0)], axis=0)
                for k, v in inputs.items()}
    if n == 1:
      return self.step(variables, inputs), b
    from drivemvs_jax.train import sharding  # pylint: disable=g-import-not-at-top
    if self._mesh is None:
      self._mesh = sharding.local_data_mesh(n)
    if variables is not self._variables:
      self._placed = jax.device_put(variables, sharding.replicated(self._mesh))
      self._variables = variables
    arrays = jax.device_put(dict(inputs), sharding.batch_sharding(self._mesh))
    return self.step(self._placed, arrays), b


class ModelPredictor:
  """A Flax model with its variables as a `Predictor` (jitted, fixed batch shape).

  Only the model inputs of the batch contract (`batch.REQUIRED_KEYS`) go to the device, never
  the ground truth. A batch smaller than the first one seen (the eval split's last batch) is
  padded by repeating its last element, so the step compiles once, and the outputs trimmed.
  The batches run data parallel on `devices` local devices (default `eval.devices`; 0: the
  most local devices that divide the first batch; `DataParallelStep`).
  `uses_batch_range` is False when the model computes its own range (`eval.depth_range`
  'mvsanywhere' or 'release', then `model_range_rule`): frames.csv then logs no range for it,
  and that rule.
  """

  def __init__(self, model, variables, config: ml_collections.ConfigDict | None = None,
               name: str = "model", devices: int | None = None):
    self.model = model
    self.variables = variables
    self.name = name
    ecfg = eval_config(config)
    rule = ecfg.depth_range
    self.model_range_rule = rule if rule in depth_ranges.MODEL_RANGE_RULES else None
    self.uses_batch_range = self.model_range_rule is None
    self.devices = check_devices(ecfg.devices if devices is None else devices)
    self._step = make_eval_step(model, config)
    self._runner = DataParallelStep(self._step, self.devices)

  @property
  def num_devices(self) -> int | None:
    """The local devices the batches run on (None until the first batch under auto)."""
    return self._runner.num_devices

  def predict(self, arrays: Arrays) -> dict[str, np.ndarray]:
    import jax  # pylint: disable=g-import-not-at-top
    inputs = {k: np.asarray(arrays[k]) for k in batch_lib.REQUIRED_KEYS}
    outputs, b = self._runner(self.variables, inputs)
    outputs = jax.device_get(outputs)
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[:b], outputs)


def load_variables(workdir: str | os.PathLike, step: int | None = None):
  """Model variables of a training run (the latest checkpoint, or `step`) or of an exported
  weights folder (`python -m drivemvs_jax.convert --kind export`: model.safetensors +
  config.json; `step` then must be None or the exported step)."""
  workdir = paths.as_path(workdir)
  if not workdir.is_dir():
    raise FileNotFoundError(f"--workdir {workdir}: not a directory (expected a training run "
                            "or an exported weights folder)")
  from drivemvs_jax.convert import export  # pylint: disable=g-import-not-at-top
  if export.is_export_dir(workdir):
    return export.load_variables(workdir, step)
  from drivemvs_jax.train import checkpoint  # pylint: disable=g-import-not-at-top
  return checkpoint.restore_variables(str(workdir), step=step)


def run_model_config(workdir: str | os.PathLike, config: ml_collections.ConfigDict
                     ) -> ml_collections.ConfigDict:
  """The model config a run trained with: `W/config.json`'s `model`, else `config.model`.

  So that one evaluation can compare runs of different configs (e.g. configs/tiny.py and
  configs/mvsanywhere.py:size=tiny) under one `--config` (which then sets only the data and
  the evaluation).
  """
  from drivemvs_jax.train import checkpoint  # pylint: disable=g-import-not-at-top
  path = paths.as_path(workdir) / checkpoint.CONFIG_FILE
  if path.is_file():
    run_config = checkpoint.read_config(workdir)
    if not isinstance(run_config.get("model"), ml_collections.ConfigDict):
      raise KeyError(f"{path}: expected a training config with a 'model' section")
    return run_config.model
  if "model" not in config:
    raise KeyError(f"--workdir {workdir}: no config.json and config.model is missing: "
                   "evaluating a run needs its model config")
  return config.model


def build_model_predictor(workdir: str | os.PathLike, config: ml_collections.ConfigDict,
                          step: int | None = None, name: str | None = None) -> ModelPredictor:
  """`ModelPredictor` of a run's model (`run_model_config`) with the variables of `workdir`
  (a training run or an exported weights folder, `load_variables`)."""
  if not paths.as_path(workdir).is_dir():
    raise FileNotFoundError(f"--workdir {workdir}: not a directory (expected a training run "
                            "or an exported weights folder)")
  from drivemvs_jax.models import drivemvs  # pylint: disable=g-import-not-at-top
  model_config = run_model_config(workdir, config)
  if "model" in config and (json.loads(model_config.to_json()) !=
                            json.loads(config.model.to_json())):
    _log.info("%s: using the run's own model config (config.json), not --config's", workdir)
  model = drivemvs.build_model(model_config)
  resolve_devices(eval_config(config).devices)  # a bad count fails before the variables load
  variables = load_variables(workdir, step)
  name = name or paths.display_name(workdir) + (f"@{step}" if step is not None else "")
  return ModelPredictor(model, variables, config, name=name)


# ------------------------------------------------------------------------------------------
# Config
# ------------------------------------------------------------------------------------------


def default_eval_config() -> ml_collections.ConfigDict:
  """Defaults of `config.eval` (the module docstring lists what each key does)."""
  c = ml_collections.ConfigDict()
  c.suites = ("synthetic",)
  c.batch_size = 1
  c.devices = 0                     # local devices per batch; 0: the most that divide batch_size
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
  c.kitti_beams = 16
  c.ddad_root = ""
  c.ddad_beams = 16
  c.waymo_root = ""
  c.waymo_beams = 8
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
  """A copy of `config` with `data` and `eval` completed from the defaults."""
  config = ml_collections.ConfigDict() if config is None else copy.deepcopy(config)
  with config.unlocked():
    if "data" not in config:
      config.data = data_config_lib.default_data_config()
    if "eval" not in config:
      config.eval = default_eval_config()
    else:
      _fill_defaults(config.eval, default_eval_config())
  return config


def eval_config(config: ml_collections.ConfigDict | None) -> ml_collections.ConfigDict:
  """`config.eval` with defaults filled in."""
  return with_defaults(config).eval


def check_eval_config(config: ml_collections.ConfigDict | None) -> ml_collections.ConfigDict:
  """`config.eval` (defaults filled in) after checking the switches; EvalConfigError otherwise.

  Checked: `prompt_mode`, `depth_range`, `synthetic.gt`, `np_radius`, `tae_release_tolerance`,
  `devices` (its type; the count against the local devices when a model predictor is built).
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
  return ecfg


def load_config_file(spec: str) -> ml_collections.ConfigDict:
  """`path/to/config.py[:arg]` -> `get_config(arg)`: `cli.load_config_file`, the loader every
  command's `--config` shares."""
  return cli.load_config_file(spec)


# ------------------------------------------------------------------------------------------
# Degraded LiDAR (occlusion sweep): a reader hook around any LiDAR source
# ------------------------------------------------------------------------------------------

DEGRADED_READER = "eval_degraded_lidar"


class DegradedLidarSequence(sources_base.FrameSequence):
  """A sequence whose LiDAR sweeps are beam-downsampled, then occluded from the bottom up.

  The order matters: `keep_beams` of the sensor's beams are kept first (KITTI 64 -> 16), then
  the lowest `round(occlusion * keep_beams)` of those are removed (`lidar.occlude_bottom_up`).
  When the source's ground truth is the LiDAR itself (`gt_from_lidar`), the full sweep is
  projected at the frame's own resolution into `depth` first, so the ground truth stays
  complete (the pipeline then crops/resizes it with nearest). A sweep that loses every point
  is replaced by one point behind the camera, which projects nowhere.
  """

  def __init__(self, inner: sources_base.FrameSequence, keep_beams: int, occlusion: float,
               source_beams: int, gt_from_lidar: bool):
    self.inner = inner
    self.scene_id = inner.scene_id
    self.lidar_beams = inner.lidar_beams
    self.keep_beams = int(keep_beams)
    self.occlusion = float(occlusion)
    self.source_beams = int(inner.lidar_beams or source_beams)
    self.gt_from_lidar = bool(gt_from_lidar)

  def __len__(self) -> int:
    return len(self.inner)

  def poses(self) -> np.ndarray:
    return self.inner.poses()

  def frame_name(self, i: int) -> str:
    return self.inner.frame_name(i)

  def frame(self, i: int) -> sources_base.Frame:
    fr = dict(self.inner.frame(i))
    points = fr.get("lidar_points")
    if points is None:
      return fr
    where = self.frame_name(i)
    points = sources_base.check_lidar(points, where)
    cam_T_lidar = np.asarray(fr["cam_T_lidar"], np.float64)
    if self.gt_from_lidar:
      fr["depth"] = lidar_lib.lidar_to_prompt(points, cam_T_lidar, fr["K"],
                                              fr["image"].shape[:2])
    beams = self.source_beams
    if 0 < self.keep_beams < beams:
      points = lidar_lib.downsample_beams(points, self.keep_beams, beams)
      beams = self.keep_beams
    if self.occlusion > 0 and points.shape[0]:
      points = lidar_lib.occlude_bottom_up(points, self.occlusion, beams)
    if points.shape[0] == 0:
      behind = np.linalg.inv(cam_T_lidar) @ np.array([0.0, 0.0, -1000.0, 1.0])
      points = np.zeros((1, fr["lidar_points"].shape[1]), np.float32)
      points[0, :3] = behind[:3]
    fr["lidar_points"] = points.astype(np.float32)
    return fr


def _degraded_reader(cfg, split):
  inner_cfg = copy.deepcopy(cfg)
  with inner_cfg.unlocked():
    inner_cfg.reader = cfg.inner_reader
  return [DegradedLidarSequence(s, int(cfg.keep_beams), float(cfg.occlusion),
                                int(cfg.source_beams), bool(cfg.gt_from_lidar))
          for s in sources_lib.open_source(inner_cfg, split)]


sources_lib.READERS.setdefault(DEGRADED_READER, _degraded_reader)


# ------------------------------------------------------------------------------------------
# Suites
# ------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Setting:
  """One evaluated configuration: a data config plus an optional batch post-processing.

  Attributes:
    suite: the suite name as requested (e.g. 'beams:kitti').
    label: the sweep setting ('' for plain suites), e.g. '16' or '0.25'.
    data_config: the data pipeline config whose eval split is read.
    postprocess: `arrays -> arrays` applied to every batch after the prompt mode and the depth
      range, before the predictors; a `SuitePromptMode` (blind, noprompt) also reports the
      range rule it used.
    sweep_key / sweep_value: the swept quantity ('beams' / 16), or None.
  """
  suite: str
  label: str
  data_config: ml_collections.ConfigDict
  postprocess: Callable[[dict[str, np.ndarray]], dict[str, np.ndarray]] | None = None
  sweep_key: str | None = None
  sweep_value: float | None = None


def _kitti_drives(ecfg) -> tuple[str, ...]:
  root = pathlib.Path(ecfg.kitti_root) if ecfg.kitti_root else None
  if root is None or not root.is_dir():
    raise FileNotFoundError(
        f"suite 'kitti': eval.kitti_root={ecfg.kitti_root!r} is not a directory; expected the "
        "KITTI raw root holding <date>/<date>_drive_XXXX_sync/ and the calib_*.txt files")
  split = pathlib.Path(ecfg.kitti_split) if ecfg.kitti_split else root / "splits" / "val.txt"
  if not split.is_file():
    raise FileNotFoundError(
        f"suite 'kitti': split file {split} not found; expected one drive folder name per line "
        "(e.g. 2011_09_26_drive_0002_sync): the 13 drives of KITTI depth completion's "
        f"data_depth_annotated/val/ (`ls data_depth_annotated/val > {split}`), or set "
        "eval.kitti_split")
  drives = tuple(line.strip() for line in split.read_text().splitlines()
                 if line.strip() and not line.startswith("#"))
  if not drives:
    raise ValueError(f"suite 'kitti': split file {split} lists no drives")
  for drive in drives:
    if not list(root.glob(f"*/{drive}")):
      raise FileNotFoundError(f"suite 'kitti': drive {drive} (listed in {split}) not found as "
                              f"{root}/<date>/{drive}")
  return drives


def _clip_root(suite: str, key: str, root: str, hint: str) -> str:
  if not root or not pathlib.Path(root).is_dir():
    raise FileNotFoundError(f"suite {suite!r}: eval.{key}={root!r} is not a directory; {hint}")
  return root


def _base_source(name: str, config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """The source config of a benchmark suite."""
  ecfg, dcfg = config.eval, config.data
  sc = data_config_lib.source_config
  if name.startswith("synthetic"):
    cond = name[len("synthetic_"):] if name != "synthetic" else ""
    if cond and cond not in data_config_lib.SYNTHETIC_CONDITIONS:
      raise EvalConfigError(f"suite {name!r}: unknown condition {cond!r}; expected one of "
                       f"{data_config_lib.SYNTHETIC_CONDITIONS}")
    render_hw = tuple(int(v) for v in ecfg.synthetic.render_hw)
    if not all(render_hw):
      render_hw = tuple(int(v) for v in dcfg.image_hw)
    if ecfg.synthetic.gt not in SYNTHETIC_GT_VIEWS:
      raise EvalConfigError(f"eval.synthetic.gt={ecfg.synthetic.gt!r}: expected one of "
                            f"{', '.join(SYNTHETIC_GT_VIEWS)}")
    # gt='lidar': the frame's whole sweep (all 64 beams) projected into the reference view.
    return sc("synthetic", num_sequences=int(ecfg.synthetic.num_sequences),
              num_frames=int(ecfg.synthetic.num_frames), image_hw=render_hw,
              conditions=(cond,) if cond else data_config_lib.SYNTHETIC_CONDITIONS,
              beams=int(ecfg.synthetic.beams), prompt="lidar",
              gt=SYNTHETIC_GT_VIEWS[ecfg.synthetic.gt])
  if name == "clips":
    root = _clip_root(name, "clips_dir", ecfg.clips_dir,
                      "expected a clip folder or a folder of clip folders (DESIGN §8)")
    return sc("clip", root=root, beams=int(ecfg.clips_beams), prompt=ecfg.clips_prompt,
              gt=ecfg.clips_gt, source_beams=int(ecfg.clips_source_beams))
  if name == "kitti":
    return sc("kitti_raw", root=ecfg.kitti_root, beams=int(ecfg.kitti_beams), source_beams=64,
              prompt="lidar", gt="lidar", scenes=_kitti_drives(ecfg))
  if name == "ddad":
    root = _clip_root(name, "ddad_root", ecfg.ddad_root,
                      "expected the val scenes exported with `python -m "
                      "drivemvs_jax.data.export_ddad --split val --out ROOT`")
    return sc("ddad", root=root, beams=int(ecfg.ddad_beams), source_beams=128, prompt="lidar",
              gt="lidar")
  if name == "waymo":
    root = _clip_root(name, "waymo_root", ecfg.waymo_root,
                      "expected the validation segments exported with `python -m "
                      "drivemvs_jax.data.export_waymo --out ROOT`")
    return sc("waymo", root=root, beams=int(ecfg.waymo_beams), source_beams=64, prompt="lidar",
              gt="lidar")
  raise EvalConfigError(f"suite {name!r}: expected one of {SUITES} (sweeps as NAME or "
                        "NAME:BASE)")


def _data_config(config: ml_collections.ConfigDict, source: ml_collections.ConfigDict
                 ) -> ml_collections.ConfigDict:
  data = copy.deepcopy(config.data)
  ecfg = config.eval
  with data.unlocked():
    # The source's key becomes `meta["source"]` (the CSV's source column).
    name = source.get("inner_reader", source.reader)
    data.eval_sources = ml_collections.ConfigDict({name: source})
    data.batch_size = int(ecfg.batch_size)
    data.worker_count = int(ecfg.worker_count)
    data.depth_range.eval = "fixed" if ecfg.depth_range == "fixed" else "prompt"
  return data


def with_prompt_mode(arrays: Arrays, mode: str) -> dict[str, np.ndarray]:
  """The batch with `prompt [B,T,V,H,W]` under prompt mode `mode` (other keys shared)."""
  out = dict(arrays)
  out["prompt"] = prompt_modes.apply_prompt_mode(np.asarray(arrays["prompt"]), mode, view_axis=2)
  return out


def recompute_depth_range(arrays: Arrays, data_config, rule: str | None = None
                          ) -> dict[str, np.ndarray]:
  """Re-derives `depth_range` from the batch's (changed) prompts with `rule`
  (`depth_ranges.RANGE_RULES`; default the data config's eval rule)."""
  out = dict(arrays)
  out["depth_range"], _ = depth_ranges.batch_depth_ranges(
      arrays, rule or data_config.depth_range.eval, data_config)
  return out


@dataclasses.dataclass
class SuitePromptMode:
  """A suite's own prompt mode, applied on top of `eval.prompt_mode` (blind, noprompt).

  Attributes:
    mode: the prompt mode (PROMPT_MODES).
    keep_range: keep the batch's depth range (noprompt: it still comes from the prompts);
      otherwise it is re-derived with `rule` from the prompts that are left (blind).
    data_config: the setting's data config (fixed range and clamp of the range rules).
    rule: the depth-range rule (`eval.depth_range`).
  """
  mode: str
  keep_range: bool
  data_config: Any = None
  rule: str = "prompt"

  def apply(self, arrays: Arrays) -> tuple[dict[str, np.ndarray], list[str] | None]:
    """(the changed batch, the range rule used per clip or None when the range was kept)."""
    out = with_prompt_mode(arrays, self.mode)
    if self.keep_range:
      return out, None
    out["depth_range"], used = depth_ranges.batch_depth_ranges(out, self.rule,
                                                                   self.data_config)
    return out, used

  def __call__(self, arrays: Arrays) -> dict[str, np.ndarray]:
    return self.apply(arrays)[0]


def blind_reference(arrays: Arrays, data_config, rule: str | None = None
                    ) -> dict[str, np.ndarray]:
  """The batch in prompt mode src_only (the reference view's prompt removed) with the depth
  range re-derived from the sources' prompts, as a blind camera would get it."""
  return SuitePromptMode("src_only", False, data_config,
                         rule or data_config.depth_range.eval)(arrays)


def no_prompts(arrays: Arrays) -> dict[str, np.ndarray]:
  """The batch in prompt mode none (every prompt removed); the depth range is left as it was."""
  return SuitePromptMode("none", True)(arrays)


def _split_suite(name: str, ecfg) -> tuple[str, str]:
  kind, _, base = name.partition(":")
  if kind in SWEEP_SUITES + PROMPT_SUITES:
    base = base or ecfg.sweep_base
    if base not in BENCHMARK_SUITES:
      raise EvalConfigError(f"suite {name!r}: base {base!r} must be one of {BENCHMARK_SUITES}")
    return kind, base
  if base:
    raise EvalConfigError(f"suite {name!r}: only {SWEEP_SUITES + PROMPT_SUITES} take ':BASE'")
  return kind, ""


def suite_settings(name: str, config: ml_collections.ConfigDict) -> list[Setting]:
  """The settings evaluated for suite `name` (one for benchmarks, one per value for sweeps)."""
  config = with_defaults(config)
  ecfg = config.eval
  kind, base = _split_suite(name, ecfg)
  if kind in BENCHMARK_SUITES:
    return [Setting(name, "", _data_config(config, _base_source(kind, config)))]
  src = _base_source(base, config)
  if kind == "blind":
    data = _data_config(config, src)
    return [Setting(name, "", data, SuitePromptMode("src_only", False, data, ecfg.depth_range))]
  if kind == "noprompt":
    return [Setting(name, "", _data_config(config, src), SuitePromptMode("none", True))]
  settings = []
  if kind == "beams":
    for beams in ecfg.beams_sweep:
      s = copy.deepcopy(src)
      s.beams = 0 if int(beams) >= int(s.source_beams) else int(beams)
      settings.append(Setting(name, str(int(beams)), _data_config(config, s), None, "beams",
                              int(beams)))
  elif kind == "occlusion":
    for ratio in ecfg.occlusion_sweep:
      if not 0.0 <= float(ratio) <= 1.0:
        raise ValueError(f"eval.occlusion_sweep: ratio {ratio} not in [0, 1]")
      s = copy.deepcopy(src)
      with s.unlocked():
        s.inner_reader = s.reader
        s.reader = DEGRADED_READER
        s.keep_beams = int(s.beams)
        s.occlusion = float(ratio)
        s.gt_from_lidar = s.gt == "lidar"
        s.gt = "depth" if s.gt == "lidar" else s.gt
        s.beams = 0
      settings.append(Setting(name, f"{float(ratio):g}", _data_config(config, s), None,
                              "occlusion", float(ratio)))
  return settings


# ------------------------------------------------------------------------------------------
# The evaluation loop
# ------------------------------------------------------------------------------------------


class _TaeTracker:
  """Streaming TAEs over consecutive reference frames of each scene (one predictor, one mode).

  Consecutive means the same scene and frame id + stride (pairs may span two clips). Per pair:
  * `metrics.temporal_alignment_error` of the two frames (VDA-style, the mean of both
    directions); a scene's TAE is the mean over its pairs, i.e. VDA's sum / (2 (N - 1)) over
    the scene, and scenes count equally;
  * `metrics.release_tae_pair` without and with `tolerance` (the release's corrected TAE,
    frame a's K, b_T_a = cam_T_world_b inv(cam_T_world_a)); as the release, these are averaged
    over all pairs of the setting, pairs without a comparable pixel skipped.
  K is scaled to the prediction's size when it differs from the batch's.
  """

  def __init__(self, scene_poses: Mapping[str, np.ndarray], stride: int,
               tolerance: float = metrics_lib.RELEASE_TAE_TOLERANCE):
    self.scene_poses = scene_poses
    self.stride = stride
    self.tolerance = float(tolerance)
    self.last = None
    self.pairs: dict[str, list[float]] = {}
    self.release: list[tuple[str, float | None, float | None]] = []

  def add(self, scene: str, frame_id: int, depth: np.ndarray, K: np.ndarray):
    poses = self.scene_poses.get(scene)
    if poses is None:
      return
    pose = poses[frame_id]
    last = self.last
    if last is not None and last[0] == scene and frame_id == last[1] + self.stride:
      tae = metrics_lib.temporal_alignment_error(np.stack([last[2], depth]),
                                                 np.stack([last[3], K]), np.stack([last[4], pose]))
      self.pairs.setdefault(scene, []).append(tae)
      b_T_a = pose @ np.linalg.inv(last[4])
      plain = metrics_lib.release_tae_pair(last[2], depth, last[3], b_T_a)
      tol = metrics_lib.release_tae_pair(last[2], depth, last[3], b_T_a, self.tolerance)
      self.release.append((f"{scene}#{frame_id}", plain, tol))
    self.last = (scene, frame_id, depth, K, pose)

  def finish(self, acc: metrics_lib.MetricAccumulator):
    for scene, values in self.pairs.items():
      acc.add_tae(scene, float(np.mean(values)))
    # One entry per pair: the accumulator's mean over entries is the release's mean over pairs.
    for pair, plain, tol in self.release:
      acc.add_tae(pair, None if plain is None else 100.0 * plain, key="tae_release")
      acc.add_tae(pair, None if tol is None else 100.0 * tol, key="tae_release_tol")


def _scale_K(K: np.ndarray, from_hw: tuple[int, int], to_hw: tuple[int, int]) -> np.ndarray:
  """`[3,3]` intrinsics of an `from_hw` image rescaled to `to_hw` (pixel-centre convention)."""
  if tuple(from_hw) == tuple(to_hw):
    return K
  out = np.array(K, np.float64, copy=True)
  out[0] *= to_hw[1] / from_hw[1]
  out[1] *= to_hw[0] / from_hw[0]
  out[2] = (0.0, 0.0, 1.0)
  return out


def _scene_poses(data_config) -> dict[str, np.ndarray]:
  entries = pipeline.build_entries(data_config, "eval")
  return {seq.scene_id: np.asarray(seq.poses(), np.float64)
          for e in entries for seq in e["sequences"]}


def _summary_json(summary: Mapping[str, Any]) -> dict[str, Any]:
  out: dict[str, Any] = {"MAE": summary["mae"], "AbsRel": summary["abs_rel"],
                         "tau": summary["tau"]}
  if "mae_np" in summary:
    out.update({"MAE_np": summary["mae_np"], "AbsRel_np": summary["abs_rel_np"],
                "tau_np": summary["tau_np"]})
  if "tae" in summary:
    out["TAE"] = summary["tae"]          # VDA-style; the key is kept for compatibility
    out["TAE_vda"] = summary["tae"]
  if "tae_release" in summary:
    out["TAE_release"] = summary["tae_release"]
    out["TAE_release_tol"] = summary.get("tae_release_tol")
    out["TAE_release_pairs"] = int(summary.get("num_sequences_tae_release", 0))
  out["frames"] = int(summary["num_images"])
  out["frames_skipped"] = int(summary["num_images_skipped"])
  if "num_images_np" in summary:
    out["frames_np"] = int(summary["num_images_np"])
  out["sequences"] = int(summary.get("num_sequences", 0))
  for k in ("delta2", "delta3", "rmse", "sq_rel"):
    out[k] = summary[k]
  return out


def _check_output(name: str, suite: str, out: Mapping[str, Any], shape: tuple[int, ...]
                  ) -> np.ndarray:
  if "depth" not in out:
    raise KeyError(f"predictor {name!r} ({suite}): outputs lack 'depth' (found {sorted(out)})")
  depth = np.asarray(out["depth"], np.float32)
  if depth.ndim != 4 or depth.shape[:2] != tuple(shape[:2]):
    raise ValueError(f"predictor {name!r} ({suite}): depth expected [B,T,h,w] with B,T = "
                     f"{tuple(shape[:2])}, found {depth.shape}")
  if not np.all(np.isfinite(depth)):
    raise FloatingPointError(f"predictor {name!r} ({suite}): depth has non-finite values")
  return depth


def _safe_name(text: str) -> str:
  return re.sub(r"[^A-Za-z0-9._-]+", "_", str(text)).strip("_") or "x"


def _upscale(tile: np.ndarray, factor: int) -> np.ndarray:
  if factor <= 1:
    return tile
  return np.repeat(np.repeat(tile, factor, axis=0), factor, axis=1)


def _picture(arrays: Arrays, b: int, t: int, preds: Mapping[str, np.ndarray],
             frame_metrics: Mapping[str, Mapping[str, float]], ecfg, title: str) -> np.ndarray:
  """image | prompt | GT, then per predictor depth | error | numbers (fixed scales)."""
  vis_range = tuple(float(v) for v in ecfg.vis_depth_range)
  gt = np.asarray(arrays["depth"][b, t])
  h, w = gt.shape
  factor = max(1, int(math.ceil(200 / w)))
  up = lambda x: _upscale(x, factor)  # noqa: E731
  image = visualize.to_uint8_rgb(np.asarray(arrays["images"][b, t, 0]))
  rows = [[visualize.label(up(image), title[:40]),
           visualize.label(up(visualize.prompt_overlay(image, arrays["prompt"][b, t, 0],
                                                       vis_range)), "prompt (reference)"),
           visualize.label(up(visualize.colourise_depth(gt, vis_range)), "ground truth")]]
  for name, depth in preds.items():
    d = np.asarray(depth[b, t])
    if d.shape != gt.shape:
      d = metrics_lib.nearest_resize(d, gt.shape)
    m = frame_metrics[name]
    rows.append([
        visualize.label(up(visualize.colourise_depth(d, vis_range)), f"{name}"[:30]),
        visualize.label(up(visualize.colourise_error(d, gt, float(ecfg.vis_error_max))),
                        f"|d-gt|/gt, 0-{100 * float(ecfg.vis_error_max):g}%"),
        visualize.label(visualize.text_tile(
            [name[:26], f"AbsRel {m['abs_rel']:.2f} %", f"MAE {m['mae']:.3f} m",
             f"tau {m['tau']:.1f} %"], (h * factor, w * factor)), "frame metrics")])
  sheet = visualize.grid(rows)
  bar = visualize.depth_colour_bar(sheet.shape[1], vis_range)
  return visualize.grid([[sheet], [visualize.label(bar, f"depth (m), inverse scale "
                                                   f"{vis_range[0]:g}-{vis_range[1]:g}")]])


def suite_key(suite: str, mode: str, prompt_mode: str) -> str:
  """The results key of `suite` in `mode`: the suite itself under the default `both`, else
  `suite[mode]` (every mode of `all` tagged, `both` included)."""
  return suite if prompt_mode == "both" else f"{suite}[{mode}]"


def prepare_batch(arrays: Arrays, mode: str, setting: Setting, rule: str
                  ) -> tuple[dict[str, np.ndarray], list[str]]:
  """The batch the predictors get in prompt `mode` (module docstring, steps 1-3) and the range
  rule used per clip."""
  out = with_prompt_mode(arrays, mode)
  out["depth_range"], used = depth_ranges.batch_depth_ranges(out, rule, setting.data_config)
  post = setting.postprocess
  if isinstance(post, SuitePromptMode):
    out, post_used = post.apply(out)
    used = post_used or used
  elif post is not None:
    out = post(dict(out))
  return out, used


def evaluate_setting(predictors: Mapping[str, Predictor], setting: Setting,
                     config: ml_collections.ConfigDict, out_dir: os.PathLike,
                     csv_acc: metrics_lib.MetricAccumulator, progress: bool = True
                     ) -> dict[str, dict[str, dict[str, Any]]]:
  """Runs every predictor over one setting in every prompt mode of `eval.prompt_mode`.

  Returns:
    `{mode: {predictor: metrics json}}`.
  """
  ecfg = check_eval_config(config)
  modes = prompt_modes.eval_modes(ecfg.prompt_mode)
  rule = ecfg.depth_range
  np_radius = int(ecfg.np_radius)
  data_cfg = setting.data_config
  ds = pipeline.make_dataset(data_cfg, "eval", seed=int(ecfg.seed))
  num_batches = len(ds)
  per_batch = int(data_cfg.batch_size) * int(data_cfg.frames_per_clip)
  if int(ecfg.max_frames) > 0:
    num_batches = min(num_batches, -(-int(ecfg.max_frames) // per_batch))
  ds = ds[:num_batches]
  iterator = ds.to_iter_dataset(grain.ReadOptions(num_threads=int(ecfg.read_threads),
                                                  prefetch_buffer_size=2))
  accs = {m: {name: metrics_lib.MetricAccumulator() for name in predictors} for m in modes}
  scene_poses = _scene_poses(data_cfg) if ecfg.tae and int(data_cfg.frames_per_clip) else {}
  taes = {m: {name: _TaeTracker(scene_poses, int(data_cfg.frame_stride),
                                float(ecfg.tae_release_tolerance)) for name in predictors}
          for m in modes}
  num_pics = int(ecfg.num_pictures)
  picture_batches = set(np.unique(np.round(np.linspace(0, num_batches - 1, num_pics)).astype(
      int)).tolist()) if num_pics > 0 and num_batches else set()
  desc = setting.suite + (f" {setting.sweep_key}={setting.label}" if setting.label else "")
  for i, batch in enumerate(tqdm.tqdm(iterator, total=num_batches, desc=desc,
                                      disable=not progress, leave=False)):
    batch_arrays, meta = pipeline.split_batch(batch)
    gt = batch_arrays["depth"]
    b_size, t_size = gt.shape[:2]
    frame_ids = np.asarray(meta["frame_ids"])
    base_rows = []
    for b in range(b_size):
      for t in range(t_size):
        base_rows.append({"suite": setting.suite, "setting": setting.label,
                          "source": str(meta["source"][b]), "scene": str(meta["scene"][b]),
                          "frame": int(frame_ids[b, t, 0]), "t": t, "clip": int(meta["clip"][b]),
                          "condition": str(meta["condition"][b])})
    for mode in modes:
      key = suite_key(setting.suite, mode, ecfg.prompt_mode)
      mode_desc = desc + ("" if ecfg.prompt_mode == "both" else f" [{mode}]")
      arrays, used = prepare_batch(batch_arrays, mode, setting, rule)
      batch_lib.validate_batch(arrays, require_depth=True)
      ranges = np.asarray(arrays["depth_range"], np.float64)
      ref_prompt = np.asarray(arrays["prompt"][:, :, 0])
      preds, per_image = {}, {}
      for name, predictor in predictors.items():
        depth = _check_output(name, mode_desc, predictor.predict(arrays), gt.shape)
        m = metrics_lib.depth_metrics(depth, gt)
        m.update(metrics_lib.depth_metrics_np(depth, gt, prompt=ref_prompt, radius=np_radius))
        own_range = getattr(predictor, "uses_batch_range", True)
        rows = [dict(r, predictor=name, prompt_mode=mode,
                     d_min=float(ranges[j // t_size, 0]) if own_range else float("nan"),
                     d_max=float(ranges[j // t_size, 1]) if own_range else float("nan"),
                     range_rule=(used[j // t_size] if own_range
                                 else getattr(predictor, "model_range_rule", None) or rule))
                for j, r in enumerate(base_rows)]
        accs[mode][name].add(m, rows)
        csv_acc.add(m, rows)
        preds[name], per_image[name] = depth, m
        if scene_poses:
          for b in range(b_size):
            for t in range(t_size):
              K = _scale_K(np.asarray(arrays["K"][b, t, 0], np.float64), gt.shape[2:],
                           depth.shape[2:])
              taes[mode][name].add(base_rows[b * t_size + t]["scene"],
                                   base_rows[b * t_size + t]["frame"], depth[b, t], K)
      if i in picture_batches:
        pic_dir = out_dir / "pictures" / _safe_name(key)
        if setting.label:
          pic_dir = pic_dir / _safe_name(setting.label)
        fm = {name: {k: float(per_image[name][k][0, 0]) for k in ("abs_rel", "mae", "tau")}
              for name in predictors}
        first = base_rows[0]
        title = f"{first['scene']} #{first['frame']}" + (
            "" if ecfg.prompt_mode == "both" else f" [{mode}]")
        visualize.write_rgb(pic_dir / f"{_safe_name(first['scene'])}_{first['frame']:06d}.png",
                            _picture(arrays, 0, 0, preds, fm, ecfg, title))
  results: dict[str, dict[str, dict[str, Any]]] = {}
  for mode in modes:
    results[mode] = {}
    for name in predictors:
      taes[mode][name].finish(accs[mode][name])
      summary = _summary_json(accs[mode][name].summary())
      summary["prompt_mode"] = mode
      summary["depth_range"] = rule
      if setting.sweep_key:
        summary[setting.sweep_key] = setting.sweep_value
      results[mode][name] = summary
  return results


def _nest(results: Mapping[str, Mapping[str, Mapping[str, Any]]], sweeps: Mapping[str, bool],
          predictor_names: Sequence[str]) -> dict[str, Any]:
  """results[suite][label][predictor] -> the metrics.json nesting (module docstring)."""
  single = len(predictor_names) == 1
  out: dict[str, Any] = {}
  for suite, by_label in results.items():
    if single:
      p = predictor_names[0]
      out[suite] = ({label: r[p] for label, r in by_label.items()} if sweeps[suite]
                    else by_label[""][p])
    else:
      out[suite] = {p: ({label: r[p] for label, r in by_label.items()} if sweeps[suite]
                        else by_label[""][p]) for p in predictor_names}
  return out


def _fmt(value: Any, digits: int) -> str:
  return "-" if value is None else f"{value:.{digits}f}"


def comparison_table(results: Mapping[str, Mapping[str, Mapping[str, Any]]],
                     sweep_keys: Mapping[str, str | None]) -> str:
  """Markdown table: one row per (suite key, setting, predictor).

  `_np` columns: away from the reference prompts; TAE VDA: `TAE` (VDA-style); TAE rel. / rel.
  tol: the release's corrected TAE without / with its 0.25 tolerance.
  """
  lines = ["| suite | predictor | MAE (m) | AbsRel (%) | τ<1.25 (%) | MAE_np (m) | "
           "AbsRel_np (%) | τ_np (%) | TAE VDA (%) | TAE rel. (%) | TAE rel. tol (%) | frames |",
           "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
  for suite, by_label in results.items():
    for label, by_pred in by_label.items():
      name = suite if not label else f"{suite} {sweep_keys[suite]}={label}"
      for pred, m in by_pred.items():
        lines.append(f"| {name} | {pred} | {_fmt(m['MAE'], 3)} | {_fmt(m['AbsRel'], 2)} | "
                     f"{_fmt(m['tau'], 2)} | {_fmt(m.get('MAE_np'), 3)} | "
                     f"{_fmt(m.get('AbsRel_np'), 2)} | {_fmt(m.get('tau_np'), 2)} | "
                     f"{_fmt(m.get('TAE'), 3)} | {_fmt(m.get('TAE_release'), 3)} | "
                     f"{_fmt(m.get('TAE_release_tol'), 3)} | {m['frames']} |")
  return "\n".join(lines)


def run_evaluation(predictors: Mapping[str, Predictor], suites: Sequence[str],
                   config: ml_collections.ConfigDict | None, out_dir: str | os.PathLike, *,
                   progress: bool = True, print_table: bool = True) -> dict[str, Any]:
  """Evaluates every predictor on every suite; writes the outputs (module docstring).

  Args:
    predictors: name -> Predictor (names become the predictor keys and CSV values).
    suites: suite names (`SUITES`, sweeps optionally as 'NAME:BASE'); each runs in every mode
      of `eval.prompt_mode`.
    config: the experiment config (`data`, optional `eval`, `model`); None for the defaults.
    out_dir: output folder (created); nothing is written elsewhere.
    progress: tqdm progress bars.
    print_table: print the markdown comparison table.

  Returns:
    The metrics.json dict.
  """
  if not predictors:
    raise ValueError("run_evaluation: no predictors")
  for name, p in predictors.items():
    if not isinstance(p, Predictor):
      raise TypeError(f"predictor {name!r}: expected a name and predict(arrays), found "
                      f"{type(p).__name__}")
  config = with_defaults(config)
  ecfg = check_eval_config(config)
  modes = prompt_modes.eval_modes(ecfg.prompt_mode)
  suites = list(suites) or list(ecfg.suites)
  out = paths.as_path(out_dir)     # any epath: --out gs://bucket/eval works
  out.mkdir(parents=True, exist_ok=True)
  all_settings = {suite: suite_settings(suite, config) for suite in suites}  # fail early
  csv_acc = metrics_lib.MetricAccumulator()
  results: dict[str, dict[str, dict[str, Any]]] = {}
  sweep_keys = {}
  for suite, settings in all_settings.items():
    by_label = {setting.label: evaluate_setting(predictors, setting, config, out, csv_acc,
                                                progress) for setting in settings}
    for mode in modes:
      key = suite_key(suite, mode, ecfg.prompt_mode)
      results[key] = {label: by_mode[mode] for label, by_mode in by_label.items()}
      sweep_keys[key] = settings[0].sweep_key
      if settings[0].sweep_key:
        labels = [s.label for s in settings]
        series = {p: [results[key][lab][p]["AbsRel"] for lab in labels] for p in predictors}
        x_title = ("LiDAR beams" if settings[0].sweep_key == "beams"
                   else "occlusion ratio (bottom-up)")
        visualize.write_rgb(out / f"{_safe_name(key)}.png", visualize.line_plot(
            series, labels, title=f"AbsRel vs {settings[0].sweep_key} ({key})", x_title=x_title,
            y_title="AbsRel (%)"))
  names = list(predictors)
  nested = _nest(results, {s: bool(k) for s, k in sweep_keys.items()}, names)
  (out / "metrics.json").write_text(json.dumps(nested, indent=1))
  csv_acc.write_csv(out / "frames.csv")
  table = comparison_table(results, sweep_keys)
  (out / "metrics.md").write_text(table + "\n")
  (out / "eval_config.json").write_text(config.eval.to_json(indent=1))
  if print_table:
    print(table)
  return nested


# ------------------------------------------------------------------------------------------
# Command-line entry (eval.py)
# ------------------------------------------------------------------------------------------


def build_predictors(config: ml_collections.ConfigDict, workdirs: Sequence[str] = (),
                     baselines: Sequence[str] = (), step: int | None = None
                     ) -> dict[str, Predictor]:
  """Predictors for `--workdir`s (checkpointed models) and `--baseline`s, with unique names."""
  from drivemvs_jax import baselines as baselines_lib  # pylint: disable=g-import-not-at-top
  predictors: dict[str, Predictor] = {}

  def add(p):
    name, k = p.name, 2
    while name in predictors:
      name, k = f"{p.name}_{k}", k + 1
    p.name = name
    predictors[name] = p

  for w in workdirs:
    add(build_model_predictor(w, config, step))
  for b in baselines:
    try:
      add(baselines_lib.make_baseline(b))
    except ValueError as e:
      raise EvalConfigError(f"--{e}") from None
  if not predictors:
    raise EvalConfigError("nothing to evaluate: give --workdir and/or --baseline")
  return predictors


def main(config: ml_collections.ConfigDict | None, out: str, workdirs: Sequence[str] = (),
         baselines: Sequence[str] = (), suites: Sequence[str] = (), step: int | None = None,
         progress: bool = True) -> dict[str, Any]:
  """What `eval.py` runs: build the predictors, evaluate, write `out`."""
  config = with_defaults(config)
  check_eval_config(config)  # bad switches fail before any checkpoint is loaded
  predictors = build_predictors(config, workdirs, baselines, step)
  return run_evaluation(predictors, suites or tuple(config.eval.suites), config, out,
                        progress=progress)


__all__ = [
    "BENCHMARK_SUITES", "DataParallelStep", "DegradedLidarSequence", "EvalConfigError",
    "ModelPredictor", "Predictor",
    "SUITES", "SWEEP_SUITES", "SYNTHETIC_GT_VIEWS", "Setting", "SuitePromptMode",
    "blind_reference", "no_prompts", "build_model_predictor", "build_predictors",
    "check_devices", "check_eval_config", "comparison_table", "default_eval_config", "eval_config",
    "evaluate_setting", "load_config_file", "load_variables", "main", "run_model_config",
    "make_eval_step", "prepare_batch", "recompute_depth_range", "resolve_devices",
    "run_evaluation", "suite_key",
    "suite_settings", "with_defaults", "with_prompt_mode",
]
