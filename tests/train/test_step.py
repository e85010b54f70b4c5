"""The pure train step on the stand-in: metrics, learning rates, NaN guard (train/step.py)."""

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
