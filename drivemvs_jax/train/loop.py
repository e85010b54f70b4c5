"""The training loop: `train_and_evaluate(config, workdir)`, one readable function.

Sections (big_vision style): logging -> distributed init (`config.distributed`) -> mesh and
batch checks -> data -> model, optimizer, shardings and train step (`builder.build_training`)
-> resume -> evals -> loop. Everything the loop writes lives in the workdir:

  W/config.json                the config of the run
  W/metrics.jsonl              one JSON object per logged step (train) or eval
  W/checkpoints/<step>/        train state + Grain iterator state + config (Orbax)
  W/pictures/step_XXXXXX_<i>.png   eval pictures: image | GT depth | predicted depth | error
  W/tensorboard/               only when config.train.tensorboard and tensorboardX is importable

Running again in the same workdir resumes from its latest checkpoint exactly: the same batches,
the same per-step keys (`fold_in(state.rng, step)`), the same losses.

Config keys read beyond the base schema (with defaults): `train.compilation_cache_dir` (''),
`train.fsdp_min_size` (1024), `train.check_finite_every` (1), `train.async_checkpoints` (True),
`train.eval_seed` (0), `distributed` ('auto'), `distributed_timeout_s` (300).
"""

from __future__ import annotations

import copy
import json
import logging
import pathlib
import time
from typing import Any, Mapping

import jax
import ml_collections
import numpy as np

from drivemvs_jax import batch as batch_lib
from drivemvs_jax import data as data_lib
from drivemvs_jax import visualize
from drivemvs_jax.train import builder
from drivemvs_jax.train import checkpoint as ckpt_lib
from drivemvs_jax.train import optim
from drivemvs_jax.train import sharding as sharding_lib
from drivemvs_jax.train import state as state_lib
from drivemvs_jax.train import step as step_lib

_log = logging.getLogger("drivemvs_jax.train")
EVAL_METRICS = ("mae", "abs_rel", "tau")


class NonFiniteError(FloatingPointError):
  """Raised when a step's loss, a loss term or the gradient norm is NaN/Inf."""


class _MetricWriter:
  """JSON lines in W/metrics.jsonl (+ TensorBoard when available); process 0 writes."""

  def __init__(self, workdir: pathlib.Path, tensorboard: bool):
    self.active = jax.process_index() == 0
    self.path = workdir / "metrics.jsonl"
    self.tb = None
    if self.active and tensorboard:
      try:
        from tensorboardX import SummaryWriter  # pylint: disable=g-import-not-at-top
        self.tb = SummaryWriter(str(workdir / "tensorboard"))
      except ImportError:
        _log.warning("config.train.tensorboard=True but tensorboardX is not installed; "
                     "writing metrics.jsonl only")

  def write(self, step: int, values: Mapping[str, Any], **extra):
    if not self.active:
      return
    row = {"step": int(step), **extra, **{k: float(v) for k, v in values.items()}}
    with self.path.open("a") as f:
      f.write(json.dumps(row) + "\n")
    if self.tb is not None:
      for k, v in values.items():
        self.tb.add_scalar(k, float(v), int(step))

  def close(self):
    if self.tb is not None:
      self.tb.close()


def _write_pictures(workdir: pathlib.Path, step: int, arrays: Mapping[str, np.ndarray],
                    pred: np.ndarray, num: int) -> list[pathlib.Path]:
  """image | GT | prediction | error of frame 0 of the first `num` clips."""
  paths = []
  out_dir = workdir / "pictures"
  out_dir.mkdir(parents=True, exist_ok=True)
  for i in range(min(num, pred.shape[0])):
    image = visualize.to_uint8_rgb(arrays[batch_lib.IMAGES][i, 0, 0])
    gt = arrays[batch_lib.DEPTH][i, 0]
    row = [visualize.label(image, "image"),
           visualize.label(visualize.colourise_depth(gt), "GT"),
           visualize.label(visualize.colourise_depth(pred[i, 0]), "prediction"),
           visualize.label(visualize.colourise_error(pred[i, 0], gt), "error")]
    paths.append(visualize.write_rgb(out_dir / f"step_{step:06d}_{i}.png",
                                     visualize.grid([row])))
  return paths


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str | pathlib.Path
                       ) -> state_lib.TrainState:
  """Trains (resuming from the workdir if it holds a checkpoint) and evaluates periodically."""
  tcfg = config.train
  workdir = pathlib.Path(workdir).absolute()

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

  # -------------------------------------------------------------------------------- mesh
  # Mesh vs devices and global batch vs (processes, batch axes) first: a layout mistake is
  # reported in seconds, not after the data pipeline and the model's init.
  sharding_lib.check_layout(config.mesh, tcfg.batch_size, num_devices=jax.device_count(),
                            process_count=process_count)
  ckpt_lib.write_config(workdir, config)
  mesh = sharding_lib.make_mesh(config.mesh)
  _log.info("mesh %s, global batch %d (%d per process)", dict(mesh.shape),
            int(tcfg.batch_size), int(tcfg.batch_size) // process_count)

  # -------------------------------------------------------------------------------- data
  data_cfg = copy.deepcopy(config.data)
  data_cfg.batch_size = int(tcfg.batch_size)
  seed = int(tcfg.seed)
  train_it = data_lib.make_iterator(data_cfg, "train", seed=seed, process_index=process_index,
                                    process_count=process_count)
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
  source = ckpt_lib.resolve_init(workdir, config)
  if source.kind in ("workdir", "resume"):
    src_ckpt = ckpt if source.kind == "workdir" else ckpt_lib.Checkpointer(source.directory)
    has_data = "data" in src_ckpt.item_names(source.step)
    state, _ = src_ckpt.restore(source.step, target, train_it if has_data else None)
    if src_ckpt is not ckpt:
      src_ckpt.close()
    _log.info("resumed from %s step %d (%s)%s", source.directory, source.step, source.kind,
              "" if has_data else " without data iterator state")
  else:
    state = training.init_state()
    if source.kind == "init_from":
      params, report = ckpt_lib.load_params(state.params, source.directory,
                                             tuple(config.get("init_dont_load", ())),
                                             model_config=config.model)
      state = state.replace(params=params)
      _log.info("init_from %s: %s", source.directory, report.summary())
      for what in ("skipped", "missing", "unused"):
        for p in getattr(report, what)[:50]:
          _log.info("init_from %s: %s", what, p)
      if state.batch_stats:  # the matching encoder's BatchNorm statistics, when the file has them
        stats, stats_report = ckpt_lib.load_params(
            state.batch_stats, source.directory, tuple(config.get("init_dont_load", ())),
            collection="batch_stats")
        state = state.replace(batch_stats=stats)
        _log.info("init_from %s batch_stats: %s", source.directory, stats_report.summary())
    else:
      _log.info("training from scratch")

  # ---------------------------------------------------------------------- step functions
  train_step = training.train_step
  eval_step = jax.jit(step_lib.make_eval_step(training.model),
                      in_shardings=(training.variable_shardings(),
                                    sharding_lib.batch_sharding(mesh)),
                      out_shardings=sharding_lib.replicated(mesh))
  writer = _MetricWriter(workdir, bool(tcfg.get("tensorboard", False)))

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
        _write_pictures(workdir, step, arrays, pred, int(tcfg.num_pictures))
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
  log_every = max(int(tcfg.log_every), 1)
  eval_every = int(tcfg.eval_every)
  check_every = max(int(tcfg.get("check_finite_every", 1)), 1)
  first_step, t_start = step, None
  _log.info("training steps %d -> %d", step, num_steps)
  while step < num_steps:
    arrays, _ = data_lib.split_batch(next(train_it))
    state, metrics = train_step(state, sharding_lib.shard_batch(arrays, mesh))
    step += 1
    is_last = step == num_steps
    if step % check_every == 0 or is_last or step % log_every == 0:
      host = jax.device_get(metrics)
      if host["finite"] < 1:
        bad = step_lib.nonfinite_terms({k: v for k, v in host.items() if k != "finite"})
        ckpt.wait()
        last = ckpt.latest_step()
        ckpt.close()
        raise NonFiniteError(f"step {step}: non-finite {', '.join(bad) or 'values'} "
                             f"(loss={host['loss']}); stopping (last checkpoint: {last})")
      if step % log_every == 0 or is_last or step == first_step + 1:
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
    if step % int(tcfg.checkpoint_every) == 0 or is_last:
      ckpt.save(step, state, train_it, config, force=True)
    if eval_every > 0 and (step % eval_every == 0 or is_last):
      run_eval(step)
  ckpt.close()
  writer.close()
  return state
