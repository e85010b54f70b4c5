"""build_training: the one construction of the train step that the loop and bench share."""

import jax
import numpy as np
import pytest
from jax.sharding import PartitionSpec as P

import loop_test_config
from drivemvs_jax import batch as batch_lib
from drivemvs_jax.train import builder, sharding


def _shapes(config):
  """One global batch of the config, as ShapeDtypeStructs (the contract's axes and dtypes)."""
  h, w = config.data.image_hw
  sizes = {"B": int(config.train.batch_size), "T": config.data.frames_per_clip,
           "V": config.data.num_sources + 1, "H": h, "W": w}
  return {key: jax.ShapeDtypeStruct(tuple(sizes.get(a) or int(a) for a in batch_lib.AXES[key]),
                                    batch_lib.DTYPES[key])
          for key in batch_lib.REQUIRED_KEYS + (batch_lib.DEPTH,)}


@pytest.mark.heavy
def test_abstract_state_is_the_initialised_state_and_the_step_lowers_on_it():
  """On data=4 x fsdp=2 (8 devices, batch 8): the initialised state is the abstract state,
  leaf by leaf (shape, dtype, sharding); FSDP splits the parameters and Adam's moments as
  the loop trains them; the jitted step lowers on the abstract state."""
  config = loop_test_config.get_config({"train.batch_size": 8})
  mesh = sharding.make_mesh({"data": 4, "fsdp": 2, "tensor": 1})
  shapes = _shapes(config)
  training = builder.build_training(config, shapes, mesh)
  state = training.init_state()
  abstract = training.abstract_state()
  got = jax.tree_util.tree_flatten_with_path(state)[0]
  want = jax.tree_util.tree_flatten_with_path(abstract)[0]
  assert [p for p, _ in got] == [p for p, _ in want]
  for (path, x), (_, a) in zip(got, want):
    assert (x.shape, x.dtype) == (a.shape, a.dtype), jax.tree_util.keystr(path)
    assert x.sharding.is_equivalent_to(a.sharding, x.ndim), jax.tree_util.keystr(path)
  # The FSDP layout of the live state: a third or more of the parameters split, the
  # combiner's qkv kernels on their embed axis, mu and nu of (nearly) every split parameter
  # split as well, each device holding half of a split array.
  specs = {jax.tree_util.keystr(p): x.sharding.spec
           for p, x in jax.tree_util.tree_flatten_with_path(state.params)[0]}
  fsdp = [p for p, s in specs.items() if "fsdp" in str(s)]
  assert len(fsdp) > len(specs) // 3, (len(fsdp), len(specs))
  qkv = [p for p in specs if "combiner" in p and "qkv" in p and "kernel" in p][0]
  assert specs[qkv] == P("fsdp", None), specs[qkv]
  opt_sharded = [x for x in jax.tree.leaves(state.opt_state)
                 if hasattr(x, "sharding") and "fsdp" in str(x.sharding.spec)]
  assert len(opt_sharded) >= 2 * len(fsdp) - 4
  x = opt_sharded[0]
  assert x.addressable_shards[0].data.size * 2 == x.size
  # train.fsdp_min_size reaches the shape-based fallback: with the default (1024) more
  # unannotated leaves are split than with 8192, and exactly those of 1024..8191 values.
  coarse = builder.build_training(
      loop_test_config.get_config({"train.batch_size": 8, "train.fsdp_min_size": 8192}),
      shapes, mesh)
  changed = [(x.size, a.spec, b.spec) for x, a, b in zip(
      jax.tree.leaves(state.params), jax.tree.leaves(coarse.shardings.params),
      jax.tree.leaves(training.shardings.params)) if a.spec != b.spec]
  assert changed
  assert all(1024 <= size < 8192 and set(a) <= {None} and "fsdp" in tuple(b)
             for size, a, b in changed), changed
  assert set(training.variable_shardings()) == {"params", "batch_stats"}
  np.testing.assert_array_equal(jax.device_get(state.rng), jax.random.PRNGKey(0))
  # The jitted step accepts the abstract state and a batch on the data axes (no compile).
  batch = {k: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sharding.batch_sharding(mesh))
           for k, s in shapes.items()}
  out_state, _ = training.train_step.lower(abstract, batch).out_info
  assert jax.tree.map(lambda a: (a.shape, a.dtype), out_state) == jax.tree.map(
      lambda a: (a.shape, a.dtype), abstract)
