"""Mesh, parameter/state shardings, global batches and the sharded jit (DESIGN §7).

One mesh with axes ('data', 'fsdp', 'tensor'), all `AxisType.Auto` (GSPMD propagation; the
jax default `Explicit` rejects FSDP-sharded dots at trace time). How a leaf is sharded:

1. logical axis names, when the model boxed the parameter (`nn.with_logical_partitioning`,
   names in `models/layers.py`), mapped to mesh axes by the config's rules;
2. mesh axes are dropped from any dimension they do not divide (a 1-channel head stays whole);
3. shape-based FSDP fallback: a leaf of at least `fsdp_min_size` values that does not use
   'fsdp' yet gets it on its largest free dimension divisible by the fsdp size, so
   unannotated parameters (and every model) shard too;
4. optimiser-state leaves take the sharding of the parameter whose path is a suffix of
   theirs and whose shape matches (AdamW mu/nu); everything else goes through 2-3.

With the default mesh (fsdp = tensor = 1) every parameter is replicated and the batch is split
over 'data': plain data parallelism.

Processes: `initialize_distributed` (config.distributed = auto | on | off) lets
`jax.distributed.initialize` detect the cluster; `check_layout` checks mesh and global batch
against the devices and processes before anything else is built.

Batches: each process hands its local numpy batch to `shard_batch`, which builds global arrays
with `jax.make_array_from_process_local_data`, the batch axis split over ('data', 'fsdp').
"""

from __future__ import annotations

import logging
import math
import os
import socket
from typing import Any, Callable, Mapping, Sequence

import flax.linen as nn
import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec as P

from drivemvs_jax.train import optim

PyTree = Any
MESH_AXES = ("data", "fsdp", "tensor")
BATCH_AXES = ("data", "fsdp")

# Logical name -> mesh axes. With fsdp = tensor = 1 these are all no-ops (data parallel).
DEFAULT_RULES = (
    ("batch", ("data", "fsdp")),
    ("embed", "fsdp"),
    ("mlp", "tensor"),
    ("heads", "tensor"),
    ("qkv", "tensor"),
    ("conv_in", None),
    ("conv_out", "fsdp"),
    ("layers", None),
)
DEFAULT_FSDP_MIN_SIZE = 1024

_log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------------
# Distributed initialisation and mesh
# ------------------------------------------------------------------------------------------

DISTRIBUTED_MODES = ("auto", "on", "off")
DEFAULT_DISTRIBUTED_TIMEOUT_S = 300    # jax.distributed.initialize's own default

# What `jax.distributed.initialize()` raises when neither its arguments, JAX_COORDINATOR_ADDRESS
# nor any cluster it knows (Open MPI, SLURM, GCE/GKE TPU, Kubernetes; mpi4py is opt-in) gives a
# coordinator: JAX's own "not a cluster" outcome (jax/_src/distributed.py, State.initialize,
# jax 0.10.2), raised before anything is set up. tests/train/test_distributed.py runs the real
# call in a cluster-free environment, so a JAX release that words it differently fails there
# rather than on a cluster.
_JAX_NOT_A_CLUSTER = "coordinator_address should be defined"


class LayoutError(ValueError):
  """The distributed, mesh or batch settings do not fit the processes and devices found (or
  each other). The message is one line naming the flag or variable to change."""


def _env_int(name: str) -> int | None:
  value = os.environ.get(name, "")
  try:
    return int(value) if value else None
  except ValueError as e:
    raise LayoutError(f"environment variable {name}={value!r}: expected an integer") from e


def _distributed_is_initialized() -> bool:
  fn = getattr(jax.distributed, "is_initialized", None)
  if fn is not None:
    return bool(fn())
  from jax._src import distributed  # pylint: disable=g-import-not-at-top
  return distributed.global_state.client is not None


def _backends_initialized() -> bool:
  """Whether this process already created its XLA backends (jax.devices(), a computation):
  after that `jax.distributed.initialize` refuses to run."""
  from jax._src import xla_bridge  # pylint: disable=g-import-not-at-top
  return xla_bridge.backends_are_initialized()


def _explicit_env() -> dict[str, Any]:
  """`jax.distributed.initialize` arguments from JAX_NUM_PROCESSES > 1 (JAX itself reads only
  JAX_COORDINATOR_ADDRESS and JAX_LOCAL_DEVICE_IDS), else {} (JAX detects the cluster)."""
  num = _env_int("JAX_NUM_PROCESSES")
  if num is None or num <= 1:
    return {}
  addr = os.environ.get("JAX_COORDINATOR_ADDRESS", "")
  pid = _env_int("JAX_PROCESS_ID")
  if not addr or pid is None:
    raise LayoutError(f"JAX_NUM_PROCESSES={num} needs JAX_COORDINATOR_ADDRESS (host:port) and "
                      f"JAX_PROCESS_ID; found address={addr!r}, process id={pid!r}")
  kw: dict[str, Any] = dict(coordinator_address=addr, num_processes=num, process_id=pid)
  local = os.environ.get("JAX_LOCAL_DEVICE_IDS", "")
  if local:
    try:
      kw["local_device_ids"] = [int(i) for i in local.split(",")]
    except ValueError as e:
      raise LayoutError(f"JAX_LOCAL_DEVICE_IDS={local!r}: expected comma-separated "
                        "integers") from e
  return kw


def initialize_distributed(mode: str = "auto",
                           timeout_s: int = DEFAULT_DISTRIBUTED_TIMEOUT_S) -> tuple[int, int]:
  """Joins this process to its cluster with `jax.distributed.initialize` (config.distributed).

  Modes:
    auto  `jax.distributed.initialize()` detects the cluster itself (Open MPI, SLURM, TPU VM
          metadata, GKE, Kubernetes, JAX_COORDINATOR_ADDRESS); only JAX's own "not a cluster"
          outcome falls back to one process. Explicit variables take precedence:
          JAX_NUM_PROCESSES > 1 with JAX_COORDINATOR_ADDRESS (host:port) and JAX_PROCESS_ID
          (optionally JAX_LOCAL_DEVICE_IDS, comma-separated).
    on    the same, but finding no cluster is an error.
    off   never initialises: one process.
  `timeout_s` is `initialization_timeout` (how long to wait for the other processes). Safe to
  call twice. A process whose JAX backends already exist (something queried the devices
  first) cannot join a cluster: an error unless `auto` found no explicit variables, where it
  stays one process with a warning (in-process tests).

  Returns:
    (process_index, process_count).
  """
  if mode not in DISTRIBUTED_MODES:
    raise LayoutError(f"--config.distributed={mode!r}: expected one of 'auto', 'on', 'off'")
  try:
    timeout = int(timeout_s)
  except (TypeError, ValueError):
    timeout = 0
  if timeout <= 0 or timeout != timeout_s or isinstance(timeout_s, bool):
    raise LayoutError(f"--config.distributed_timeout_s={timeout_s!r}: expected a positive "
                      "whole number of seconds")
  if _distributed_is_initialized():
    return jax.process_index(), jax.process_count()
  if mode == "off":
    if (_env_int("JAX_NUM_PROCESSES") or 0) > 1:
      _log.warning("config.distributed='off': ignoring JAX_NUM_PROCESSES=%s",
                   os.environ["JAX_NUM_PROCESSES"])
    _log.info("config.distributed='off': one process, jax.distributed not initialised")
    return jax.process_index(), jax.process_count()
  kwargs = _explicit_env()
  how = "the JAX_* variables" if kwargs else "JAX's cluster auto-detection"
  if _backends_initialized():
    if mode == "on" or kwargs:
      raise LayoutError(f"--config.distributed={mode!r} with {how}: JAX's backends were "
                        "already initialised in this process (devices queried or a "
                        "computation run before the loop), so jax.distributed.initialize "
                        "cannot run; start the loop before touching JAX")
    _log.warning("config.distributed='auto': JAX's backends already exist in this process, "
                 "jax.distributed.initialize cannot run; continuing as one process")
    return jax.process_index(), jax.process_count()
  _log.info("jax.distributed.initialize via %s%s (initialization_timeout %d s)", how,
            f" ({kwargs})" if kwargs else "", timeout)
  try:
    jax.distributed.initialize(**kwargs, initialization_timeout=timeout)
  except ValueError as e:
    if _JAX_NOT_A_CLUSTER not in str(e):
      raise LayoutError(f"jax.distributed.initialize: {e} (set JAX_COORDINATOR_ADDRESS, "
                        "JAX_NUM_PROCESSES and JAX_PROCESS_ID together, or launch under "
                        "SLURM / Open MPI / a TPU VM; --config.distributed=off for one "
                        "process)") from e
    if mode == "on":
      raise LayoutError("--config.distributed='on': jax.distributed.initialize found no "
                        "cluster (no Open MPI, SLURM, TPU VM, GKE or Kubernetes environment, "
                        "no JAX_COORDINATOR_ADDRESS); launch under one, set the JAX_* "
                        "variables, or use --config.distributed=auto") from e
    _log.info("jax.distributed.initialize found no cluster: one process")
  return jax.process_index(), jax.process_count()


def describe_layout() -> str:
  """This process, its devices and the global devices, on one line (start-of-run log)."""
  local = jax.local_devices()
  kinds = ", ".join(sorted({d.device_kind for d in local}))
  return (f"process {jax.process_index()} of {jax.process_count()} on {socket.gethostname()}: "
          f"{len(local)} local / {jax.device_count()} global {jax.default_backend()} devices "
          f"({kinds}), local device ids {[d.id for d in local]}")


def mesh_shape(mesh_cfg: Mapping[str, int], num_devices: int) -> tuple[int, int, int]:
  """(data, fsdp, tensor) sizes; one -1 is filled with the remaining devices."""
  sizes = []
  for name in MESH_AXES:
    value = mesh_cfg.get(name, 1)
    try:
      sizes.append(int(value))
    except (TypeError, ValueError) as e:
      raise LayoutError(f"--config.mesh.{name}={value!r}: expected an int") from e
  named = dict(zip(MESH_AXES, sizes))
  fill = [i for i, s in enumerate(sizes) if s == -1]
  if len(fill) > 1:
    raise LayoutError(f"--config.mesh: at most one axis may be -1, found {named}")
  if any(s == 0 or s < -1 for s in sizes):
    raise LayoutError(f"--config.mesh: sizes must be positive or -1, found {named}")
  if fill:
    rest = math.prod(s for s in sizes if s != -1)
    if num_devices % rest:
      raise LayoutError(f"--config.mesh {named}: {num_devices} devices are not divisible by "
                        f"the fixed axes' product {rest}; change --config.mesh.*")
    sizes[fill[0]] = num_devices // rest
  if math.prod(sizes) != num_devices:
    raise LayoutError(f"--config.mesh {named}: product {math.prod(sizes)} != {num_devices} "
                      f"devices; set --config.mesh.data / fsdp / tensor to multiply to "
                      f"{num_devices}, or one of them to -1")
  return tuple(sizes)


def check_layout(mesh_cfg: Mapping[str, int], batch_size: Any, *, num_devices: int,
                 process_count: int, grad_accum_steps: Any = 1) -> tuple[int, int, int]:
  """The mesh sizes, after checking that mesh and global batch fit the devices and processes.

  The loop calls this first, before data and model exist. Rules: data * fsdp * tensor =
  devices (`mesh_shape`); the global batch divides over the batch axes data * fsdp (one slice
  per device group); data * fsdp is a multiple of the process count, since every process reads
  its own slice of the batch (so the global batch divides over the processes too); with
  gradient accumulation each of the `grad_accum_steps` micro-batches divides over data * fsdp.

  Returns:
    (data, fsdp, tensor).

  Raises:
    LayoutError: one line naming `--config.mesh.*` or `--config.train.batch_size`.
  """
  sizes = mesh_shape(mesh_cfg, num_devices)
  data, fsdp, _ = sizes
  dp = data * fsdp
  if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or (
      batch_size <= 0):
    raise LayoutError(f"--config.train.batch_size={batch_size!r}: expected a positive int "
                      "(the global batch over all processes and devices)")
  if batch_size % dp:
    raise LayoutError(f"--config.train.batch_size={batch_size} does not divide over the mesh's "
                      f"batch axes data x fsdp = {data} x {fsdp} = {dp}; use a multiple of "
                      f"{dp} (e.g. {-(-batch_size // dp) * dp}) or change --config.mesh.data / "
                      "--config.mesh.fsdp")
  if isinstance(grad_accum_steps, bool) or not isinstance(grad_accum_steps, (int, np.integer)) or (
      grad_accum_steps < 1):
    raise LayoutError(f"--config.train.grad_accum_steps={grad_accum_steps!r}: expected a "
                      "positive int (micro-batches per update; 1 = off)")
  if batch_size % (dp * grad_accum_steps):
    raise LayoutError(f"--config.train.batch_size={batch_size} does not split into "
                      f"--config.train.grad_accum_steps={grad_accum_steps} micro-batches that "
                      f"each divide over data x fsdp = {dp}; use a multiple of "
                      f"{dp * grad_accum_steps}")
  if dp % process_count:
    raise LayoutError(f"--config.mesh.data x --config.mesh.fsdp = {data} x {fsdp} = {dp} is no "
                      f"multiple of the {process_count} processes: each process reads its own "
                      "slice of the batch, so the batch axes must span every process (move "
                      "devices from --config.mesh.tensor to data or fsdp)")
  return sizes


def make_mesh(mesh_cfg: Mapping[str, int], devices: Sequence[Any] | None = None) -> Mesh:
  """The ('data', 'fsdp', 'tensor') mesh over `devices` (default: all), Auto axis types."""
  devices = list(jax.devices() if devices is None else devices)
  shape = mesh_shape(mesh_cfg, len(devices))
  return jax.make_mesh(shape, MESH_AXES, axis_types=(AxisType.Auto,) * len(MESH_AXES),
                       devices=devices)


def local_data_mesh(num_devices: int) -> Mesh:
  """The ('data', 'fsdp', 'tensor') mesh of this process's first `num_devices` local devices,
  all on 'data' (num_devices x 1 x 1): data-parallel inference (evaluation, prediction).

  Built from the devices in their local order rather than with `jax.make_mesh`, whose
  topology-aware ordering refuses some subsets of a TPU slice (3 of 4 chips); a batch split
  into independent rows needs no collectives to order.
  """
  local = jax.local_devices()
  if isinstance(num_devices, bool) or not 1 <= int(num_devices) <= len(local):
    raise LayoutError(f"local_data_mesh: num_devices={num_devices!r}; expected 1..{len(local)} "
                      "(the local devices)")
  devices = np.asarray(local[:int(num_devices)], dtype=object).reshape(int(num_devices), 1, 1)
  return Mesh(devices, MESH_AXES, axis_types=(AxisType.Auto,) * len(MESH_AXES))


# ------------------------------------------------------------------------------------------
# Parameter and state shardings
# ------------------------------------------------------------------------------------------


def normalize_rules(rules: Sequence[Sequence[Any]] | None) -> tuple[tuple[str, Any], ...]:
  """Rules as ((logical, mesh axes or None), ...); accepts lists from configs."""
  if rules is None:
    return DEFAULT_RULES
  out = []
  for item in rules:
    if len(item) != 2:
      raise ValueError(f"sharding_rules: expected (logical, mesh_axes) pairs, found {item!r}")
    logical, axes = item
    if isinstance(axes, (list, tuple)):
      axes = tuple(axes) if axes else None
      for a in axes or ():
        if a not in MESH_AXES:
          raise ValueError(f"sharding_rules[{logical!r}]: unknown mesh axis {a!r}; expected "
                           f"one of {MESH_AXES}")
    elif axes is not None and axes not in MESH_AXES:
      raise ValueError(f"sharding_rules[{logical!r}]: unknown mesh axis {axes!r}; expected "
                       f"one of {MESH_AXES}")
    out.append((str(logical), axes))
  return tuple(out)


def logical_axes(boxed_tree: PyTree) -> dict[str, tuple[str | None, ...]]:
  """{'/'-joined path: logical names} of every boxed (LogicallyPartitioned) leaf."""
  out = {}
  is_box = lambda x: isinstance(x, nn.LogicallyPartitioned)
  for path, leaf in jax.tree_util.tree_flatten_with_path(boxed_tree, is_leaf=is_box)[0]:
    if is_box(leaf):
      out[optim.path_str(path)] = tuple(leaf.names)
  return out


def _axes_size(mesh: Mesh, axes) -> int:
  if axes is None:
    return 1
  axes = axes if isinstance(axes, tuple) else (axes,)
  return math.prod(mesh.shape[a] for a in axes)


def _spec_for(shape: tuple[int, ...], names: Sequence[str | None] | None, mesh: Mesh,
              rules, fsdp_min_size: int) -> P:
  """Steps 1-3 of the module docstring for one leaf."""
  rule_map = dict(rules)
  dims: list[Any] = [None] * len(shape)
  if names is not None and len(names) == len(shape):
    used = set()
    for i, name in enumerate(names):
      axes = rule_map.get(name) if name is not None else None
      if axes is None:
        continue
      axes_t = axes if isinstance(axes, tuple) else (axes,)
      if any(a in used for a in axes_t):      # a mesh axis may appear once per spec
        continue
      if shape[i] % _axes_size(mesh, axes):
        continue
      dims[i] = axes
      used.update(axes_t)
  fsdp = mesh.shape.get("fsdp", 1)
  used_axes = {a for d in dims if d is not None for a in (d if isinstance(d, tuple) else (d,))}
  if fsdp > 1 and "fsdp" not in used_axes and math.prod(shape) >= fsdp_min_size:
    free = [i for i, d in enumerate(dims) if d is None and shape[i] % fsdp == 0]
    if free:
      best = max(free, key=lambda i: (shape[i], -i))
      dims[best] = "fsdp"
  # Size-1 mesh axes shard nothing; drop them so specs read as what they do.
  clean = []
  for d in dims:
    axes_t = () if d is None else (d if isinstance(d, tuple) else (d,))
    axes_t = tuple(a for a in axes_t if mesh.shape[a] > 1)
    clean.append(None if not axes_t else (axes_t[0] if len(axes_t) == 1 else axes_t))
  return P(*clean)


def tree_specs(tree: PyTree, mesh: Mesh, rules=None, *,
               names_by_path: Mapping[str, Sequence[str | None]] | None = None,
               fsdp_min_size: int = DEFAULT_FSDP_MIN_SIZE) -> PyTree:
  """PartitionSpec per leaf of `tree` (arrays or ShapeDtypeStructs; boxed leaves allowed)."""
  rules = normalize_rules(rules)
  names_by_path = dict(names_by_path or {})
  names_by_path.update(logical_axes(tree))
  tree = nn.meta.unbox(tree)
  by_shape = {}   # param path -> (shape, spec) for the suffix match of optimiser state

  def spec(path, x):
    if not hasattr(x, "shape"):
      return P()
    p = optim.path_str(path)
    shape = tuple(x.shape)
    names = names_by_path.get(p)
    if names is None:
      parts = p.split("/")
      for k in range(1, len(parts)):
        hit = by_shape.get("/".join(parts[k:]))
        if hit is not None and hit[0] == shape:
          return hit[1]
    return _spec_for(shape, names, mesh, rules, fsdp_min_size)

  # Parameters with logical names first, so optimiser state can inherit from them (keyed by
  # their path and by the path below the top-level key, e.g. 'params/').
  for path, x in jax.tree_util.tree_flatten_with_path(tree)[0]:
    p = optim.path_str(path)
    if p in names_by_path and hasattr(x, "shape"):
      hit = (tuple(x.shape), _spec_for(tuple(x.shape), names_by_path[p], mesh, rules,
                                       fsdp_min_size))
      by_shape[p] = hit
      if "/" in p:
        by_shape.setdefault(p.split("/", 1)[1], hit)
  return jax.tree_util.tree_map_with_path(spec, tree)


def state_shardings(abstract_state: PyTree, mesh: Mesh, rules=None, *,
                    param_names: Mapping[str, Sequence[str | None]] | None = None,
                    params_key: str = "params",
                    fsdp_min_size: int = DEFAULT_FSDP_MIN_SIZE) -> PyTree:
  """NamedSharding per leaf of a (train) state tree.

  Args:
    abstract_state: the state's pytree of ShapeDtypeStructs/arrays (a TrainState, dict, ...).
      Parameter leaves may still be boxed.
    mesh: the mesh.
    rules: ((logical, mesh axes), ...) (default DEFAULT_RULES).
    param_names: {param path (relative to the params subtree): logical names}, from
      `logical_axes(boxed_params)` when the state's params are already unboxed.
    params_key: the attribute / key of the params subtree (its paths are prefixed with it).
    fsdp_min_size: leaves smaller than this are not FSDP-sharded by the shape fallback.
  """
  names = {f"{params_key}/{k}": v for k, v in (param_names or {}).items()}
  specs = tree_specs(abstract_state, mesh, rules, names_by_path=names,
                     fsdp_min_size=fsdp_min_size)
  return jax.tree.map(lambda s: NamedSharding(mesh, s), specs,
                      is_leaf=lambda x: isinstance(x, P))


def with_shardings(abstract: PyTree, shardings: PyTree) -> PyTree:
  """ShapeDtypeStructs carrying `shardings` (restore targets, jit shape checks)."""
  return jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s),
                      nn.meta.unbox(abstract), shardings)


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


def batch_sharding(mesh: Mesh) -> NamedSharding:
  """The batch axis over ('data', 'fsdp'), everything else whole."""
  return NamedSharding(mesh, P(BATCH_AXES))


# ------------------------------------------------------------------------------------------
# Batches
# ------------------------------------------------------------------------------------------


def shard_batch(local_batch: Mapping[str, Any], mesh: Mesh) -> dict[str, jax.Array]:
  """Global arrays from this process's numpy batch (leading axis = local batch).

  Each process passes its own shard (batch // process_count clips); the global batch is their
  concatenation in process order, split over ('data', 'fsdp').
  """
  sharding = batch_sharding(mesh)
  n_batch = mesh.shape["data"] * mesh.shape["fsdp"]
  out = {}
  for key, value in local_batch.items():
    arr = np.asarray(value)
    if arr.ndim == 0:
      raise ValueError(f"shard_batch: batch[{key!r}] is a scalar; every array needs a "
                       "leading batch axis")
    global_b = arr.shape[0] * jax.process_count()
    if global_b % n_batch:
      raise ValueError(f"shard_batch: batch[{key!r}] global batch {global_b} is not divisible "
                       f"by data*fsdp = {n_batch}")
    out[key] = jax.make_array_from_process_local_data(sharding, arr)
  return out


# ------------------------------------------------------------------------------------------
# Jit
# ------------------------------------------------------------------------------------------


def jit_train_step(step_fn: Callable[..., Any], state_sharding: PyTree, mesh: Mesh
                   ) -> Callable[..., Any]:
  """`jax.jit(step_fn)` for `step_fn(state, batch) -> (state, metrics)`.

  State in and out on `state_sharding` (donated: the old state's buffers are reused), the batch
  split over ('data', 'fsdp'), metrics replicated.
  """
  return jax.jit(step_fn, in_shardings=(state_sharding, batch_sharding(mesh)),
                 out_shardings=(state_sharding, replicated(mesh)), donate_argnums=(0,))


def describe_shardings(shardings: PyTree, limit: int = 12) -> list[str]:
  """'path: spec' lines of the sharded leaves (for the start-of-run log)."""
  lines = []
  for path, s in jax.tree_util.tree_flatten_with_path(shardings)[0]:
    if isinstance(s, NamedSharding) and any(d is not None for d in s.spec):
      lines.append(f"{optim.path_str(path)}: {s.spec}")
  if len(lines) > limit:
    lines = lines[:limit] + [f"... ({len(lines)} sharded leaves in all)"]
  return lines
