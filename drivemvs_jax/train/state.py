"""The train state and its sharded creation (eval_shape -> shardings -> jit(init)).

  TrainState(step, params, batch_stats, opt_state, rng)

`rng` is a raw uint32[2] key (`jax.random.PRNGKey`), so Orbax saves it like any array; the
per-step key is `fold_in(rng, step)`, which makes a resumed run draw the same randomness as an
uninterrupted one. Parameters are unboxed (no LogicallyPartitioned) before Optax and Orbax see
them; their logical axis names are read from the boxed abstract tree first and turned into
shardings (`sharding.state_shardings`).
"""

from __future__ import annotations

from typing import Any, Callable, Mapping

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from drivemvs_jax.train import sharding as sharding_lib

PyTree = Any


@flax.struct.dataclass
class TrainState:
  """Everything a training step reads and writes (one pytree; checkpointed as a whole).

  Attributes:
    step: int32 scalar, number of updates applied.
    params: model parameters (unboxed).
    batch_stats: BatchNorm running statistics (`{}` when the model has none).
    opt_state: the optax state.
    rng: uint32[2] base key of the run.
  """
  step: jax.Array
  params: PyTree
  batch_stats: PyTree
  opt_state: PyTree
  rng: jax.Array

  @property
  def variables(self) -> dict[str, PyTree]:
    """Model variables for `model.apply`."""
    out = {"params": self.params}
    if self.batch_stats:
      out["batch_stats"] = self.batch_stats
    return out


def init_state(variables: Mapping[str, PyTree], tx: optax.GradientTransformation,
               rng: jax.Array) -> TrainState:
  """A TrainState at step 0 from (possibly boxed) model variables."""
  variables = nn.meta.unbox(dict(variables))
  params = variables["params"]
  return TrainState(step=jnp.zeros((), jnp.int32), params=params,
                    batch_stats=variables.get("batch_stats", {}),
                    opt_state=tx.init(params), rng=jnp.asarray(rng, jnp.uint32))


def abstract_train_state(model_init_fn: Callable[[jax.Array], Mapping[str, PyTree]],
                         tx: optax.GradientTransformation, rng: jax.Array, *,
                         abstract_variables: Mapping[str, PyTree] | None = None
                         ) -> tuple[TrainState, dict[str, tuple]]:
  """(abstract TrainState of ShapeDtypeStructs, {param path: logical names}) without compute.

  `abstract_variables` (the boxed `jax.eval_shape(model_init_fn, rng)`) skips re-tracing the
  model when the caller already has it.
  """
  boxed = abstract_variables
  if boxed is None:
    boxed = jax.eval_shape(model_init_fn, rng)
  names = sharding_lib.logical_axes(boxed["params"])
  abstract = jax.eval_shape(lambda v, r: init_state(v, tx, r), boxed, rng)
  return abstract, names


def create_train_state(model_init_fn: Callable[[jax.Array], Mapping[str, PyTree]],
                       tx: optax.GradientTransformation, rng: jax.Array, mesh, rules=None, *,
                       fsdp_min_size: int = sharding_lib.DEFAULT_FSDP_MIN_SIZE
                       ) -> tuple[TrainState, TrainState]:
  """Initialises the state directly into its shardings.

  Args:
    model_init_fn: `rng -> variables` (e.g. `lambda r: init_variables(model, batch, r)`);
      params may be boxed with logical axis names.
    tx: the optimiser.
    rng: uint32[2] key; params are initialised from it, and it becomes `state.rng`.
    mesh, rules: see `sharding.state_shardings`.

  Returns:
    (state, state_shardings): the initialised state and the NamedSharding tree used for it
    (also the jit in/out shardings of the train step and the restore target).
  """
  rng = jnp.asarray(rng, jnp.uint32)
  abstract, names = abstract_train_state(model_init_fn, tx, rng)
  shardings = sharding_lib.state_shardings(abstract, mesh, rules, param_names=names,
                                           fsdp_min_size=fsdp_min_size)
  return init_into_shardings(model_init_fn, tx, rng, mesh, shardings), shardings


def init_into_shardings(model_init_fn: Callable[[jax.Array], Mapping[str, PyTree]],
                        tx: optax.GradientTransformation, rng: jax.Array, mesh,
                        shardings: TrainState) -> TrainState:
  """`init_state(model_init_fn(rng), tx, rng)` in one jit whose outputs land directly on
  `shardings` (no replicated copy of the parameters is ever built)."""
  init = jax.jit(lambda r: init_state(model_init_fn(r), tx, r),
                 in_shardings=sharding_lib.replicated(mesh), out_shardings=shardings)
  return init(rng)


def abstract_with_shardings(abstract: TrainState, shardings: TrainState) -> TrainState:
  """The restore target: ShapeDtypeStructs with the given shardings."""
  return sharding_lib.with_shardings(abstract, shardings)
