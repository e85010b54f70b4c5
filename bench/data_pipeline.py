"""Throughput of the training data pipeline (batches/second) at two sizes, 1 and 2 workers.

  python bench/data_pipeline.py            # tiny (64x96, T=2, N=2) and 640x480 (T=4, N=2)
  python bench/data_pipeline.py --source clip --root /path/to/clips
  python bench/data_pipeline.py --packed --sizes tiny   # + the same source packed (ArrayRecord)

Uses the default synthetic-world source unless `--source clip --root` is given. Prints a table;
timings are wall-clock after a warm-up batch (worker spawn excluded) and vary with the machine.
`--packed` first packs the source (`drivemvs_jax.data.pack`, into a temporary folder; the
packing time is printed) and adds a row reading the pack with the same config per row: the
same batches (tests/pipeline/test_packed.py), without the reader's decoding or rendering.
"""

from __future__ import annotations

import argparse
import gc
import tempfile
import time

from drivemvs_jax.data import config as config_lib
from drivemvs_jax.data import pack
from drivemvs_jax.data import pipeline

SIZES = {"tiny": ((64, 96), 2, 2), "640x480": ((480, 640), 4, 2)}


def bench_one(cfg, batches: int) -> float:
  """Batches per second of `batches` training batches after one warm-up batch."""
  it = pipeline.make_iterator(cfg, "train", seed=0)
  next(it)
  start = time.perf_counter()
  for _ in range(batches):
    next(it)
  rate = batches / (time.perf_counter() - start)
  del it
  gc.collect()
  return rate


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--source", default="synthetic", choices=("synthetic", "clip"))
  parser.add_argument("--root", default="")
  parser.add_argument("--batches", type=int, default=8)
  parser.add_argument("--batch_size", type=int, default=2)
  parser.add_argument("--sizes", default="tiny,640x480")
  parser.add_argument("--workers", default="1,2")
  parser.add_argument("--packed", action="store_true",
                      help="also read the same source from ArrayRecord shards")
  args = parser.parse_args(argv)
  print(f"{'size':10s} {'T':>2s} {'N':>2s} {'B':>2s} {'workers':>7s} {'source':>7s} "
        f"{'batches/s':>10s}")
  with tempfile.TemporaryDirectory(prefix="bench_packed_") as tmp:
    for size in args.sizes.split(","):
      hw, T, N = SIZES[size]
      cfg = config_lib.default_data_config()
      if args.source == "clip":
        cfg.sources = {"clip": config_lib.source_config("clip", root=args.root)}
      else:
        cfg.sources.synthetic.image_hw = hw
        cfg.sources.synthetic.num_frames = max(4 * T, 16)
      cfg.image_hw = hw
      cfg.frames_per_clip, cfg.num_sources = T, N
      cfg.batch_size = args.batch_size
      variants = [("raw", cfg)]
      if args.packed:
        (name, src_cfg), = cfg.sources.items()
        root = f"{tmp}/{size}"
        start = time.perf_counter()
        index = pack.pack_source(cfg, "train", root, log=lambda _: None)
        print(f"packed {index['num_records']} frames ({index['record_bytes'] / 2**20:.0f} MiB "
              f"of records) in {time.perf_counter() - start:.1f} s", flush=True)
        packed_cfg = cfg.copy_and_resolve_references()
        packed_cfg.sources = {name: pack.packed_source_config(src_cfg, root)}
        variants.append(("packed", packed_cfg))
      for workers in (int(w) for w in args.workers.split(",")):
        for label, variant in variants:
          variant.worker_count = workers
          rate = bench_one(variant, args.batches)
          print(f"{size:10s} {T:2d} {N:2d} {args.batch_size:2d} {workers:7d} {label:>7s} "
                f"{rate:10.2f}", flush=True)


if __name__ == "__main__":
  main()
