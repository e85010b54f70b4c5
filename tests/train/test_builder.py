"""build_training: the one construction of the train step that the loop and bench share."""

import jax
import numpy as np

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


def test_abstract_state_is_the_initialised_state_and_the_step_lowers_on_it():
  config = loop_test_config.get_config({"train.fsdp_min_size": 8192})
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
  # train.fsdp_min_size reaches the shape-based fallback: with the default (1024) more
  # unannotated leaves are split, and exactly those of 1024..8191 values.
  default = builder.build_training(loop_test_config.get_config(), shapes, mesh)
  changed = [(x.size, a.spec, b.spec) for x, a, b in zip(
      jax.tree.leaves(state.params), jax.tree.leaves(training.shardings.params),
      jax.tree.leaves(default.shardings.params)) if a.spec != b.spec]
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
