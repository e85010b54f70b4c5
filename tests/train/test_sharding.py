"""Mesh, sharding rules, global batches and sharded == unsharded (train/sharding.py)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import PartitionSpec as P

import train_standin as standin
from drivemvs_jax.train import sharding

NUM_STEPS = 6


def test_mesh_shape_fill_and_errors():
  assert sharding.mesh_shape({"data": -1, "fsdp": 2, "tensor": 1}, 8) == (4, 2, 1)
  assert sharding.mesh_shape({"data": 1, "fsdp": -1}, 8) == (1, 8, 1)
  with pytest.raises(ValueError, match="product 6 != 8 devices"):
    sharding.mesh_shape({"data": 3, "fsdp": 2, "tensor": 1}, 8)
  with pytest.raises(ValueError, match="at most one axis may be -1"):
    sharding.mesh_shape({"data": -1, "fsdp": -1, "tensor": 1}, 8)
  with pytest.raises(ValueError, match="not divisible"):
    sharding.mesh_shape({"data": -1, "fsdp": 3, "tensor": 1}, 8)
  mesh = sharding.make_mesh({"data": 2, "fsdp": 2, "tensor": 2})
  assert mesh.axis_names == ("data", "fsdp", "tensor")
  assert all(t == jax.sharding.AxisType.Auto for t in mesh.axis_types)


def test_specs_rules_divisibility_and_fallback():
  mesh = sharding.make_mesh({"data": 2, "fsdp": 2, "tensor": 2})
  tree = {"params": {
      "tf": jax.ShapeDtypeStruct((32, 64), jnp.float32),       # (embed, mlp)
      "head": jax.ShapeDtypeStruct((3, 3, 16, 1), jnp.float32),  # conv_out = 1: not divisible
      "plain": jax.ShapeDtypeStruct((6, 40, 8), jnp.float32),    # unannotated
      "tiny": jax.ShapeDtypeStruct((8,), jnp.float32),
  }}
  names = {"params/tf": ("embed", "mlp"), "params/head": (None, None, "conv_in", "conv_out")}
  specs = sharding.tree_specs(tree, mesh, None, names_by_path=names, fsdp_min_size=64)
  assert specs["params"]["tf"] == P("fsdp", "tensor")
  # conv_out does not divide 1; the fallback puts fsdp on the largest divisible free dim.
  assert specs["params"]["head"] == P(None, None, "fsdp", None)
  assert specs["params"]["plain"] == P(None, "fsdp", None)
  assert all(d is None for d in specs["params"]["tiny"])   # below fsdp_min_size: replicated
  # Pure data parallel: nothing sharded.
  dp = sharding.make_mesh({"data": -1, "fsdp": 1, "tensor": 1})
  specs = sharding.tree_specs(tree, dp, None, names_by_path=names, fsdp_min_size=64)
  assert all(s == P(*([None] * len(s))) for s in jax.tree.leaves(
      specs, is_leaf=lambda x: isinstance(x, P)))
  with pytest.raises(ValueError, match="unknown mesh axis 'model'"):
    sharding.normalize_rules([("embed", "model")])


def test_shard_batch_global_arrays():
  mesh = sharding.make_mesh({"data": 4, "fsdp": 2, "tensor": 1})
  x = np.arange(8 * 3, dtype=np.float32).reshape(8, 3)
  out = sharding.shard_batch({"x": x}, mesh)
  assert out["x"].shape == (8, 3)
  assert out["x"].sharding.spec == P(("data", "fsdp"))
  assert len(out["x"].addressable_shards) == 8
  np.testing.assert_array_equal(np.asarray(out["x"]), x)
  with pytest.raises(ValueError, match="not divisible by data\\*fsdp = 8"):
    sharding.shard_batch({"x": x[:6]}, mesh)


def test_initialize_distributed_env(monkeypatch):
  for k in ("JAX_NUM_PROCESSES", "JAX_COORDINATOR_ADDRESS", "JAX_PROCESS_ID", "SLURM_NTASKS",
            "OMPI_COMM_WORLD_SIZE", "TPU_WORKER_HOSTNAMES"):
    monkeypatch.delenv(k, raising=False)
  assert sharding.initialize_distributed() == (0, 1)
  monkeypatch.setenv("JAX_NUM_PROCESSES", "2")
  with pytest.raises(ValueError, match="JAX_COORDINATOR_ADDRESS"):
    sharding.initialize_distributed()


@pytest.fixture(scope="module")
def runs():
  single = sharding.make_mesh({"data": 1, "fsdp": 1, "tensor": 1}, devices=jax.devices()[:1])
  multi = sharding.make_mesh({"data": 4, "fsdp": 2, "tensor": 1})
  return standin.run(single, NUM_STEPS), standin.run(multi, NUM_STEPS)


def test_sharded_equals_unsharded(runs):
  (st1, _, _, _, h1), (st8, sh8, _, _, h8) = runs
  for key in ("loss", "l2_grads", "mean_pred"):
    np.testing.assert_allclose([m[key] for m in h8], [m[key] for m in h1], rtol=1e-4,
                               err_msg=key)
  assert h1[-1]["loss"] != h1[0]["loss"]           # it trained
  # BatchNorm statistics are global batch statistics in both (after Adam steps, so params and
  # hence statistics agree to float noise amplified by Adam, not bitwise).
  np.testing.assert_allclose(st8.batch_stats["matching_encoder"]["bn"]["mean"],
                             st1.batch_stats["matching_encoder"]["bn"]["mean"], atol=2e-4)


def test_params_and_opt_state_are_sharded(runs):
  _, (st8, sh8, _, _, _) = runs
  kernel = st8.params["combiner"]["fc1"]["kernel"]           # logical (embed, mlp)
  assert kernel.sharding.spec == P("fsdp", None)
  assert kernel.addressable_shards[0].data.shape == (16, 64)
  assert st8.params["cost_volume"]["kernel"].sharding.spec == P(None, "fsdp")   # fallback
  mu = [x for p, x in jax.tree_util.tree_flatten_with_path(st8.opt_state)[0]
        if "mu" in jax.tree_util.keystr(p) and x.shape == kernel.shape]
  assert mu and all(x.sharding.spec == P("fsdp", None) for x in mu)
  assert st8.step.sharding.spec == P()


@pytest.mark.slow
def test_two_processes_match_one_process(tmp_path):
  """2 processes x 4 CPU devices (jax.distributed on localhost), each reading only its own
  data shard, give the losses of one 8-device process."""
  import multihost
  steps = 4
  multihost.launch(["standin", str(tmp_path / "two.json"), str(steps)], num_processes=2,
                   devices_per_process=4)
  multihost.launch(["standin", str(tmp_path / "one.json"), str(steps)], num_processes=1,
                   devices_per_process=8)
  two = json.loads((tmp_path / "two.json").read_text())
  one = json.loads((tmp_path / "one.json").read_text())
  assert (two["process_count"], two["devices"], two["local_devices"]) == (2, 8, 4)
  assert (one["process_count"], one["devices"]) == (1, 8)
  np.testing.assert_allclose(two["losses"], one["losses"], rtol=1e-4)
  np.testing.assert_allclose(two["l2_grads"], one["l2_grads"], rtol=1e-4)
  assert two["kernel_spec"] == one["kernel_spec"] == "P('fsdp', None)"
  # Each process read only its own records: disjoint halves of every global batch.
  p0 = json.loads((tmp_path / "two.json.p0").read_text())
  p1 = json.loads((tmp_path / "two.json.p1").read_text())
  ref = json.loads((tmp_path / "one.json.p0").read_text())
  for a, b, r in zip(p0, p1, ref):
    assert len(a) == len(b) == 4 and not set(a) & set(b)
    assert a + b == r
