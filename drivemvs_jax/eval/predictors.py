"""Predictors: the `Predictor` protocol, Flax models behind a jitted data-parallel step, and
loading a run's variables and model config.

Anything with a `name` and `predict(arrays) -> {"depth": [B,T,H,W] float32 metres, ...}` (the
`Predictor` protocol; `arrays` is a numpy batch, DESIGN §3). `ModelPredictor` wraps a Flax
model and its variables behind a jitted `make_eval_step`; `drivemvs_jax.baselines` has the
prompt-densification baselines (`densify_nearest`, `densify_linear`) and `constant` / `oracle`.

Devices: a model's batches run data parallel over `eval.devices` local devices (0, the
default: the most local devices that divide `eval.batch_size`, so batches of 8 use all of an
8-GPU host and the default batch of 1 uses one device; N: exactly N, each batch padded to a
multiple of N). The batch of clips is split along its batch axis over the 'data' axis of an
N x 1 x 1 mesh (`train.sharding.local_data_mesh`, `batch_sharding`), the variables are
replicated (`NamedSharding(mesh, P())`) and the one jitted step runs on all N
(`DataParallelStep`); the metrics equal the single-device run's to float32 rounding. On one
device nothing changes.
"""

from __future__ import annotations

import json
import logging
import os
from typing import Any, Callable, Mapping, Protocol, Sequence, runtime_checkable

import ml_collections
import numpy as np

from drivemvs_jax import batch as batch_lib
from drivemvs_jax import paths
from drivemvs_jax.data import depth_ranges
from drivemvs_jax.eval.config import (EvalConfigError, check_devices, eval_config,
                                      inference_dtype)

_log = logging.getLogger(__name__)

Arrays = Mapping[str, np.ndarray]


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
  """A jitted `(variables, arrays) -> outputs`: `model.apply(variables, arrays, train=False)`.

  `config.eval.depth_range` 'mvsanywhere' or 'release' (`depth_ranges.MODEL_RANGE_RULES`) is
  passed as `depth_range_mode` and `config.eval.num_refinement_steps > 0` as
  `num_refinement_steps` to the model; otherwise only `train=False` is passed. The outputs are
  the model's entries named in `config.eval.output_keys` (default `('depth',)`): fewer
  device-to-host copies, no `aux`.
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


def inference_model_config(model_config: ml_collections.ConfigDict,
                           config: ml_collections.ConfigDict | None,
                           backend: str | None = None) -> ml_collections.ConfigDict:
  """`model_config` with the compute dtype `eval.dtype` asks for (`inference_dtype`: 'auto' is
  bfloat16 on GPU/TPU and the run's own `model.dtype` on CPU); the same object when that is
  already its dtype. What `eval.py`, `predict` and `drivemvs_jax.load` build their model from."""
  requested = eval_config(config).dtype
  own = model_config.get("dtype", "float32")
  dtype = inference_dtype(requested, own, backend)
  if own == dtype:
    return model_config
  model_config = model_config.copy_and_resolve_references()
  with model_config.unlocked():
    model_config.dtype = dtype
  _log.info("eval.dtype=%s: the model computes in %s (parameters float32)", requested, dtype)
  return model_config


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
  model = drivemvs.build_model(inference_model_config(model_config, config))
  resolve_devices(eval_config(config).devices)  # a bad count fails before the variables load
  variables = load_variables(workdir, step)
  name = name or paths.display_name(workdir) + (f"@{step}" if step is not None else "")
  return ModelPredictor(model, variables, config, name=name)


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

