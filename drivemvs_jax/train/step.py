"""The pure train and eval steps.

  loss_fn(params, batch_stats, batch, rng) -> (loss, (terms, new_batch_stats))
  train_step(state, batch, rng, *, loss_fn, tx, lr_fns) -> (state, metrics)

`make_train_step` binds the dependencies and derives the step's key as
`fold_in(state.rng, state.step)`, giving `step_fn(state, batch)` for `sharding.jit_train_step`.

Gradient accumulation (`micro_batches` = k, `train.grad_accum_steps`): the step's batch [B,...]
is split into k micro-batches of B/k examples, run one after the other (`lax.scan`, so only one
micro-batch's activations are alive at a time), and the update is made once from the mean of
their gradients: for a loss that is a mean over examples this is the gradient of the whole
batch, so k micro-batches of B/k equal one batch of B (the optimiser step, learning rates and
step counter are those of one step). Micro-batch m holds examples m, m + k, m + 2k, ... so that
every device keeps its own examples (the batch is sharded in contiguous blocks along B).
Differences from one big batch, by construction: BatchNorm statistics are computed per
micro-batch and updated k times; losses whose normaliser spans the batch (a mean over all valid
pixels of the batch) become means of per-micro-batch means; the dropout key of micro-batch m is
`fold_in(key, m)`. The loss terms reported are the micro-batches' means.
Precision (`config.model.dtype`): parameters, optimiser state and BatchNorm statistics are
always float32; 'bfloat16' makes the model compute in bfloat16 (activations, matmuls and
convolutions: Flax casts each float32 parameter to the compute dtype where it is used). The
model's outputs are upcast to float32 before the loss (`float32_outputs`), so the loss, its terms
and the reductions over pixels are float32, and the gradients of the float32 parameters arrive in
float32 (a cotangent has its primal's dtype) for the optimiser.

Metrics: every loss term, `l2_grads` (global gradient norm before clipping), `l2_params`,
`l2_updates`, `lr/<group>` for every parameter group, and `finite` (1 when the loss and every
term and the gradient norm are finite; the loop stops on 0 and names the offending terms).
"""

from __future__ import annotations

import functools
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import optax

from drivemvs_jax import losses as losses_lib
from drivemvs_jax import metrics as metrics_lib
from drivemvs_jax.train import optim
from drivemvs_jax.train.state import TrainState

PyTree = Any
LossFn = Callable[[PyTree, PyTree, Mapping[str, jax.Array], jax.Array],
                  tuple[jax.Array, tuple[dict[str, jax.Array], PyTree]]]


def float32_outputs(outputs: PyTree) -> PyTree:
  """`outputs` with every floating-point array in float32 (others as they are): the loss of a
  bfloat16 model is computed from float32 predictions (bfloat16 keeps ~3 significant digits,
  too few for a mean over a few hundred thousand pixels)."""
  def up(x):
    x = jnp.asarray(x)
    return x.astype(jnp.float32) if jnp.issubdtype(x.dtype, jnp.floating) else x
  return jax.tree.map(up, outputs)


def model_loss_fn(model, loss_cfg) -> LossFn:
  """DriveMVS forward in training mode + `losses.total_loss` on float32 outputs, BatchNorm
  stats updated."""

  def loss_fn(params, batch_stats, batch, rng):
    variables = {"params": params}
    mutable = []
    if batch_stats:
      variables["batch_stats"] = batch_stats
      mutable = ["batch_stats"]
    outputs, updates = model.apply(variables, batch, train=True, rngs={"dropout": rng},
                                   mutable=mutable)
    loss, terms = losses_lib.total_loss(float32_outputs(outputs), batch, loss_cfg)
    return loss, (terms, updates.get("batch_stats", batch_stats))

  return loss_fn


def split_micro_batches(batch: Mapping[str, jax.Array], k: int) -> dict[str, jax.Array]:
  """[B,...] -> [k, B/k, ...] with micro-batch m = examples m, m + k, ... (device-local for a
  batch sharded in contiguous blocks whose size k divides)."""
  def split(x):
    b = x.shape[0]
    if b % k:
      raise ValueError(f"train.grad_accum_steps={k} does not divide the batch of {b}")
    return jnp.swapaxes(x.reshape(b // k, k, *x.shape[1:]), 0, 1)
  return {name: split(jnp.asarray(x)) for name, x in batch.items()}


def accumulated_gradients(loss_fn: LossFn, params: PyTree, batch_stats: PyTree,
                          batch: Mapping[str, jax.Array], rng: jax.Array, micro_batches: int):
  """`(loss, (terms, new_batch_stats)), grads` of `loss_fn` averaged over `micro_batches`
  micro-batches of `batch` (1: one call, exactly `jax.value_and_grad(loss_fn)`)."""
  grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
  if micro_batches == 1:
    return grad_fn(params, batch_stats, batch, rng)
  micro = split_micro_batches(batch, micro_batches)

  def body(carry, inputs):
    stats, grad_sum, loss_sum, terms_sum = carry
    index, micro_batch = inputs
    (loss, (terms, stats)), grads = grad_fn(params, stats, micro_batch,
                                            jax.random.fold_in(rng, index))
    grad_sum = jax.tree.map(jnp.add, grad_sum, grads)
    terms_sum = jax.tree.map(jnp.add, terms_sum, terms)
    return (stats, grad_sum, loss_sum + jnp.asarray(loss, jnp.float32), terms_sum), None

  # The carry's shapes: one micro-batch's terms, traced without running it.
  first = jax.tree.map(lambda x: x[0], micro)
  (_, (terms0, _)), _ = jax.eval_shape(grad_fn, params, batch_stats, first, rng)
  zeros = lambda tree: jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), tree)
  init = (batch_stats, zeros(params), jnp.zeros((), jnp.float32), zeros(terms0))
  (stats, grad_sum, loss_sum, terms_sum), _ = jax.lax.scan(
      body, init, (jnp.arange(micro_batches), micro))
  scale = 1.0 / micro_batches
  grads = jax.tree.map(lambda g: g * scale, grad_sum)
  terms = jax.tree.map(lambda t: t * scale, terms_sum)
  return (loss_sum * scale, (terms, stats)), grads


def train_step(state: TrainState, batch: Mapping[str, jax.Array], rng: jax.Array, *,
               loss_fn: LossFn, tx: optax.GradientTransformation,
               lr_fns: Mapping[str, Callable[[Any], Any]], micro_batches: int = 1
               ) -> tuple[TrainState, dict[str, jax.Array]]:
  """One optimiser update from `micro_batches` accumulated micro-batches of `batch`; pure
  (jit it with `sharding.jit_train_step`)."""
  (loss, (terms, new_stats)), grads = accumulated_gradients(
      loss_fn, state.params, state.batch_stats, batch, rng, int(micro_batches))
  updates, opt_state = tx.update(grads, state.opt_state, state.params)
  params = optax.apply_updates(state.params, updates)
  metrics = {k: jnp.asarray(v, jnp.float32) for k, v in terms.items()}
  metrics["loss"] = jnp.asarray(loss, jnp.float32)
  metrics["l2_grads"] = optax.tree.norm(grads)
  metrics["l2_params"] = optax.tree.norm(params)
  metrics["l2_updates"] = optax.tree.norm(updates)
  for name, lr in optim.learning_rates(lr_fns, state.step).items():
    metrics[f"lr/{name}"] = jnp.asarray(lr, jnp.float32)
  finite = jnp.isfinite(metrics["l2_grads"])
  for k, v in terms.items():
    finite &= jnp.isfinite(v)
  metrics["finite"] = (finite & jnp.isfinite(loss)).astype(jnp.float32)
  new_state = state.replace(step=state.step + 1, params=params, batch_stats=new_stats,
                            opt_state=opt_state)
  return new_state, metrics


def make_train_step(loss_fn: LossFn, tx: optax.GradientTransformation,
                    lr_fns: Mapping[str, Callable[[Any], Any]], micro_batches: int = 1):
  """`step_fn(state, batch) -> (state, metrics)` with the key `fold_in(state.rng, step)`,
  accumulating `micro_batches` micro-batches per update."""
  inner = functools.partial(train_step, loss_fn=loss_fn, tx=tx, lr_fns=lr_fns,
                            micro_batches=micro_batches)

  def step_fn(state, batch):
    return inner(state, batch, jax.random.fold_in(state.rng, state.step))

  return step_fn


def nonfinite_terms(metrics: Mapping[str, Any]) -> list[str]:
  """Names of the (host) metrics that are NaN/Inf, for the loop's error message."""
  return sorted(k for k, v in metrics.items() if not bool(jnp.all(jnp.isfinite(v))))


def make_eval_step(model) -> Callable[..., dict[str, jax.Array]]:
  """`eval_step(variables, batch) -> {depth, metrics per image}` (eval-mode forward).

  Metrics are `metrics.depth_metrics_jnp` per reference image `[B*T]` (MAE, AbsRel, tau, ...
  plus `valid` pixel counts); the loop averages them over images on the host.
  """

  def eval_step(variables, batch):
    outputs = model.apply(variables, batch, train=False)
    pred = outputs["depth"]
    gt = jnp.asarray(batch["depth"], jnp.float32)
    b, t = gt.shape[:2]
    flat = lambda x: x.reshape((b * t,) + x.shape[2:])
    m = metrics_lib.depth_metrics_jnp(flat(pred), flat(gt))
    return {"depth": pred, "metrics": m}

  return eval_step
