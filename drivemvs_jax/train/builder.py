"""The train step of a config, built once for the loop and for the benchmarks.

`build_training(config, batch_shapes, mesh)` traces the model abstractly, builds the optimiser
and its per-group schedules, derives the state shardings from the parameters' logical axis
names and jits the step with them. Nothing is allocated: `Training.init_state()` initialises
the state directly into its shardings, `Training.abstract_state()` gives ShapeDtypeStructs on
them (the restore target, and what `bench.train_memory` compiles against).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import optax
from jax.sharding import Mesh

from drivemvs_jax import batch as batch_lib
from drivemvs_jax.models import drivemvs
from drivemvs_jax.train import optim
from drivemvs_jax.train import sharding as sharding_lib
from drivemvs_jax.train import state as state_lib
from drivemvs_jax.train import step as step_lib

PyTree = Any


def init_batch(shapes: Mapping[str, Any]) -> dict[str, jax.Array]:
  """A valid one-clip batch with the trailing shapes of `shapes` (anything with .shape and
  .dtype), built inside jit (no large constants)."""
  out = {}
  for key, x in shapes.items():
    shape, dtype = (1,) + tuple(x.shape[1:]), x.dtype
    if key in (batch_lib.K, batch_lib.CAM_T_WORLD):
      # Identity intrinsics / poses: invertible, and parameter shapes do not depend on values.
      out[key] = jnp.broadcast_to(jnp.eye(shape[-1], dtype=dtype), shape)
    elif key == batch_lib.DEPTH_RANGE:
      out[key] = jnp.broadcast_to(jnp.asarray([1.0, 100.0], dtype), shape)
    else:
      out[key] = jnp.ones(shape, dtype)
  return out


@dataclasses.dataclass(frozen=True)
class Training:
  """The pieces of one training setup (see `build_training`)."""
  model: nn.Module
  mesh: Mesh
  tx: optax.GradientTransformation
  lr_fns: Mapping[str, Callable[[Any], Any]]
  abstract: state_lib.TrainState          # ShapeDtypeStructs (unboxed params), no shardings
  shardings: state_lib.TrainState         # NamedSharding per leaf
  train_step: Callable[..., Any]          # jitted (state, global batch) -> (state, metrics)
  model_init: Callable[[jax.Array], Mapping[str, PyTree]]
  rng: jax.Array

  def init_state(self) -> state_lib.TrainState:
    """A fresh state (params from `rng`), initialised directly into its shardings."""
    return state_lib.init_into_shardings(self.model_init, self.tx, self.rng, self.mesh,
                                         self.shardings)

  def abstract_state(self) -> state_lib.TrainState:
    """ShapeDtypeStructs on the state's shardings (restore target, compile-only input)."""
    return state_lib.abstract_with_shardings(self.abstract, self.shardings)

  def variable_shardings(self) -> dict[str, Any]:
    """Shardings of the model variables {'params', ['batch_stats']} (the eval step's input)."""
    out = {"params": self.shardings.params}
    if self.abstract.batch_stats:
      out["batch_stats"] = self.shardings.batch_stats
    return out


def build_training(config: ml_collections.ConfigDict, batch_shapes: Mapping[str, Any],
                   mesh: Mesh, rng: jax.Array | None = None) -> Training:
  """The model, optimiser, state shardings and jitted train step of a run's config.

  Args:
    config: a run config (`model`, `optim`, `loss`, `train.num_steps`, optional
      `sharding_rules` and `train.fsdp_min_size`).
    batch_shapes: key -> array or ShapeDtypeStruct of one batch (only trailing shapes and
      dtypes are used: the model is initialised on one clip).
    mesh: the device mesh (`sharding.make_mesh(config.mesh)`).
    rng: the run's key (default `PRNGKey(config.train.seed)`); params are initialised from it
      and it becomes `state.rng`.
  """
  if rng is None:
    rng = jax.random.PRNGKey(int(config.train.get("seed", 0)))
  rules = sharding_lib.normalize_rules(config.get("sharding_rules"))
  model = drivemvs.build_model(config.model)
  model_init = lambda r: drivemvs.init_variables(model, init_batch(batch_shapes), r)
  boxed = jax.eval_shape(model_init, rng)
  tx, lr_fns = optim.build_optimizer(config.optim, nn.meta.unbox(boxed["params"]),
                                     total_steps=int(config.train.num_steps))
  abstract, names = state_lib.abstract_train_state(model_init, tx, rng,
                                                    abstract_variables=boxed)
  shardings = sharding_lib.state_shardings(
      abstract, mesh, rules, param_names=names,
      fsdp_min_size=int(config.train.get("fsdp_min_size", sharding_lib.DEFAULT_FSDP_MIN_SIZE)))
  train_step = sharding_lib.jit_train_step(
      step_lib.make_train_step(step_lib.model_loss_fn(model, config.loss), tx, lr_fns,
                               micro_batches=int(config.train.get("grad_accum_steps", 1))),
      shardings, mesh)
  return Training(model=model, mesh=mesh, tx=tx, lr_fns=lr_fns, abstract=abstract,
                  shardings=shardings, train_step=train_step, model_init=model_init,
                  rng=rng)
