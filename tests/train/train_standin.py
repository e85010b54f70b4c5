"""A small stand-in model and Grain pipeline with DriveMVS's parameter layout (test helper).

Top-level modules `matching_encoder` (Conv + BatchNorm), `cost_volume` (Dense, unannotated),
`mono_encoder` (pos_embed, cls_token, Dense, LayerNorm), `combiner` (Denses with logical names
embed/mlp), `prompt_encoder` (Conv + GroupNorm) and `decoder` (Dense to 1 channel), so the
optimiser groups, decay masks, logical and shape-based shardings and BatchNorm statistics are
all exercised by a model that compiles in about a second.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import grain
import jax
import jax.numpy as jnp
import numpy as np

H = W = 8
EMBED = 32


def _kinit(names):
  return nn.with_logical_partitioning(nn.initializers.lecun_normal(), names)


class _Matching(nn.Module):
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x, train):
    h = nn.Conv(16, (3, 3), kernel_init=_kinit((None, None, "conv_in", "conv_out")),
                dtype=self.dtype, name="conv")(x)
    return nn.relu(nn.BatchNorm(use_running_average=not train, momentum=0.9, dtype=self.dtype,
                                name="bn")(h))


class _Mono(nn.Module):
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, h):
    b = h.shape[0]
    tokens = h.reshape(b, H * W, -1)
    pos = self.param("pos_embed", nn.initializers.normal(0.02), (1, H * W, EMBED))
    cls = self.param("cls_token", nn.initializers.normal(0.02), (1, 1, EMBED))
    tokens = nn.Dense(EMBED, kernel_init=_kinit(("conv_in", "embed")), dtype=self.dtype,
                      name="proj")(tokens)
    tokens = tokens + pos.astype(self.dtype) + cls.astype(self.dtype)
    return nn.LayerNorm(dtype=self.dtype, name="norm")(tokens)


class _Combiner(nn.Module):
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, t):
    h = nn.gelu(nn.Dense(2 * EMBED, kernel_init=_kinit(("embed", "mlp")), dtype=self.dtype,
                         name="fc1")(t))
    return t + nn.Dense(EMBED, kernel_init=_kinit(("mlp", "embed")), dtype=self.dtype,
                        name="fc2")(h)


class _Prompt(nn.Module):
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    p = nn.Conv(8, (3, 3), dtype=self.dtype, name="conv")(x)
    return nn.GroupNorm(num_groups=2, dtype=self.dtype, name="gn")(p)


class StandIn(nn.Module):
  """batch {'x': [B,H,W,3]} -> prediction [B,H,W] (in `dtype`, the compute dtype; parameters
  are float32 whatever it is, as DriveMVS's `config.model.dtype`)."""
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, batch, *, train: bool = False):
    x = batch["x"].astype(self.dtype)
    b = x.shape[0]
    h = _Matching(self.dtype, name="matching_encoder")(x, train)
    h = nn.relu(nn.Dense(EMBED, dtype=self.dtype, name="cost_volume")(h))  # unannotated
    tokens = _Mono(self.dtype, name="mono_encoder")(h)
    tokens = _Combiner(self.dtype, name="combiner")(tokens)
    p = _Prompt(self.dtype, name="prompt_encoder")(x).reshape(b, H * W, -1)
    out = nn.Dense(1, dtype=self.dtype, name="decoder")(jnp.concatenate([tokens, p], -1))
    return out.reshape(b, H, W)


def init_fn(model: StandIn, batch_size: int = 2):
  """`rng -> variables` (boxed params, batch_stats)."""
  x = jnp.zeros((batch_size, H, W, 3), jnp.float32)
  return lambda rng: model.init(jax.random.PRNGKey(0) if rng is None else rng, {"x": x})


def loss_fn_for(model: StandIn):
  """The step's loss_fn: MSE to the target with BatchNorm stats updated, dropout-free; on the
  prediction upcast to float32, as `step.model_loss_fn`."""
  from drivemvs_jax.train import step as step_lib  # pylint: disable=g-import-not-at-top

  def loss_fn(params, batch_stats, batch, rng):
    del rng
    pred, upd = model.apply({"params": params, "batch_stats": batch_stats}, batch, train=True,
                            mutable=["batch_stats"])
    pred = step_lib.float32_outputs(pred)
    err = jnp.mean((pred - batch["y"]) ** 2)
    terms = {"mse": err, "mean_pred": jnp.mean(pred)}
    return err, (terms, upd["batch_stats"])

  return loss_fn


def _record(i):
  rng = np.random.default_rng(int(i))
  x = rng.uniform(0, 1, (H, W, 3)).astype(np.float32)
  y = (x.sum(-1) - 1.5 + 0.1 * rng.normal(size=(H, W))).astype(np.float32)
  return {"x": x, "y": y, "index": np.int32(i)}


def make_iterator(global_batch: int = 8, *, process_index: int = 0, process_count: int = 1,
                  num_records: int = 4096):
  """MapDataset.range -> map -> shard -> batch -> to_iter_dataset (get_state/set_state)."""
  ds = grain.MapDataset.range(num_records).map(_record)
  if process_count > 1:
    # Contiguous blocks of each global batch, so the global batch is the same records in the
    # same order for any process_count.
    local = global_batch // process_count
    n_batches = num_records // global_batch
    idx = [bi * global_batch + process_index * local + k
           for bi in range(n_batches) for k in range(local)]
    ds = grain.MapDataset.range(len(idx)).map(lambda j, idx=idx: _record(idx[j]))
  return iter(ds.batch(global_batch // process_count, drop_remainder=True).to_iter_dataset())


def tree_to_numpy(tree: Any):
  return jax.tree.map(np.asarray, tree)


def setup(mesh, *, fsdp_min_size: int = 64, optim_cfg=None, total_steps: int = 100,
          dtype: Any = jnp.float32):
  """(state, shardings, jitted step) for the stand-in on `mesh`, computing in `dtype`."""
  from drivemvs_jax.train import optim, sharding, state as state_lib, step as step_lib
  model = StandIn(dtype=dtype)
  init = init_fn(model)
  optim_cfg = optim.default_optim_config() if optim_cfg is None else optim_cfg
  abstract = jax.eval_shape(init, jax.random.PRNGKey(0))
  tx, lr_fns = optim.build_optimizer(optim_cfg, nn.meta.unbox(abstract["params"]),
                                     total_steps=total_steps)
  st, shardings = state_lib.create_train_state(init, tx, jax.random.PRNGKey(0), mesh,
                                               sharding.DEFAULT_RULES,
                                               fsdp_min_size=fsdp_min_size)
  step = sharding.jit_train_step(step_lib.make_train_step(loss_fn_for(model), tx, lr_fns),
                                 shardings, mesh)
  return st, shardings, step


def device_batch(batch):
  return {k: v for k, v in batch.items() if k != "index"}


def run(mesh, num_steps: int, *, it=None, st=None, shardings=None, step=None, process_index=0,
        process_count=1):
  """Trains `num_steps` on `mesh`; returns (state, shardings, step fn, iterator, metrics)."""
  from drivemvs_jax.train import sharding
  if st is None:
    st, shardings, step = setup(mesh)
  if it is None:
    it = make_iterator(8, process_index=process_index, process_count=process_count)
  history = []
  for _ in range(num_steps):
    batch = next(it)
    st, m = step(st, sharding.shard_batch(device_batch(batch), mesh))
    history.append({k: float(v) for k, v in m.items()})
    history[-1]["indices"] = [int(i) for i in batch["index"]]   # the records this process read
  return st, shardings, step, it, history
