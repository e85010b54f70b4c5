"""Data: dataset readers, tuple selection, host-side transforms and the Grain pipeline.

  make_iterator(data_config, split, *, seed, process_index=0, process_count=1)
      a Grain iterator of numpy batches (DESIGN §3) with get_state()/set_state()
  make_dataset(...)       the same as a random-access MapDataset of this process's batches
  split_batch(batch)      (device arrays, host-side metadata)
  default_data_config()   the config schema (ml_collections)
"""

from drivemvs_jax.data.config import default_data_config, source_config
from drivemvs_jax.data.pipeline import META_KEY, make_dataset, make_iterator, split_batch

__all__ = ["META_KEY", "default_data_config", "make_dataset", "make_iterator",
           "source_config", "split_batch"]
