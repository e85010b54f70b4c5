"""The pure train step on the stand-in: metrics, learning rates, NaN guard (train/step.py)."""

import functools

import jax
import numpy as np
import pytest

import train_standin as standin
from drivemvs_jax.train import sharding, step as step_lib


@pytest.fixture(scope="module")
def setup():
  mesh = sharding.make_mesh({"data": 1, "fsdp": 1, "tensor": 1}, devices=jax.devices()[:1])
  st, shs, step = standin.setup(mesh)
  return mesh, st, step


def test_metrics_and_nan_guard(setup):
  mesh, st, step = setup
  batch = standin.device_batch(next(standin.make_iterator(8)))
  st1, m = step(jax.tree.map(lambda x: x.copy(), st), sharding.shard_batch(batch, mesh))
  m = jax.device_get(m)
  for key in ("loss", "mse", "mean_pred", "l2_grads", "l2_params", "l2_updates",
              "lr/matching", "lr/tcc", "lr/mono", "finite"):
    assert key in m, key
  assert m["finite"] == 1.0 and int(st1.step) == 1
  np.testing.assert_allclose(m["lr/matching"], 1e-4, rtol=1e-6)
  assert step_lib.nonfinite_terms(m) == []
  bad = dict(batch, y=np.where(np.arange(8)[:, None, None] == 3, np.nan, batch["y"]))
  _, m = step(st1, sharding.shard_batch(bad, mesh))
  m = jax.device_get(m)
  assert m["finite"] == 0.0
  names = step_lib.nonfinite_terms({k: v for k, v in m.items() if k != "finite"})
  assert "loss" in names and "mse" in names and "lr/tcc" not in names


def _regression_loss(params, batch_stats, batch, rng):
  """A per-example mean loss (no BatchNorm, no dropout): the gradient of a batch is the mean
  of its examples' gradients, so accumulation must reproduce it exactly."""
  del rng
  hidden = jax.numpy.tanh(batch["x"] @ params["w1"] + params["b1"])
  pred = hidden @ params["w2"]
  per_example = ((pred[..., 0] - batch["y"]) ** 2).mean(-1)
  loss = per_example.mean()
  return loss, ({"mse": loss, "mean_pred": pred.mean()}, batch_stats)


@pytest.mark.parametrize("micro_batches", [2, 4])
def test_accumulated_micro_batches_equal_one_batch(micro_batches):
  import optax  # pylint: disable=g-import-not-at-top
  from drivemvs_jax.train.state import TrainState  # pylint: disable=g-import-not-at-top
  seed = 31 + micro_batches
  rng = np.random.default_rng(seed)
  params = {"w1": rng.normal(size=(5, 16)).astype(np.float32) * 0.5,
            "b1": np.zeros(16, np.float32), "w2": rng.normal(size=(16, 1)).astype(np.float32)}
  batch = {"x": rng.normal(size=(16, 7, 5)).astype(np.float32),
           "y": rng.normal(size=(16, 7)).astype(np.float32)}
  tx = optax.adam(1e-2)
  state = TrainState(step=np.int32(0), params=params, batch_stats={},
                     opt_state=tx.init(params), rng=jax.random.key(0))
  mesh = sharding.make_mesh({"data": 8, "fsdp": 1, "tensor": 1}, devices=jax.devices()[:8])
  sharded = sharding.shard_batch(batch, mesh)   # contiguous blocks of 2 examples per device
  lr_fns = {"all": lambda step: 1e-2}
  outs = {}
  for k in (1, micro_batches):
    step = jax.jit(functools.partial(step_lib.train_step, loss_fn=_regression_loss, tx=tx,
                                     lr_fns=lr_fns, micro_batches=k))
    outs[k] = jax.device_get(step(state, sharded, jax.random.key(1)))
  (one, m_one), (acc, m_acc) = outs[1], outs[micro_batches]
  for key in ("loss", "mse", "l2_grads", "l2_updates"):
    np.testing.assert_allclose(m_acc[key], m_one[key], rtol=1e-5, err_msg=f"{key} seed {seed}")
  for name in params:
    np.testing.assert_allclose(acc.params[name], one.params[name], rtol=1e-5, atol=1e-7,
                               err_msg=f"{name} seed {seed}")
  assert int(acc.step) == int(one.step) == 1
  # Not the mean of the first micro-batch alone: the accumulation uses every example.
  first = {k: v[::micro_batches] for k, v in batch.items()}
  assert abs(float(_regression_loss(params, {}, first, None)[0]) - float(m_one["loss"])) > 1e-4


def test_micro_batches_must_divide_the_batch():
  with pytest.raises(sharding.LayoutError, match=r"grad_accum_steps=3 micro-batches"):
    sharding.check_layout({"data": 2, "fsdp": 1, "tensor": 1}, 8, num_devices=2,
                          process_count=1, grad_accum_steps=3)
  with pytest.raises(sharding.LayoutError, match=r"grad_accum_steps=0"):
    sharding.check_layout({"data": 2, "fsdp": 1, "tensor": 1}, 8, num_devices=2,
                          process_count=1, grad_accum_steps=0)
  assert sharding.check_layout({"data": 2, "fsdp": 1, "tensor": 1}, 8, num_devices=2,
                               process_count=1, grad_accum_steps=4) == (2, 1, 1)


def _matmul_lines(lowered_text: str) -> list[str]:
  return [line for line in lowered_text.splitlines()
          if "stablehlo.dot_general" in line or "stablehlo.convolution" in line]


def test_bfloat16_compute_keeps_float32_state_and_float32_loss(setup):
  """The bf16 policy (`config.model.dtype='bfloat16'`, here the stand-in's `dtype`): every
  matmul and convolution of the step runs in bfloat16, parameters, optimiser state, BatchNorm
  statistics, gradients and the loss stay float32, and 3 steps track float32 compute.

  Measured (this CPU, 5 steps of these batches): the bf16 losses differ from the float32 ones
  by 1.1e-4 .. 1.4e-3 relative (8.8e-4 at most over the first 3); bfloat16 keeps 8 bits of
  mantissa (2^-8 = 3.9e-3). Tolerance: 5e-3 relative."""
  mesh, st32, step32 = setup
  st16, _, step16 = standin.setup(mesh, dtype=jax.numpy.bfloat16)
  batches = [sharding.shard_batch(standin.device_batch(b), mesh)
             for b, _ in zip(standin.make_iterator(8), range(3))]
  lines32 = _matmul_lines(step32.lower(st32, batches[0]).as_text())
  lines16 = _matmul_lines(step16.lower(st16, batches[0]).as_text())
  assert lines32 and not any("bf16" in line for line in lines32)
  assert len(lines16) == len(lines32) and all("bf16" in line for line in lines16)

  # Gradients of the float32 parameters are float32 (the loss upcasts the bf16 prediction).
  model = standin.StandIn(dtype=jax.numpy.bfloat16)
  grad_fn = jax.value_and_grad(standin.loss_fn_for(model), has_aux=True)
  (loss, _), grads = jax.eval_shape(grad_fn, st16.params, st16.batch_stats,
                                    standin.device_batch(next(standin.make_iterator(8))), None)
  assert loss.dtype == np.float32
  assert {x.dtype for x in jax.tree.leaves(grads)} == {np.dtype(np.float32)}

  losses = {}
  for name, st, step in (("f32", jax.tree.map(lambda x: x.copy(), st32), step32),
                         ("bf16", st16, step16)):
    losses[name] = []
    for batch in batches:
      st, m = step(st, batch)
      losses[name].append(float(m["loss"]))
    floats = [x for x in jax.tree.leaves((st.params, st.opt_state, st.batch_stats))
              if np.issubdtype(x.dtype, np.floating)]
    assert floats and {x.dtype for x in floats} == {np.dtype(np.float32)}, name
  f32, bf16 = np.array(losses["f32"]), np.array(losses["bf16"])
  np.testing.assert_allclose(bf16, f32, rtol=5e-3)
  assert np.max(np.abs(bf16 - f32) / f32) > 1e-6   # and bf16 really computed something else
