"""Checkpoints: train state + Grain iterator state + config in one Orbax step directory.

    W/config.json                      the run's config (written once the run has its state)
    W/checkpoints/<step>/state/        TrainState (StandardCheckpointHandler, sharded arrays)
    W/checkpoints/<step>/data/         Grain iterator state (process_<i>-of-<n>.json)
    W/checkpoints/<step>/config/       the config as JSON

Every path is an `etils.epath` path (`drivemvs_jax.paths.as_path`): W may be `gs://bucket/run`.
Saves are asynchronous where Orbax supports it; `Checkpointer.wait()` before reading and
before exit. A save killed mid-write leaves a `<step>.orbax-checkpoint-tmp` directory that
restores ignore (and the next manager deletes: `cleanup_tmp_directories=True`), so the previous
step stays restorable.

Where a run starts (`resolve_init`, in this order):
  1. 'workdir'   the workdir's latest checkpoint (the run was interrupted: resume exactly);
  2. 'resume'    `config.resume`: a checkpoint directory (its latest step) or one step dir;
  3. 'init_from' `config.init_from`: parameters only (an Orbax checkpoint, or a flat
                 `.npz` / `.safetensors` of '/'-joined paths such as converted public
                 weights), skipping keys that match `config.init_dont_load`;
  4. 'scratch'.
"""

from __future__ import annotations

import dataclasses
import io
import json
import logging
import os
import re
from typing import Any, Mapping, Sequence

import grain
import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp
from etils import epath

from drivemvs_jax import paths
from drivemvs_jax.train import optim

PyTree = Any
PathLike = str | os.PathLike
CHECKPOINT_SUBDIR = "checkpoints"
CONFIG_FILE = "config.json"

_log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------------
# Config JSON
# ------------------------------------------------------------------------------------------


def config_to_dict(config: Any) -> dict[str, Any]:
  """A JSON-able dict of an ml_collections config (tuples become lists)."""
  if isinstance(config, (ml_collections.ConfigDict, ml_collections.FrozenConfigDict)):
    config = config.to_dict()

  def clean(x):
    if isinstance(x, Mapping):
      return {str(k): clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
      return [clean(v) for v in x]
    if isinstance(x, (np.integer, np.floating, np.bool_)):
      return x.item()
    if isinstance(x, (str, int, float, bool)) or x is None:
      return x
    return repr(x)

  return clean(config)


def write_config(workdir: PathLike, config: Any) -> epath.Path:
  """Writes `W/config.json` (process 0 only) and returns its path (any epath: gs://...)."""
  path = paths.as_path(workdir) / CONFIG_FILE
  if jax.process_index() == 0:
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(config_to_dict(config), indent=2, sort_keys=True)
    if paths.is_local(path):
      # Written whole then renamed: a reader never sees half a file. (An object store's write
      # is atomic already.)
      tmp = path.with_suffix(".json.tmp")
      tmp.write_text(text)
      os.replace(tmp, path)
    else:
      path.write_text(text)
  return path


def read_config(workdir: PathLike) -> ml_collections.ConfigDict:
  """`W/config.json` as a ConfigDict."""
  path = paths.as_path(workdir) / CONFIG_FILE
  if not path.exists():
    raise FileNotFoundError(f"{path}: no config.json in the workdir")
  try:
    raw = json.loads(path.read_text())
  except json.JSONDecodeError as e:
    raise ValueError(f"{path}: not valid JSON ({e})") from e
  if not isinstance(raw, dict):
    raise ValueError(f"{path}: expected a JSON object (a training config)")
  return ml_collections.ConfigDict(raw)


# ------------------------------------------------------------------------------------------
# The manager
# ------------------------------------------------------------------------------------------


class IteratorState:
  """A data iterator's state captured now, to be saved later in place of the iterator.

  The loop draws the next batch before it checkpoints the current step, so it saves the state
  captured just after the step's own batch. Grain's checkpoint handler writes what
  `get_state()` returns (bytes, for anything but a live Grain iterator) as the file's text;
  for a Grain `DatasetIterator` that is the JSON the handler itself writes
  (`json.dumps(state, indent=4)`), so a checkpoint restores into a fresh iterator as usual.
  """

  def __init__(self, iterator: Any):
    state = iterator.get_state()
    self._text = state if isinstance(state, bytes) else json.dumps(state, indent=4).encode()

  def get_state(self) -> bytes:
    return self._text


class Checkpointer:
  """An Orbax CheckpointManager of (state, data iterator, config) items.

  Args:
    directory: the checkpoint root (`W/checkpoints`).
    keep: keep the last `keep` steps (None = all).
    save_every: `save()` writes only steps that are multiples of this (unless forced).
    async_save: write in a background thread (call `wait()` before reading / exiting).
  """

  def __init__(self, directory: PathLike, *, keep: int | None = 3, save_every: int = 1,
               async_save: bool = True):
    self.directory = paths.as_path(directory)
    options = ocp.CheckpointManagerOptions(
        max_to_keep=keep, save_interval_steps=max(int(save_every), 1), create=True,
        enable_async_checkpointing=async_save, cleanup_tmp_directories=True)
    self.manager = ocp.CheckpointManager(
        self.directory, options=options,
        item_handlers={"state": ocp.StandardCheckpointHandler(),
                       "data": grain.checkpoint.CheckpointHandler(),
                       "config": ocp.JsonCheckpointHandler()})

  def latest_step(self) -> int | None:
    return self.manager.latest_step()

  def all_steps(self) -> list[int]:
    return list(self.manager.all_steps())

  def should_save(self, step: int) -> bool:
    return self.manager.should_save(step)

  def save(self, step: int, state: PyTree, data_iter: Any = None, config: Any = None, *,
           force: bool = False) -> bool:
    """Saves at `step` if the interval says so (or `force`); returns whether it saved.

    `data_iter`: a Grain iterator (its state now) or an `IteratorState` captured earlier.
    """
    items = {"state": ocp.args.StandardSave(state)}
    if data_iter is not None:
      items["data"] = grain.checkpoint.CheckpointSave(data_iter)
    if config is not None:
      items["config"] = ocp.args.JsonSave(config_to_dict(config))
    return self.manager.save(int(step), args=ocp.args.Composite(**items), force=force)

  def restore(self, step: int | None, abstract_state: PyTree, data_iter: Any = None
              ) -> tuple[PyTree, dict[str, Any] | None]:
    """(state, config dict) of `step` (default latest) onto `abstract_state`'s shardings.

    `abstract_state` holds `jax.ShapeDtypeStruct(shape, dtype, sharding=...)` leaves (any
    mesh: Orbax reshards). `data_iter`, when given, is moved to the saved position in place.
    """
    self.wait()
    if step is None:
      step = self.latest_step()
      if step is None:
        raise FileNotFoundError(f"{self.directory}: no checkpoint to restore")
    items = {"state": ocp.args.StandardRestore(abstract_state)}
    saved = self.item_names(step)
    if data_iter is not None:
      if "data" not in saved:
        raise FileNotFoundError(f"{self.directory}/{step}: no data iterator state saved "
                                f"(items: {sorted(saved)})")
      items["data"] = grain.checkpoint.CheckpointRestore(data_iter)
    if "config" in saved:
      items["config"] = ocp.args.JsonRestore()
    out = self.manager.restore(int(step), args=ocp.args.Composite(**items))
    return out["state"], (out["config"] if "config" in saved else None)

  def check_restorable(self, step: int, abstract_state: Any, model_config: Any) -> None:
    """Raises `ResumeMismatchError` when `step`'s parameters are not those of
    `abstract_state` (a model config other than the one the step was saved with, e.g. a
    config file changed since the run started); the message names the model keys that
    differ from the step's saved config and the override that resumes. Reads metadata only.
    """
    tree = self.manager.item_metadata(int(step))["state"]
    tree = getattr(tree, "tree", tree)
    saved = {k: tuple(v.shape) for k, v in _flatten(tree.get("params", {})).items()}
    wanted = {k: tuple(v.shape) for k, v in _flatten(abstract_state.params).items()}
    if saved == wanted:
      return
    saved_config = None
    if "config" in self.item_names(step):
      saved_config = self.manager.restore(
          int(step), args=ocp.args.Composite(config=ocp.args.JsonRestore()))["config"]
    raise ResumeMismatchError(resume_mismatch_message(
        f"{self.directory}/{step}", saved, wanted,
        saved_config.get("model") if isinstance(saved_config, Mapping) else None,
        config_to_dict(model_config)))

  def item_names(self, step: int) -> set[str]:
    step_dir = self.directory / str(step)
    return {p.name for p in step_dir.iterdir() if p.is_dir()} if step_dir.exists() else set()

  def reached_preemption(self, step: int) -> bool:
    """Whether all processes reached JAX's preemption sync point at `step` (a SIGTERM came to
    one of them; call after every step on every process). False without jax.distributed."""
    return self.manager.reached_preemption(int(step))

  def wait(self):
    """Blocks until every save has been committed."""
    self.manager.wait_until_finished()

  def close(self):
    self.manager.wait_until_finished()
    self.manager.close()

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()
    return False


# ------------------------------------------------------------------------------------------
# Where a run starts
# ------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class InitSource:
  """Where the train state comes from.

  kind: 'workdir' | 'resume' | 'init_from' | 'scratch'.
  directory: checkpoint root (workdir / resume) or the params file/dir (init_from).
  step: the checkpoint step (workdir / resume), else None.
  """
  kind: str
  directory: epath.Path | None = None
  step: int | None = None


class ResumeMismatchError(ValueError):
  """A checkpoint to resume holds the parameters of another model than `--config`'s."""


def _override_value(value: Any) -> str:
  """`value` as `--config.KEY=` takes it (ml_collections parses the literal)."""
  if isinstance(value, str):
    return value
  if isinstance(value, (list, tuple)):
    inner = ",".join(_override_value(v) for v in value)
    return f"({inner},)" if len(value) == 1 else f"({inner})"
  return repr(value)


def resume_mismatch_message(where: str, saved: Mapping[str, tuple], wanted: Mapping[str, tuple],
                            saved_model: Mapping[str, Any] | None,
                            model: Mapping[str, Any]) -> str:
  """One line: how the parameter shapes {path: shape} of checkpoint `where` differ from the
  ones the config wants, which `model` keys differ from the saved model config (keys the
  saved config lacks are newer options; they count only when their value is not off), and
  the `--config.model.*` overrides that give the saved model back."""
  missing = sorted(set(wanted) - set(saved))
  unused = sorted(set(saved) - set(wanted))
  reshaped = sorted(k for k in set(saved) & set(wanted) if saved[k] != wanted[k])
  parts = []
  if missing:
    parts.append(f"{len(missing)} not in the checkpoint (e.g. {missing[0]})")
  if unused:
    parts.append(f"{len(unused)} only in the checkpoint (e.g. {unused[0]})")
  if reshaped:
    k = reshaped[0]
    parts.append(f"{len(reshaped)} of another shape (e.g. {k}: {saved[k]} saved, "
                 f"{wanted[k]} wanted)")
  message = f"{where}: its parameters do not fit --config's model ({'; '.join(parts)})"
  if saved_model is None:
    return message + ("; the step has no saved config to compare: resume with the config "
                      "the run was trained with, or train into a new workdir")
  flat_saved, flat_new = _flatten(saved_model), _flatten(model)
  differ = [k for k in sorted(set(flat_saved) | set(flat_new))
            if k in flat_saved and flat_saved[k] != flat_new.get(k)
            or k not in flat_saved and flat_new[k] not in (False, None, 0, "", [])]
  if not differ:
    return message + ("; the model config is the one the step was saved with, so the code's "
                      "model changed: resume with the code the run was trained with")
  shown = differ[:4]
  # A switch newer than the run was off in it (a newer option's "no key" is its off value).
  back = {k: flat_saved[k] if k in flat_saved else False for k in shown
          if k in flat_saved or isinstance(flat_new[k], bool)}
  overrides = " ".join(f"--config.model.{k.replace('/', '.')}={_override_value(v)}"
                       for k, v in back.items())
  changes = ", ".join(f"model.{k.replace('/', '.')} (saved {flat_saved.get(k, 'absent')!r}, "
                      f"--config {flat_new.get(k, 'absent')!r})" for k in shown)
  more = f" and {len(differ) - len(shown)} more" if len(differ) > len(shown) else ""
  how = overrides or "the run's own config"
  return (f"{message}; the model config differs from the one the step was saved with in "
          f"{changes}{more}: resume with {how}, or train into a new workdir")


def _is_step_dir(path: epath.Path) -> bool:
  return path.is_dir() and path.name.isdigit() and (path / "state").is_dir()


def _latest_committed_step(root: epath.Path) -> int | None:
  if not root.is_dir():
    return None
  steps = [int(p.name) for p in root.iterdir() if _is_step_dir(p)]
  return max(steps) if steps else None


def checkpoint_location(path: PathLike) -> tuple[epath.Path, int]:
  """(manager root, step) of a checkpoint root, a workdir, or one step directory."""
  path = paths.as_path(path)
  if _is_step_dir(path):
    return path.parent, int(path.name)
  for root in (path, path / CHECKPOINT_SUBDIR):
    step = _latest_committed_step(root)
    if step is not None:
      return root, step
  raise FileNotFoundError(f"{path}: not a checkpoint (expected a step directory with state/, "
                          f"a checkpoint root holding such steps, or a workdir with "
                          f"{CHECKPOINT_SUBDIR}/)")


def resolve_init(workdir: PathLike, config: Any) -> InitSource:
  """The start of a run, by precedence: workdir checkpoint, `config.resume`,
  `config.init_from`, scratch (see the module docstring)."""
  root = paths.as_path(workdir) / CHECKPOINT_SUBDIR
  step = _latest_committed_step(root)
  if step is not None:
    return InitSource("workdir", root, step)
  resume = str(config.get("resume", "") or "")
  if resume:
    r_root, r_step = checkpoint_location(resume)
    return InitSource("resume", r_root, r_step)
  init_from = str(config.get("init_from", "") or "")
  if init_from:
    path = paths.as_path(init_from)
    if not path.exists():
      raise FileNotFoundError(f"config.init_from: {path} does not exist")
    return InitSource("init_from", path, None)
  return InitSource("scratch")


# ------------------------------------------------------------------------------------------
# Parameters from a file (init_from)
# ------------------------------------------------------------------------------------------


def _flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
  out = {}
  for k, v in tree.items():
    key = f"{prefix}{k}"
    if isinstance(v, Mapping):
      out.update(_flatten(v, key + "/"))
    else:
      out[key] = v
  return out


def read_params_file(path: PathLike, collection: str = "params") -> dict[str, np.ndarray]:
  """{'/'-joined path: array} of one variable collection from `.npz`, `.safetensors` or Orbax.

  Orbax: a step directory / checkpoint root / workdir (its `state.<collection>`), or a
  directory written by `ocp.StandardCheckpointer` holding a variables tree (`params`,
  `batch_stats`, as `python -m drivemvs_jax.convert` writes) or a bare params tree. Flat
  files may use '/' or '.' as separator; keys are `<collection>/...`, and unprefixed keys
  count as params. A collection the file lacks reads as {}.
  """
  path = paths.as_path(path)
  prefix = f"{collection}/"
  if path.is_file():
    out = {}
    for k, v in _read_flat_file(path).items():
      if k.startswith(prefix):
        out[k[len(prefix):]] = v
      elif collection == "params" and not k.startswith("batch_stats/"):
        out[k] = v
    return out
  tree = _restore_tree(path)
  bare = tree if collection == "params" else {}  # a bare params tree has no collection key
  found = tree.get(collection, bare) if isinstance(tree, Mapping) else bare
  return {k: np.asarray(v) for k, v in _flatten(found).items()}


def _read_flat_file(path: epath.Path) -> dict[str, np.ndarray]:
  """{'/'-joined key: array} of a `.npz` / `.safetensors` file ('.' separators become '/')."""
  if path.suffix == ".npz":
    # Read whole (any epath); np.load needs a seekable file.
    with np.load(io.BytesIO(path.read_bytes()), allow_pickle=False) as z:
      flat = {k: np.asarray(z[k]) for k in z.files}
  elif path.suffix == ".safetensors":
    from safetensors.numpy import load, load_file  # pylint: disable=g-import-not-at-top
    flat = dict(load_file(os.fspath(path)) if paths.is_local(path) else load(path.read_bytes()))
  else:
    raise ValueError(f"config.init_from: {path}: unsupported file '{path.suffix}'; expected "
                     ".npz, .safetensors or an Orbax checkpoint directory")
  return {(k.replace(".", "/") if "/" not in k else k): v for k, v in flat.items()}


def _restore_tree(path: epath.Path) -> Any:
  """The saved tree of an Orbax step / checkpoint root / workdir (its `state`) or directory."""
  try:
    root, step = checkpoint_location(path)
    return _restore_numpy(root / str(step) / "state")
  except FileNotFoundError:
    return _restore_numpy(path)


def _restore_numpy(directory: epath.Path) -> Any:
  """A saved pytree as host numpy arrays (no devices or shardings involved, any topology)."""
  ckptr = ocp.PyTreeCheckpointer()
  meta = ckptr.metadata(directory)
  tree = getattr(getattr(meta, "item_metadata", meta), "tree", None)
  if tree is None:
    tree = meta.tree
  restore_args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), tree)
  return ckptr.restore(directory, args=ocp.args.PyTreeRestore(restore_args=restore_args))


@dataclasses.dataclass
class LoadReport:
  loaded: list[str]
  skipped: list[str]      # matched an init_dont_load pattern
  missing: list[str]      # in the model, not in the file (kept at init)
  unused: list[str]       # in the file, not in the model

  def summary(self) -> str:
    return (f"loaded {len(self.loaded)}, skipped {len(self.skipped)} (init_dont_load), "
            f"missing {len(self.missing)} (kept at init), unused {len(self.unused)}")


def in_model_layout(flat: Mapping[str, Any], model_config: Any) -> dict[str, Any]:
  """Flat params in the transformer-block layout of `model_config` (its `scan_blocks`).

  Converted weights are written per block (`.../blocks_{i}`), a `scan_blocks=True` model
  holds runs of blocks stacked (`.../blocks_scan_{a}_{b}`); either loads into either.
  """
  from drivemvs_jax.convert import common, vit_dpt  # pylint: disable=g-import-not-at-top
  tree = common.unflatten_tree({tuple(k.split("/")): v for k, v in flat.items()})
  layout = {}
  if model_config.get("scan_blocks", False):
    for block_path, runs in vit_dpt.drivemvs_block_layout(model_config).items():
      node = tree
      for k in block_path:
        node = node.get(k) if isinstance(node, Mapping) else None
      if isinstance(node, Mapping):  # a file without that encoder leaves it alone
        layout[block_path] = runs
  return _flatten(vit_dpt.apply_block_layout(tree, layout))


def load_params(params: PyTree, path: PathLike, dont_load: Sequence[str] = (),
                model_config: Any = None, collection: str = "params"
                ) -> tuple[PyTree, LoadReport]:
  """`params` with every leaf found in the file replaced (same shape and dtype required).

  Leaves whose path matches a `dont_load` regex (`re.search`) keep their initial values, as
  do leaves the file lacks. Shardings of the replaced leaves are those of `params`. With
  `model_config`, the file's transformer blocks are first brought into that model's layout
  (`in_model_layout`). `collection="batch_stats"` loads BatchNorm statistics the same way.
  """
  flat = read_params_file(path, collection)
  if model_config is not None:
    flat = in_model_layout(flat, model_config)
  rxs = [re.compile(r) for r in dont_load]
  report = LoadReport([], [], [], [])
  seen = set()

  def replace(p, x):
    key = optim.path_str(p)
    if any(rx.search(key) for rx in rxs):
      report.skipped.append(key)
      seen.add(key)
      return x
    if key not in flat:
      report.missing.append(key)
      return x
    seen.add(key)
    value = np.asarray(flat[key])
    if tuple(value.shape) != tuple(x.shape):
      raise ValueError(f"config.init_from {path}: '{key}' has shape {value.shape}, the model "
                       f"expects {tuple(x.shape)}")
    value = value.astype(x.dtype)
    report.loaded.append(key)
    sharding = getattr(x, "sharding", None)
    return jax.device_put(value, sharding) if sharding is not None else value

  new = jax.tree_util.tree_map_with_path(replace, params)
  report.unused = sorted(set(flat) - seen)
  return new, report


def restore_variables(workdir: PathLike, step: int | None = None) -> dict[str, Any]:
  """The model variables (`params`, `batch_stats`) of a training run, as host arrays.

  For evaluation and prediction: restores the `state` item of `W/checkpoints/<step>` (default
  the latest committed step) without a target, so no model or mesh is needed.
  """
  root = paths.as_path(workdir) / CHECKPOINT_SUBDIR
  if not root.is_dir():
    raise FileNotFoundError(f"{root}: no checkpoints (expected a training run's workdir)")
  checkpointer = Checkpointer(root, keep=None, async_save=False)
  try:
    if step is None:
      step = checkpointer.latest_step()
      if step is None:
        raise FileNotFoundError(f"{root}: no committed checkpoint step")
    out = checkpointer.manager.restore(
        int(step), args=ocp.args.Composite(state=ocp.args.StandardRestore()))
  finally:
    checkpointer.close()
  state = out["state"]
  variables = {"params": state["params"]}
  if state.get("batch_stats"):
    variables["batch_stats"] = state["batch_stats"]
  return variables
