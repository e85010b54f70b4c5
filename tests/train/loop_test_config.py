"""The loop tests' config: the `test` model variant at 64x96, T=2, N=2, batch 4 (test helper).

`get_config(overrides)` takes a dict of dotted keys ('train.num_steps': 6, ...). The schedule
lengths are fixed (not derived from num_steps) so that runs of different lengths compile the
same train step (and share the persistent compilation cache).
"""

from drivemvs_jax.config_lib import base_config


def get_config(overrides=None):
  c = base_config(variant="test", image_hw=(64, 96), frames=2, sources=2, batch_size=4,
                  num_steps=6)
  c.optim.schedules.matching.boundaries = (3,)
  c.optim.schedules.tcc.num_steps = 100
  c.optim.schedules.mono.num_steps = 100
  # Reduction-order noise between 1 and several devices grows through the optimiser: with the
  # paper's rates the losses of 1 and 8 devices (batch 8) differed by 2.5e-6 (relative) at
  # step 3 and 1.06e-4 at step 9 (Adam eps 1e-6 instead of 1e-8 did not change that). A
  # fifth of the rates slows the growth (tests/train/test_loop.py::_compare has the measured
  # differences).
  for group in ("matching", "tcc", "mono"):
    c.optim.schedules[group].base_lr *= 0.2
  # Modality dropout draws per batch position; the pipeline's record sharding orders a global
  # batch differently for 1 and 2 processes, so the comparisons run without it.
  c.model.modality_dropout.metric = 0.0
  c.model.modality_dropout.mono = 0.0
  c.data.sources.synthetic.image_hw = (64, 96)
  c.data.sources.synthetic.num_sequences = 2
  c.data.sources.synthetic.num_frames = 8
  c.mesh.data = 1
  c.train.log_every = 1
  c.train.checkpoint_every = 2
  c.train.keep_checkpoints = 5
  c.train.eval_every = 6
  c.train.eval_batches = 1
  c.train.num_pictures = 1
  c.train.compilation_cache_dir = ""
  for key, value in (overrides or {}).items():
    node = c
    *parents, leaf = key.split(".")
    for p in parents:
      node = node[p]
    node[leaf] = tuple(value) if isinstance(value, list) else value
  return c
