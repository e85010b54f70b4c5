"""Shared pieces of the experiment configs (`configs/*.py`): the `file.py:arg` mini-language and
the base config.

Every config file defines `get_config(arg=None) -> ml_collections.ConfigDict`. The string after
the colon (`--config configs/full.py:synthetic,steps=100`) is parsed by `parse_arg` into typed
fields: a bare name means True, `key=value` takes the type of the default.

The base config has these sections (each documented where it is built):
  model          drivemvs_jax.models.variants.model_config
  data           drivemvs_jax.data.config.default_data_config
  loss           drivemvs_jax.losses.default_loss_config
  optim          drivemvs_jax.train.optim.default_optim_config
  train, distributed, mesh, sharding_rules, eval, resume / init_from / init_dont_load (below)

`hardware_batch` is the rule that fits a paper's global batch to a data-parallel device count.
"""

from __future__ import annotations

import ast
from typing import Any, Sequence

import ml_collections

from drivemvs_jax import eval as evaluate, losses
from drivemvs_jax.data import config as data_config
from drivemvs_jax.models import variants
from drivemvs_jax.train import optim, sharding

PAPER_STEPS = 240_000


def parse_arg(arg: str | None, **defaults: Any) -> ml_collections.ConfigDict:
  """Parses 'name,key=value,...' into a ConfigDict typed like `defaults`.

  A bare name sets that key to True. Values are parsed as Python literals of the default's
  type (strings need no quotes). Unknown keys raise, naming the key and the known ones.
  """
  out = ml_collections.ConfigDict(defaults)
  if not arg:
    return out
  for item in arg.split(","):
    item = item.strip()
    if not item:
      continue
    key, has_value, value = item.partition("=")
    key = key.strip()
    if key not in defaults:
      raise ValueError(f"config argument {key!r} unknown; known: {sorted(defaults)}")
    default = defaults[key]
    if not has_value:
      parsed: Any = True
    elif isinstance(default, bool):
      if value.lower() not in ("true", "false", "1", "0"):
        raise ValueError(f"config argument {key}={value!r}: expected true/false")
      parsed = value.lower() in ("true", "1")
    elif isinstance(default, str):
      parsed = value
    else:
      parsed = type(default)(ast.literal_eval(value))
    out[key] = parsed
  return out


def hardware_batch(paper_batch: int, devices: int, *, batch: int = 0,
                   per_device_batch: int = 0, where: str = "config") -> int:
  """The global batch on `devices` data-parallel devices (a hardware preset's rule).

  `per_device_batch` > 0: that many clips per device (global = per_device_batch * devices).
  `batch` > 0: exactly that global batch, which must divide over the devices. Neither: the
  paper's batch where it divides over the devices, else rounded up to the next multiple of
  `devices` (never fewer clips than the paper; every device gets the same number). Errors are
  one line naming `where`'s arguments.
  """
  if devices <= 0:
    raise ValueError(f"{where}: expected a positive device count, found {devices}")
  if batch and per_device_batch:
    raise ValueError(f"{where}: batch={batch} and per_device_batch={per_device_batch} both "
                     "set; give one (global = per_device_batch x devices)")
  if per_device_batch < 0 or batch < 0:
    raise ValueError(f"{where}: batch and per_device_batch must be positive, found "
                     f"batch={batch}, per_device_batch={per_device_batch}")
  if per_device_batch:
    return per_device_batch * devices
  if batch:
    if batch % devices:
      raise ValueError(f"{where}: batch={batch} does not divide over {devices} devices; use a "
                       f"multiple of {devices}, per_device_batch=N, or no batch (the paper's "
                       f"{paper_batch} rounded up: {-(-paper_batch // devices) * devices})")
    return batch
  return -(-paper_batch // devices) * devices


def base_config(*, variant: str, image_hw: tuple[int, int], frames: int, sources: int,
                batch_size: int, num_steps: int) -> ml_collections.ConfigDict:
  """The full training/evaluation config of one model variant at one input size."""
  config = ml_collections.ConfigDict()
  config.model = variants.model_config(variant)

  config.data = data_config.default_data_config()
  config.data.image_hw = tuple(image_hw)
  config.data.frames_per_clip = frames
  config.data.num_sources = sources
  config.data.batch_size = batch_size

  config.loss = losses.default_loss_config()
  config.optim = optim.default_optim_config()
  if num_steps != PAPER_STEPS:
    # Keep the paper's schedule shapes on shorter runs: the step drop at 10% of the run
    # (24k of 240k) and the linear decays over the whole run.
    config.optim.schedules.matching.boundaries = (max(1, round(0.1 * num_steps)),)
    config.optim.schedules.tcc.num_steps = num_steps
    config.optim.schedules.mono.num_steps = num_steps

  config.train = ml_collections.ConfigDict()
  config.train.num_steps = num_steps
  config.train.batch_size = batch_size     # global, over all processes and devices
  config.train.log_every = 10
  config.train.checkpoint_every = 500
  config.train.keep_checkpoints = 3
  config.train.eval_every = 500
  config.train.eval_batches = 8
  config.train.num_pictures = 2
  config.train.seed = 0
  # 'auto': TensorBoard events in W/tensorboard when tensorboardX is installed (the
  # [tensorboard] extra); 'true' / 'false' force it (train/loop.py).
  config.train.tensorboard = "auto"
  # (start, count): a jax.profiler trace of steps start..start+count-1 in W/profile; (0, 0) off.
  config.train.profile_steps = (0, 0)
  # Python calls in that trace too (jax.profiler's Python tracer; slows the traced steps).
  config.train.profile_python = False
  # Persistent XLA compilation cache ('' = off). Compiling the train step takes minutes on a
  # CPU; a cache folder (e.g. W/xla_cache) makes resumed runs and re-evaluations start fast.
  config.train.compilation_cache_dir = ""
  config.train.fsdp_min_size = 1024      # params smaller than this stay replicated under fsdp
  # NaN/Inf guard period (steps); 0 = every step on CPU, every log_every steps on GPU/TPU
  # (each check waits for the device to finish the step).
  config.train.check_finite_every = 0
  # Micro-batches per update (train/step.py): batch_size examples in grad_accum_steps
  # sequential micro-batches, one optimiser step (1 = off). Not optim.grad_accum_steps, which
  # is optax.MultiSteps (one update every k loop steps, MVSAnywhere's convention).
  config.train.grad_accum_steps = 1
  config.train.async_checkpoints = True
  config.train.eval_seed = 0

  # Processes (drivemvs_jax/train/sharding.py, initialize_distributed): 'auto' lets
  # jax.distributed.initialize detect the cluster (SLURM, Open MPI, TPU VM, GKE, JAX_* variables)
  # and stays one process only where JAX finds none; 'on' requires a cluster; 'off' never
  # initialises. The timeout is how long a process waits for the others to join.
  config.distributed = "auto"
  config.distributed_timeout_s = sharding.DEFAULT_DISTRIBUTED_TIMEOUT_S

  # Mesh axes (data, fsdp, tensor); -1 fills with the remaining devices. The default is pure
  # data parallelism; fsdp > 1 shards parameters and optimiser state.
  config.mesh = ml_collections.ConfigDict(dict(data=-1, fsdp=1, tensor=1))
  # Logical axis names of the parameters -> mesh axes (drivemvs_jax/train/sharding.py).
  config.sharding_rules = sharding.DEFAULT_RULES

  # Resume precedence: the workdir's latest checkpoint, then `resume`, then `init_from`
  # (converted public weights; `init_dont_load` lists regexes of parameter paths to keep at
  # their initial values), then scratch.
  config.resume = ""
  config.init_from = ""
  config.init_dont_load = ()
  # False in the configs whose learning rates are for fine-tuning (configs/full.py, and
  # release.py / mvsanywhere.py at full and vector sizes): the loop refuses a start from
  # scratch there (`loop.check_init_source`). True by default: tiny.py's from-scratch recipe
  # and the tests' configs build on this base.
  config.train.allow_scratch = True

  # Evaluation suites and their data (drivemvs_jax/eval/config.py documents every key).
  config.eval = evaluate.default_eval_config()
  return config


def ablation_config(arg: str | None, switch) -> ml_collections.ConfigDict:
  """An ablation of `configs/tiny.py` (or `configs/full.py` with `base=full`).

  `arg` is the base config's argument string plus an optional `base=tiny|full`; `switch`
  mutates the config in place (one switch per ablation file).
  """
  items = [a for a in (arg or "").split(",") if a and not a.startswith("base=")]
  bases = [a.split("=", 1)[1] for a in (arg or "").split(",") if a.startswith("base=")]
  base = bases[-1] if bases else "tiny"
  if base not in ("tiny", "full"):
    raise ValueError(f"ablation base must be tiny or full, got {base!r}")
  import importlib.util  # pylint: disable=g-import-not-at-top
  import pathlib  # pylint: disable=g-import-not-at-top
  path = pathlib.Path(__file__).resolve().parents[1] / "configs" / f"{base}.py"
  if not path.exists():
    raise FileNotFoundError(f"{path}: base config of the ablation not found (ablations run "
                            "from a source checkout)")
  spec = importlib.util.spec_from_file_location(f"drivemvs_config_{base}", path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  config = module.get_config(",".join(items) or None)
  switch(config)
  return config


def dataset_sources(config: ml_collections.ConfigDict, names: Sequence[str],
                    prompt: str = "synthesize") -> ml_collections.ConfigDict:
  """Sources `names` (readers of the same name) under `config.data_root/<name>`, weight 1
  each (read only with `data.mixture='explicit'`; the default mixes by clip count): the roots
  follow `--config.data_root` lazily (FieldReference), so one flag moves them all, and a
  missing root names that flag."""
  sources = ml_collections.ConfigDict()
  hint = "set --config.data_root to the folder holding " + ", ".join(f"{n}/" for n in names)
  for name in names:
    source = data_config.source_config(name, weight=1.0, prompt=prompt)
    source.root = config.get_ref("data_root") + f"/{name}"
    source.root_hint = hint
    sources[name] = source
  return sources
