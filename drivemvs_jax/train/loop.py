"""The training loop: `train_and_evaluate(config, workdir)`, one readable function.

Sections (big_vision style): logging -> distributed init (`config.distributed`) -> mesh and
batch checks -> data -> model, optimizer, shardings and train step (`builder.build_training`)
-> resume -> evals -> loop. Everything the loop writes lives in the workdir:

  W/config.json                the config of the run
  W/metrics.jsonl              one JSON object per logged step (train) or eval
  W/checkpoints/<step>/        train state + Grain iterator state + config (Orbax)
  W/pictures/step_XXXXXX_<i>.png   eval pictures: image | GT depth | predicted depth | error
  W/tensorboard/               TensorBoard events (`train.tensorboard`, below)
  W/profile/plugins/profile/<time>/   a `jax.profiler` trace (`train.profile_steps`, below)

Running again in the same workdir resumes from its latest checkpoint exactly: the same batches,
the same per-step keys (`fold_in(state.rng, step)`), the same losses.

W may be any `etils.epath` location (`--workdir gs://bucket/run`): config, metrics, pictures and
checkpoints are written there directly (metrics.jsonl is rewritten whole on each write, object
stores cannot append); TensorBoard events and profiler traces are written to a local temporary
folder and copied to W/tensorboard (at most once a minute, and at the end) and W/profile (when
the trace stops), since tensorboardX and jax.profiler write local files only.

Preemption. A SIGTERM (what schedulers send before they evict a job) stops the loop after the
step it interrupts: that step is checkpointed (train state + data iterator state, as a
periodic save), the save is waited for until Orbax has committed it, one line is logged and
`train_and_evaluate` returns normally (train.py exits 0). Running again resumes bit-identically.
One process: a SIGTERM handler that only sets a flag, installed while the loop runs (the
previous handler is restored after it); a SIGTERM during start-up or the first step's
compilation acts after the first step. Several processes (jax.distributed initialised): JAX's
preemption sync manager catches SIGTERM on any process and all processes agree on the step to
stop at (Orbax's `CheckpointManager.reached_preemption`, asked after every step); where JAX's
preemption service is disabled (`jax_enable_preemption_service=False`) each process's flag is
all-gathered at the finite-check steps instead.

Steps overlap with the input: the next batch is drawn and placed on the devices
(`make_array_from_process_local_data`) after the current step is dispatched and before its
metrics are read. A checkpoint holds the data iterator's state captured when its step's batch
was drawn, not the iterator's (one batch further) state at save time.

Config keys read beyond the base schema (with defaults): `train.compilation_cache_dir` (''),
`train.fsdp_min_size` (1024), `train.async_checkpoints` (True), `train.eval_seed` (0),
`distributed` ('auto'), `distributed_timeout_s` (300), `train.allow_scratch` (True; False
refuses to start without `init_from` or a checkpoint, `check_init_source`), and
  train.check_finite_every (0)   NaN/Inf guard period in steps; 0 = every step on CPU and every
                                 `log_every` steps on accelerators (each check waits for the
                                 step to finish, which stalls an accelerator's queue);
                                 logged steps and the last are always checked.
  train.tensorboard ('auto')     'auto' (on when tensorboardX is importable: the
                                 `[tensorboard]` extra), 'true' or 'false' (bools too): train
                                 and eval scalars, per-group learning rates, the config as
                                 text and the eval pictures, on process 0.
  train.profile_steps ((0, 0))   (start, count): trace steps start .. start+count-1 (as logged,
                                 from 1) with `jax.profiler` on process 0, each inside
                                 `StepTraceAnnotation("train", step_num=step)`; count 0 = off.
                                 The trace (`*.xplane.pb`, `*.trace.json.gz`) opens in
                                 TensorBoard's profile plugin / XProf or Perfetto.
  train.profile_python (False)   also record every Python call in the trace (jax.profiler's
                                 Python tracer, its default): it shows host-side Python (data
                                 loading, logging) but slows the traced steps, most of all a
                                 first step that traces and compiles (a 2-step window with it:
                                 56 s instead of 25 s, test model on a 2-core CPU).
"""

from __future__ import annotations

import copy
import json
import logging
import os
import signal
import threading
import time
from typing import Any, Mapping

import cv2
import jax
import ml_collections
import numpy as np

from drivemvs_jax import batch as batch_lib
from drivemvs_jax import data as data_lib
from drivemvs_jax import paths
from drivemvs_jax import visualize
from drivemvs_jax.train import builder
from drivemvs_jax.train import checkpoint as ckpt_lib
from drivemvs_jax.train import optim
from drivemvs_jax.train import sharding as sharding_lib
from drivemvs_jax.train import state as state_lib
from drivemvs_jax.train import step as step_lib

_log = logging.getLogger("drivemvs_jax.train")
EVAL_METRICS = ("mae", "abs_rel", "tau")
PROFILE_SUBDIR = "profile"
TENSORBOARD_SUBDIR = "tensorboard"
TENSORBOARD_INSTALL = "pip install 'drivemvs_jax[tensorboard]'"
PathLike = str | os.PathLike


class NonFiniteError(FloatingPointError):
  """Raised when a step's loss, a loss term or the gradient norm is NaN/Inf."""


class TrainConfigError(sharding_lib.LayoutError):
  """A `train.*` value the loop cannot use; the message is one line naming the key and what
  was expected. (A LayoutError: train.py reports those as one line with exit status 2.)"""


# ------------------------------------------------------------------------------------------
# train.* settings
# ------------------------------------------------------------------------------------------

_TRUE = ("true", "on", "yes", "1")
_FALSE = ("false", "off", "no", "0")


def resolve_tensorboard(value: Any) -> str:
  """'auto' | 'on' | 'off' of `train.tensorboard` (a bool, or a string such as 'auto',
  'true', 'false' as the command line gives it)."""
  if isinstance(value, (bool, np.bool_)):
    return "on" if value else "off"
  text = str(value).strip().lower()
  if text == "auto":
    return "auto"
  if text in _TRUE:
    return "on"
  if text in _FALSE:
    return "off"
  raise TrainConfigError(f"config.train.tensorboard={value!r}: expected 'auto' (on when "
                         "tensorboardX is installed), 'true' or 'false'")


def resolve_check_finite_every(value: Any, log_every: int, backend: str) -> int:
  """The finite-check period of `train.check_finite_every`: itself when positive; 0 = every
  step on CPU (`backend`, as `jax.default_backend()` names it), every `log_every` steps on
  accelerators, where each check waits for the step and so empties the device's queue."""
  if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
    raise TrainConfigError(f"config.train.check_finite_every={value!r}: expected a whole "
                           "number of steps >= 1, or 0 (every step on CPU, every log_every "
                           "steps on accelerators)")
  if value > 0:
    return int(value)
  return 1 if backend == "cpu" else max(int(log_every), 1)


def check_init_source(kind: str, config: Any) -> None:
  """Refuses a from-scratch start (`kind` 'scratch' of `checkpoint.resolve_init`) where
  `train.allow_scratch` is False: the configs whose learning rates are for fine-tuning
  pretrained weights (configs/full.py; release.py and mvsanywhere.py at full or vector sizes),
  at which the pretrained parts (mono encoder 5e-6) would stay near their random init."""
  if kind == "scratch" and not config.train.get("allow_scratch", True):
    raise TrainConfigError(
        "config.init_from is empty (and nothing to resume): this config's learning rates are "
        "for fine-tuning pretrained weights; set --config.init_from=WEIGHTS (python -m "
        "drivemvs_jax.convert writes them), or --config.train.allow_scratch=True to train "
        "from scratch anyway")


def resolve_profile_steps(value: Any) -> tuple[int, int]:
  """(start, count) of `train.profile_steps`; count 0 = no trace."""
  try:
    start, count = (int(v) for v in value)
    ok = all(not isinstance(v, bool) and int(v) == v for v in value)
  except (TypeError, ValueError):
    ok = False
  if not ok or count < 0 or (count > 0 and start < 1):
    raise TrainConfigError(f"config.train.profile_steps={value!r}: expected (start, count) "
                           "whole numbers, start >= 1 (steps count from 1 as logged), e.g. "
                           "(10, 5) for steps 10-14; (0, 0) = off")
  return start, count


# ------------------------------------------------------------------------------------------
# Metrics, pictures, profile
# ------------------------------------------------------------------------------------------


class _MetricWriter:
  """JSON lines in W/metrics.jsonl (+ TensorBoard in W/tensorboard); process 0 writes.

  TensorBoard (`tensorboard` as `resolve_tensorboard` reads it): train metrics as
  `train/<name>` (`lr/<group>` and `eval/<name>` keep their names), the config as text once,
  eval pictures as images.
  """

  def __init__(self, workdir: PathLike, tensorboard: Any, config: Any = None):
    self.active = jax.process_index() == 0
    workdir = paths.as_path(workdir)
    self.path = workdir / "metrics.jsonl"
    self._jsonl = paths.TextAppender(self.path)
    self.tb = None
    self._tb_dir = None       # a MirroredDir: tensorboardX writes local files only
    mode = resolve_tensorboard(tensorboard)
    if not self.active or mode == "off":
      return
    try:
      from tensorboardX import SummaryWriter  # pylint: disable=g-import-not-at-top
    except ImportError:
      if mode == "on":
        _log.warning("config.train.tensorboard=true but tensorboardX is not installed (%s); "
                     "writing metrics.jsonl only", TENSORBOARD_INSTALL)
      else:
        _log.info("TensorBoard off: tensorboardX is not installed (%s)", TENSORBOARD_INSTALL)
      return
    self._tb_dir = paths.MirroredDir(workdir / TENSORBOARD_SUBDIR)
    self.tb = SummaryWriter(str(self._tb_dir.local))
    if config is not None:
      # Markdown: an indented block renders verbatim.
      text = json.dumps(ckpt_lib.config_to_dict(config), indent=2, sort_keys=True)
      self.tb.add_text("config", "\n".join("    " + line for line in text.splitlines()), 0)
    _log.info("TensorBoard events in %s", workdir / TENSORBOARD_SUBDIR)

  def write(self, step: int, values: Mapping[str, Any], **extra):
    if not self.active:
      return
    row = {"step": int(step), **extra, **{k: float(v) for k, v in values.items()}}
    self._jsonl.append(json.dumps(row) + "\n")
    if self.tb is not None:
      for k, v in values.items():
        self.tb.add_scalar(k if "/" in k else f"train/{k}", float(v), int(step))
      self._sync_tensorboard()

  def _sync_tensorboard(self):
    if self._tb_dir.remote:
      self.tb.flush()
      self._tb_dir.sync()          # a copy at most once a minute

  def images(self, step: int, pictures: list[PathLike]):
    """PNG files (the eval pictures) as images `eval/picture_<i>`."""
    if self.tb is None:
      return
    # The PNG bytes as they are (tensorboardX's add_image would re-encode them with Pillow).
    from tensorboardX.proto.summary_pb2 import Summary  # pylint: disable=g-import-not-at-top
    values = []
    for i, path in enumerate(pictures):
      png = paths.as_path(path).read_bytes()
      h, w, c = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR).shape
      values.append(Summary.Value(tag=f"eval/picture_{i}", image=Summary.Image(
          height=h, width=w, colorspace=c, encoded_image_string=png)))
    self.tb.file_writer.add_summary(Summary(value=values), int(step))
    self._sync_tensorboard()

  def close(self):
    if self.tb is not None:
      self.tb.close()
      self.tb = None
      self._tb_dir.close()         # the last copy (remote workdir)


def _write_pictures(workdir: PathLike, step: int, arrays: Mapping[str, np.ndarray],
                    pred: np.ndarray, num: int) -> list[os.PathLike]:
  """image | GT | prediction | error of frame 0 of the first `num` clips (W any epath)."""
  written = []
  out_dir = paths.as_path(workdir) / "pictures"
  out_dir.mkdir(parents=True, exist_ok=True)
  for i in range(min(num, pred.shape[0])):
    image = visualize.to_uint8_rgb(arrays[batch_lib.IMAGES][i, 0, 0])
    gt = arrays[batch_lib.DEPTH][i, 0]
    row = [visualize.label(image, "image"),
           visualize.label(visualize.colourise_depth(gt), "GT"),
           visualize.label(visualize.colourise_depth(pred[i, 0]), "prediction"),
           visualize.label(visualize.colourise_error(pred[i, 0], gt), "error")]
    written.append(visualize.write_rgb(out_dir / f"step_{step:06d}_{i}.png",
                                       visualize.grid([row])))
  return written


class StepProfiler:
  """A `jax.profiler` trace of training steps [start, start + count) into `log_dir`.

  Steps are numbered as the log numbers them (the first is 1). Every step runs inside
  `StepTraceAnnotation("train", step_num=step)` (cheap when no trace is running), which the
  profile viewers use to split the trace into steps. A remote `log_dir` (gs://...) is traced
  into a local temporary folder, copied there when the trace stops. `active=False` (processes
  other than 0) or count 0: annotations only. A run that resumes inside the window traces its
  remainder. `python_tracer`: also record Python calls (`train.profile_python`).

    profiler = StepProfiler(workdir / "profile", 10, 5)
    with profiler.step(step):
      outputs = train_step(...)
    profiler.step_done(step, outputs)   # stops after the window's last step has finished
    ...
    profiler.stop()                     # at exit (a no-op unless a trace is still running)
  """

  def __init__(self, log_dir: PathLike, start: int, count: int, *,
               active: bool = True, python_tracer: bool = False):
    self.log_dir = paths.as_path(log_dir)
    self.python_tracer = bool(python_tracer)
    self._trace_dir = None    # a MirroredDir: jax.profiler writes local files only
    self.start, self.end = int(start), int(start) + int(count)
    self.enabled = bool(active) and count > 0
    self.tracing = False
    self.traced: list[int] = []

  def step(self, step: int):
    """The context of running step `step` (starts the trace at the window's first step)."""
    if self.enabled and not self.tracing and self.start <= step < self.end:
      self._trace_dir = paths.MirroredDir(self.log_dir)
      self._trace_dir.local.mkdir(parents=True, exist_ok=True)
      options = jax.profiler.ProfileOptions()
      options.python_tracer_level = 1 if self.python_tracer else 0
      jax.profiler.start_trace(str(self._trace_dir.local), profiler_options=options)
      self.tracing = True
    if self.tracing:
      self.traced.append(int(step))
    return jax.profiler.StepTraceAnnotation("train", step_num=int(step))

  def step_done(self, step: int, outputs: Any = None):
    """After step `step` is dispatched: ends the trace once the window's last step is done."""
    if self.tracing and step >= self.end - 1:
      self.stop(outputs)

  def stop(self, outputs: Any = None):
    """Waits for `outputs` (the device work to include) and writes the trace, if running."""
    if not self.tracing:
      return
    try:
      if outputs is not None:
        jax.block_until_ready(outputs)
    finally:
      jax.profiler.stop_trace()
      self._trace_dir.close()  # a remote log_dir: the copy
      self.tracing = False
      self.enabled = False     # one trace per run
    _log.info("profile of steps %d-%d written to %s", self.traced[0], self.traced[-1],
              self.log_dir)


# ------------------------------------------------------------------------------------------
# Input one step ahead, preemption
# ------------------------------------------------------------------------------------------


def _next_batch(train_it: Any, mesh: jax.sharding.Mesh
                ) -> tuple[dict[str, jax.Array], ckpt_lib.IteratorState]:
  """The next batch placed on the devices, and the iterator's state just after drawing it
  (what a checkpoint of the step that consumes this batch must hold)."""
  arrays, _ = data_lib.split_batch(next(train_it))
  after = ckpt_lib.IteratorState(train_it)
  return sharding_lib.shard_batch(arrays, mesh), after


def _jax_preemption_service() -> bool:
  """Whether JAX's preemption sync manager runs (jax.distributed initialised with
  `jax_enable_preemption_service`): it then owns SIGTERM."""
  return bool(jax.distributed.is_initialized() and jax.config.jax_enable_preemption_service)


class _Preemption:
  """When to stop for a preemption notice (the module docstring: Preemption).

    with _Preemption(checkpointer) as preemption:
      ... preemption.reached(step, sync=...) after every step ...
  """

  def __init__(self, checkpointer: ckpt_lib.Checkpointer):
    self._checkpointer = checkpointer
    self.jax_service = _jax_preemption_service()
    self.multi_process = jax.process_count() > 1
    self.notified = False
    self._previous = None
    self._installed = False

  def _on_sigterm(self, signum, frame):
    del signum, frame
    self.notified = True      # acted on after the current step; nothing else is safe here

  def __enter__(self) -> "_Preemption":
    if self.jax_service:
      return self              # a Python handler would replace JAX's and break the agreement
    if threading.current_thread() is not threading.main_thread():
      _log.warning("train_and_evaluate runs outside the main thread: SIGTERM is not caught "
                   "(the process ends without a final checkpoint)")
      return self
    self._previous = signal.signal(signal.SIGTERM, self._on_sigterm)
    self._installed = True
    return self

  def __exit__(self, *exc):
    if self._installed:
      # None: the previous handler was not set from Python; the default is the closest.
      signal.signal(signal.SIGTERM,
                    signal.SIG_DFL if self._previous is None else self._previous)
      self._installed = False
    return False

  def reached(self, step: int, *, sync: bool) -> bool:
    """Whether to checkpoint and stop after step `step` (every process gets the same answer).

    Call after every step with the same `sync` on every process (`sync`: a step at which
    processes may exchange their flags when JAX's preemption service is off).
    """
    if self.jax_service:
      return self._checkpointer.reached_preemption(step)
    if not self.multi_process:
      return self.notified
    if not sync:
      return False
    from jax.experimental import multihost_utils  # pylint: disable=g-import-not-at-top
    flags = multihost_utils.process_allgather(np.int32(self.notified))
    return bool(np.any(np.asarray(flags)))


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: PathLike
                       ) -> state_lib.TrainState:
  """Trains (resuming from the workdir if it holds a checkpoint) and evaluates periodically.

  `workdir`: a local folder or any `etils.epath` location (gs://bucket/run)."""
  tcfg = config.train
  workdir = paths.as_path(workdir)
  # The train.* values the loop interprets: a mistake is reported before anything is written.
  resolve_tensorboard(tcfg.get("tensorboard", "auto"))
  profile_steps = resolve_profile_steps(tcfg.get("profile_steps", (0, 0)))

  # ------------------------------------------------------------------------------ logging
  workdir.mkdir(parents=True, exist_ok=True)
  cache_dir = str(tcfg.get("compilation_cache_dir", "") or "")
  if cache_dir:
    jax.config.update("jax_compilation_cache_dir", cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)

  # ------------------------------------------------------------------ distributed init
  process_index, process_count = sharding_lib.initialize_distributed(
      str(config.get("distributed", "auto")),
      config.get("distributed_timeout_s", sharding_lib.DEFAULT_DISTRIBUTED_TIMEOUT_S))
  _log.info("%s", sharding_lib.describe_layout())
  log_every = max(int(tcfg.log_every), 1)
  check_every = resolve_check_finite_every(tcfg.get("check_finite_every", 0), log_every,
                                           jax.default_backend())

  # -------------------------------------------------------------------------------- mesh
  # Mesh vs devices and global batch vs (processes, batch axes) first: a layout mistake is
  # reported in seconds, not after the data pipeline and the model's init.
  sharding_lib.check_layout(config.mesh, tcfg.batch_size, num_devices=jax.device_count(),
                            process_count=process_count,
                            grad_accum_steps=tcfg.get("grad_accum_steps", 1))
  mesh = sharding_lib.make_mesh(config.mesh)
  _log.info("mesh %s, global batch %d (%d per process)", dict(mesh.shape),
            int(tcfg.batch_size), int(tcfg.batch_size) // process_count)

  # -------------------------------------------------------------------------------- data
  data_cfg = copy.deepcopy(config.data)
  data_cfg.batch_size = int(tcfg.batch_size)
  seed = int(tcfg.seed)
  train_it = data_lib.make_iterator(data_cfg, "train", seed=seed, process_index=process_index,
                                    process_count=process_count)
  # Where the run starts from, decided once the sources have opened (a user without data meets
  # that error first) and before any worker process or the model exists: a config with
  # fine-tuning learning rates refuses to start from scratch.
  source = ckpt_lib.resolve_init(workdir, config)
  check_init_source(source.kind, config)
  start_state = train_it.get_state()
  peek, _ = data_lib.split_batch(next(train_it))
  train_it.set_state(start_state)
  batch_lib.validate_batch(peek, require_depth=True)
  shapes = {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in peek.items()}

  # ------------------------------------------- model, optimizer, shardings, train step
  training = builder.build_training(config, shapes, mesh, rng=jax.random.PRNGKey(seed))
  num_steps = int(tcfg.num_steps)
  for name, size in optim.group_sizes(config.optim, training.abstract.params).items():
    _log.info("param group %-10s %10d values, lr(0)=%.3g", name, size,
              float(training.lr_fns[name](0)))
  for line in sharding_lib.describe_shardings(training.shardings.params):
    _log.info("sharded %s", line)
  target = training.abstract_state()

  # ----------------------------------------------------------------------------- resume
  ckpt = ckpt_lib.Checkpointer(workdir / ckpt_lib.CHECKPOINT_SUBDIR,
                               keep=int(tcfg.keep_checkpoints),
                               save_every=int(tcfg.checkpoint_every),
                               async_save=bool(tcfg.get("async_checkpoints", True)))
  if source.kind in ("workdir", "resume"):
    src_ckpt = ckpt if source.kind == "workdir" else ckpt_lib.Checkpointer(source.directory)
    # A config changed since the run started (say, a new default in configs/tiny.py) would
    # otherwise fail deep inside Orbax: name the keys and the overrides that resume.
    src_ckpt.check_restorable(source.step, target, config.model)
    has_data = "data" in src_ckpt.item_names(source.step)
    state, _ = src_ckpt.restore(source.step, target, train_it if has_data else None)
    if src_ckpt is not ckpt:
      src_ckpt.close()
    _log.info("resumed from %s step %d (%s)%s", source.directory, source.step, source.kind,
              "" if has_data else " without data iterator state")
  else:
    state = training.init_state()
    if source.kind == "init_from":
      from drivemvs_jax.convert import export as export_lib  # pylint: disable=g-import-not-at-top
      # An exported weights folder (convert --kind export) is read through its safetensors.
      init_path = export_lib.init_weights_path(source.directory)
      params, report = ckpt_lib.load_params(state.params, init_path,
                                             tuple(config.get("init_dont_load", ())),
                                             model_config=config.model)
      state = state.replace(params=params)
      _log.info("init_from %s: %s", source.directory, report.summary())
      for what in ("skipped", "missing", "unused"):
        for p in getattr(report, what)[:50]:
          _log.info("init_from %s: %s", what, p)
      if state.batch_stats:  # the matching encoder's BatchNorm statistics, when the file has them
        stats, stats_report = ckpt_lib.load_params(
            state.batch_stats, init_path, tuple(config.get("init_dont_load", ())),
            collection="batch_stats")
        state = state.replace(batch_stats=stats)
        _log.info("init_from %s batch_stats: %s", source.directory, stats_report.summary())
    else:
      _log.info("training from scratch")
  # Written once the run has its state: a refused resume leaves the run's own config.json,
  # which eval and predict read the model from.
  ckpt_lib.write_config(workdir, config)

  # ---------------------------------------------------------------------- step functions
  train_step = training.train_step
  eval_step = jax.jit(step_lib.make_eval_step(training.model),
                      in_shardings=(training.variable_shardings(),
                                    sharding_lib.batch_sharding(mesh)),
                      out_shardings=sharding_lib.replicated(mesh))
  writer = _MetricWriter(workdir, tcfg.get("tensorboard", "auto"), config)

  # ------------------------------------------------------------------------------ evals
  def run_eval(step: int) -> dict[str, float]:
    eval_it = data_lib.make_iterator(data_cfg, "eval", seed=int(tcfg.get("eval_seed", 0)),
                                     process_index=process_index, process_count=process_count)
    local_b = int(tcfg.batch_size) // process_count
    sums = {k: 0.0 for k in EVAL_METRICS}
    count = 0
    for i in range(int(tcfg.eval_batches)):
      try:
        arrays, _ = data_lib.split_batch(next(eval_it))
      except StopIteration:
        break
      if arrays[batch_lib.IMAGES].shape[0] != local_b:   # partial last batch: same shapes only
        break
      out = eval_step(state.variables, sharding_lib.shard_batch(arrays, mesh))
      m = jax.device_get(out["metrics"])
      ok = m["valid_px"] > 0
      for k in EVAL_METRICS:
        sums[k] += float(np.sum(np.where(ok, m[k], 0.0)))
      count += int(np.sum(ok))
      if i == 0 and process_index == 0 and int(tcfg.get("num_pictures", 0)) > 0:
        # The prediction is replicated; process 0 pairs it with its own (first) clips.
        pred = np.asarray(jax.device_get(out["depth"]))[:local_b]
        writer.images(step, _write_pictures(workdir, step, arrays, pred,
                                            int(tcfg.num_pictures)))
    if hasattr(eval_it, "close"):
      eval_it.close()
    if count == 0:
      _log.warning("eval at step %d: no images with valid ground truth", step)
      return {}
    result = {f"eval/{k}": sums[k] / count for k in EVAL_METRICS}
    result["eval/images"] = float(count)
    writer.write(step, result)
    _log.info("eval step %d: %s", step, ", ".join(f"{k}={v:.4g}" for k, v in result.items()))
    return result

  # ------------------------------------------------------------------------------- loop
  step = int(jax.device_get(state.step))
  eval_every = int(tcfg.eval_every)
  checkpoint_every = int(tcfg.checkpoint_every)
  profiler = StepProfiler(workdir / PROFILE_SUBDIR, *profile_steps, active=process_index == 0,
                          python_tracer=bool(tcfg.get("profile_python", False)))
  first_step, t_start = step, None
  _log.info("training steps %d -> %d (finite check every %d)", step, num_steps, check_every)
  with _Preemption(ckpt) as preemption:
    try:
      upcoming = _next_batch(train_it, mesh) if step < num_steps else None
      while step < num_steps:
        batch, data_state = upcoming
        with profiler.step(step + 1):
          state, metrics = train_step(state, batch)
          if step + 1 < num_steps:
            # Drawn and copied while the step runs: off the critical path.
            upcoming = _next_batch(train_it, mesh)
        step += 1
        is_last = step == num_steps
        is_log = step % log_every == 0 or is_last or step == first_step + 1
        is_check = is_log or step % check_every == 0
        preempted = not is_last and preemption.reached(step, sync=is_check)
        profiler.step_done(step, metrics)
        if is_check or preempted:
          host = jax.device_get(metrics)
          if host["finite"] < 1:
            bad = step_lib.nonfinite_terms({k: v for k, v in host.items() if k != "finite"})
            ckpt.wait()
            last = ckpt.latest_step()
            ckpt.close()
            writer.close()
            raise NonFiniteError(f"step {step}: non-finite {', '.join(bad) or 'values'} "
                                 f"(loss={host['loss']}); stopping (last checkpoint: {last})")
          if is_log:
            if t_start is None:
              t_start, steps_timed = time.time(), 0
              rate_txt = "compiling"
            else:
              steps_timed = step - first_step - 1
              rate = steps_timed / max(time.time() - t_start, 1e-9)
              eta = (num_steps - step) / max(rate, 1e-9)
              rate_txt = f"{rate:.2f} steps/s, ETA {eta / 60:.1f} min"
            writer.write(step, {k: v for k, v in host.items() if k != "finite"})
            _log.info("step %d/%d loss %.4f |g| %.3g (%s)", step, num_steps, host["loss"],
                      host["l2_grads"], rate_txt)
        if step % checkpoint_every == 0 or is_last or preempted:
          # The iterator has drawn the next batch already: save the state after this step's.
          ckpt.save(step, state, data_state, config, force=True)
        if preempted:
          ckpt.wait()
          _log.info("preempted: stopped after step %d/%d, checkpoint %s committed; run again "
                    "with the same workdir to resume", step, num_steps,
                    ckpt.directory / str(step))
          break
        if eval_every > 0 and (step % eval_every == 0 or is_last):
          run_eval(step)
    finally:
      profiler.stop()
  ckpt.close()
  writer.close()
  return state
