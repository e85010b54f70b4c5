"""Pack one configured data source into ArrayRecord shards (read back by the `packed` reader).

  python -m drivemvs_jax.data.pack --config configs/full.py --split train --source vkitti2 \
      --out /data/packed/vkitti2/train [--records_per_shard 256] [--config.data_root=/data]

Writes every frame the source's reader yields for the split, as the reader returns it (decoded
uint8 images, depth, sky, poses, intrinsics, LiDAR or prompt arrays, ids and tags; nothing
augmented), one record per frame, sequence after sequence, into
`OUT/frames-SSSSS-of-NNNNN.array_record`, plus `OUT/sequences.npz` (scene ids, beams, poses,
frame names) and `OUT/index.json`, written last (format: drivemvs_jax/data/sources/packed.py).
Train on it with `--config.data.sources.NAME.reader=packed --config.data.sources.NAME.root=OUT`
(or a source `source_config("packed", root=OUT)`); the transforms, tuples, mixture, process
sharding and resume are the original source's, batch for batch.

`--config` is a config file (`FILE.py[:arg]`, a full config or a data config) or `default`;
`--config.data.a.b=v` overrides a field. `--source` names the source (required when the split
has several). OUT may be a local folder or any etils.epath path (gs://...): shards are then
written to a local temporary file and copied. OUT must be empty or not exist. A frame the
reader cannot load (a corrupt file) is stored as an error record that raises the same error
when loaded (so `data.on_bad_data` still applies) and counted in the summary line.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import tempfile
import time
from typing import Any, Sequence

from array_record.python import array_record_module
from etils import epath
import grain
import numpy as np

from drivemvs_jax import cli
from drivemvs_jax.data import inspect as inspect_lib
from drivemvs_jax.data import pipeline
from drivemvs_jax.data import sources as sources_lib
from drivemvs_jax.data.sources import base
from drivemvs_jax.data.sources import packed

PROG = "python -m drivemvs_jax.data.pack"
DEFAULT_RECORDS_PER_SHARD = 256
# Not array_record's default zstd:3: decoded frames (float LiDAR and depth, textures) shrink by
# ~8% under zstd while reading a record costs 4x (docs/DECISIONS.md).
DEFAULT_COMPRESSION = "uncompressed"


class PackError(ValueError):
  """A packing request that cannot be carried out (reported as one line, exit status 2)."""


class FrameEncoder:
  """`(sequence, frame) -> record bytes` for Grain's map (picklable for worker processes)."""

  def __init__(self, sequences: Sequence[base.FrameSequence]):
    self.sequences = list(sequences)

  def __call__(self, item) -> tuple[bool, bytes]:
    """(whether the frame loaded, its record)."""
    q, i = int(item[0]), int(item[1])
    seq = self.sequences[q]
    try:
      frame = seq.frame(i)
    except sources_lib.BAD_DATA_ERRORS as e:
      return False, packed.encode_error(str(e), seq.scene_id, i)
    return True, packed.encode_frame(frame, seq.scene_id, i)


def _is_local(path: epath.Path) -> bool:
  return "://" not in os.fspath(path)


def check_output(out: str) -> epath.Path:
  """OUT as an epath.Path; PackError unless it is an empty folder or does not exist."""
  path = epath.Path(out)
  if path.exists():
    if not path.is_dir():
      raise PackError(f"--out {out}: exists and is not a folder")
    if any(True for _ in path.iterdir()):
      raise PackError(f"--out {out}: folder is not empty (packs are written into an empty or "
                      "new folder)")
  return path


def check_writer_options(writer_options: str) -> None:
  """PackError unless array_record accepts `writer_options` (checked before any frame is
  read, on a probe file)."""
  with tempfile.TemporaryDirectory(prefix="drivemvs_pack_") as tmp:
    try:
      writer = array_record_module.ArrayRecordWriter(os.path.join(tmp, "probe"), writer_options)
    except (ValueError, RuntimeError) as e:
      raise PackError(f"--compression: array_record refuses {writer_options!r} ({e})") from e
    writer.close()


def select_source(data_cfg, split: str, name: str | None) -> tuple[str, Any]:
  """(name, source config) of the source to pack; PackError for an unknown or missing name."""
  try:
    configs = dict(pipeline._source_configs(data_cfg, split))  # pylint: disable=protected-access
  except ValueError as e:
    raise PackError(str(e)) from e
  group = "eval_sources" if split == "eval" and len(data_cfg.eval_sources) else "sources"
  if name is None:
    if len(configs) > 1:
      raise PackError(f"the config's data.{group} for split {split!r} are "
                      f"{', '.join(sorted(configs))}: pick one with --source")
    name = next(iter(configs))
  if name not in configs:
    raise PackError(f"--source {name!r}: not a source of the config's data.{group} for split "
                    f"{split!r} (it has {', '.join(sorted(configs))})")
  return name, configs[name]


def packed_source_config(source_cfg, root: str):
  """`source_cfg` reading its pack at `root` instead: the same weight and transform settings
  (prompt, beams, source_beams, gt), reader 'packed'; `scenes` is cleared (the selection was
  applied when packing)."""
  cfg = copy.deepcopy(source_cfg)
  cfg.reader = "packed"
  cfg.root = str(root)
  cfg.scenes = ()
  return cfg


def _json_value(node: Any) -> Any:
  """A config value as JSON (ConfigDicts and tuples included; anything else by repr)."""
  if hasattr(node, "items"):
    return {str(k): _json_value(v) for k, v in node.items()}
  if isinstance(node, (list, tuple)):
    return [_json_value(v) for v in node]
  if node is None or isinstance(node, (bool, int, float, str)):
    return node
  return repr(node)


def _versions() -> dict[str, str]:
  from importlib import metadata  # pylint: disable=g-import-not-at-top
  out = {}
  for dist in ("drivemvs_jax", "numpy", "grain", "array_record"):
    try:
      out[dist] = metadata.version(dist)
    except metadata.PackageNotFoundError:
      pass
  return out


def write_pack(sequences: Sequence[base.FrameSequence], out: epath.Path, *, source: str,
               reader: str, split: str, records_per_shard: int = DEFAULT_RECORDS_PER_SHARD,
               compression: str = DEFAULT_COMPRESSION, workers: int = 0, threads: int = 2,
               packing: dict[str, Any] | None = None, log=print) -> dict[str, Any]:
  """Packs every frame of `sequences` into `out` (a new or empty folder); returns the index.

  Frames are read through a Grain MapDataset over (sequence, frame) in order, `threads`
  reader threads and `workers` processes (0: this process), and written `records_per_shard`
  per ArrayRecord shard with `group_size:1` (random access, what Grain needs) and
  `compression` (an array_record option: 'zstd:N', 'snappy', 'brotli:N', 'uncompressed').
  """
  if records_per_shard < 1:
    raise PackError(f"--records_per_shard {records_per_shard}: expected >= 1")
  items = [(q, i) for q, seq in enumerate(sequences) for i in range(len(seq))]
  if not items:
    raise PackError(f"source {source!r} ({split}) yields no frames")
  num_shards = -(-len(items) // records_per_shard)
  writer_options = f"group_size:1,{compression}"
  check_writer_options(writer_options)
  poses = [np.asarray(seq.poses(), np.float64).reshape(len(seq), 4, 4) for seq in sequences]
  names = [seq.frame_name(i) for seq in sequences for i in range(len(seq))]
  out.mkdir(parents=True, exist_ok=True)

  ds = grain.MapDataset.source(items).map(FrameEncoder(sequences))
  it_ds = ds.to_iter_dataset(grain.ReadOptions(num_threads=max(int(threads), 1),
                                               prefetch_buffer_size=max(2 * int(threads), 2)))
  if workers > 0:
    it_ds = it_ds.mp_prefetch(grain.MultiprocessingOptions(num_workers=int(workers)))
  records = iter(it_ds)

  shards, bad_frames, total_bytes = [], 0, 0
  start = time.perf_counter()
  with tempfile.TemporaryDirectory(prefix="drivemvs_pack_") as tmp:
    for k in range(num_shards):
      name = packed.shard_name(k, num_shards)
      # The OSS array_record writer opens local paths only: another filesystem gets a local
      # file that epath then copies.
      local = os.fspath(out / name) if _is_local(out) else os.path.join(tmp, name)
      writer = array_record_module.ArrayRecordWriter(local, writer_options)
      if not writer.ok():
        raise PackError(f"cannot write {local}")
      count = min(records_per_shard, len(items) - k * records_per_shard)
      try:
        for _ in range(count):
          loaded, record = next(records)
          bad_frames += not loaded
          total_bytes += len(record)
          writer.write(record)
      finally:
        writer.close()
      if not _is_local(out):
        epath.Path(local).copy(out / name)
        os.remove(local)
      shards.append({"path": name, "records": count})
      log(f"  {name}: {count} records ({time.perf_counter() - start:.1f} s)")
  del records

  lengths = np.array([len(seq) for seq in sequences], np.int64)
  table = {
      "scene_id": np.array([seq.scene_id for seq in sequences], np.str_),
      # -1: the sequence has no LiDAR (lidar_beams None).
      "lidar_beams": np.array([-1 if seq.lidar_beams is None else int(seq.lidar_beams)
                               for seq in sequences], np.int64),
      "num_frames": lengths,
      "first_record": np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64),
      "poses": np.concatenate(poses, 0),
      "frame_names": np.array(names, np.str_),
  }
  with (out / packed.SEQUENCES_FILE).open("wb") as f:
    np.savez(f, allow_pickle=False, **table)
  index = {
      "format": packed.PACKED_FORMAT,
      "source": source,
      "reader": reader,
      "split": split,
      "num_records": len(items),
      "num_sequences": len(sequences),
      "bad_frames": bad_frames,
      "record_format": packed.RECORD_FORMAT,
      "record_bytes": total_bytes,
      "sequences": packed.SEQUENCES_FILE,
      "shards": shards,
      "packing": {**(packing or {}), "records_per_shard": int(records_per_shard),
                  "writer_options": writer_options, "versions": _versions()},
  }
  # Last: a folder without index.json is an unfinished pack, and the reader says so.
  (out / packed.INDEX_FILE).write_text(json.dumps(index, indent=1) + "\n")
  return index


def pack_source(data_cfg, split: str, out: str, *, source: str | None = None,
                records_per_shard: int = DEFAULT_RECORDS_PER_SHARD,
                compression: str = DEFAULT_COMPRESSION, workers: int = 0, threads: int = 2,
                packing: dict[str, Any] | None = None, log=print) -> dict[str, Any]:
  """Packs source `source` of `data_cfg` for `split` into `out`; returns the index.

  Raises PackError (usage), DataError (a root or dataset that cannot be opened).
  """
  if split not in pipeline.SPLITS:
    raise PackError(f"--split {split!r}: expected one of {pipeline.SPLITS}")
  if records_per_shard < 1:
    raise PackError(f"--records_per_shard {records_per_shard}: expected >= 1")
  check_writer_options(f"group_size:1,{compression}")
  name, src_cfg = select_source(data_cfg, split, source)
  out_path = check_output(out)
  try:
    # The pipeline's opener: a missing root is reported with the flag that sets it.
    open_source = pipeline._open_source  # pylint: disable=protected-access
    sequences = open_source(data_cfg, name, src_cfg, split)
  except ValueError as e:  # DataError (a missing root, a bad file) or an unknown reader
    raise PackError(str(e)) from e
  packing = {**(packing or {}), "source_config": _json_value(src_cfg)}
  return write_pack(sequences, out_path, source=name, reader=str(src_cfg.reader), split=split,
                    records_per_shard=records_per_shard, compression=compression,
                    workers=workers, threads=threads, packing=packing, log=log)


def main(argv: list[str] | None = None) -> int:
  prog = cli.prog_name(PROG)
  overrides, argv = cli.split_overrides(sys.argv[1:] if argv is None else list(argv))
  parser = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0],
                                   epilog="--config.data.a.b=v overrides a field of the "
                                          "data config")
  parser.add_argument("--config", required=True,
                      help="FILE.py[:arg] (a full or a data config) or 'default'")
  parser.add_argument("--split", default="train", choices=pipeline.SPLITS)
  parser.add_argument("--out", required=True, help="new or empty folder (etils.epath path)")
  parser.add_argument("--source", default=None,
                      help="the data source to pack (a key of data.sources / eval_sources)")
  parser.add_argument("--records_per_shard", type=int, default=DEFAULT_RECORDS_PER_SHARD)
  parser.add_argument("--compression", default=DEFAULT_COMPRESSION,
                      help="array_record compression: zstd:N, snappy, brotli:N, uncompressed")
  parser.add_argument("--workers", type=int, default=0,
                      help="Grain worker processes reading frames (0: this process)")
  parser.add_argument("--threads", type=int, default=2, help="reader threads per process")
  args = parser.parse_args(argv)
  try:
    cfg = inspect_lib.load_data_config(args.config, overrides, (), prog)
  except (FileNotFoundError, cli.ConfigFileError) as e:
    cli.usage_error(prog, e)
  packing = {"config": args.config, "overrides": list(overrides)}
  try:
    index = pack_source(cfg, args.split, args.out, source=args.source,
                        records_per_shard=args.records_per_shard, compression=args.compression,
                        workers=args.workers, threads=args.threads, packing=packing)
  except PackError as e:
    cli.usage_error(prog, e)
  bad = f", {index['bad_frames']} unreadable (stored as error records)" if index[
      "bad_frames"] else ""
  print(f"packed {index['num_records']} frames of {index['num_sequences']} sequences of source "
        f"{index['source']!r} ({index['split']}) into {len(index['shards'])} shards in "
        f"{args.out} ({index['record_bytes'] / 2**20:.1f} MiB of records before compression"
        f"{bad})")
  return 0


def run() -> None:
  """`python -m drivemvs_jax.data.pack`."""
  sys.exit(main())


if __name__ == "__main__":
  run()
