"""Compiled memory of one train step of a config, without running it (nothing is allocated).

  python -m bench.train_memory --config configs/full.py:synthetic,batch=1 \
      --set model.remat='("mono","combiner","decoder")' --set data.frames_per_clip=2

Prints XLA's memory analysis of the training loop's jitted step (arguments = train state and
batch, temporaries, peak) and its FLOPs, for the config and `--set` overrides: what a user checks
before a long compile-and-run, e.g. which `model.remat` parts a frame count needs on a device.
The state is abstract (`jax.eval_shape`), so the full model's 4-minute initialisation is skipped;
compile time is the only cost.
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
import time
from typing import Any

import jax


def _override(config, key: str, text: str) -> None:
  """config.a.b = literal(text) (a Python literal, else the string itself)."""
  try:
    value = ast.literal_eval(text)
  except (ValueError, SyntaxError):
    value = text
  *parents, leaf = key.split(".")
  node = config
  for p in parents:
    if p not in node:
      raise KeyError(f"--set {key}: the config has no field {p!r}")
    node = node[p]
  if leaf not in node:
    raise KeyError(f"--set {key}: the config has no field {leaf!r}")
  if isinstance(value, list):
    value = tuple(value)
  node[leaf] = value


def measure(config) -> dict[str, Any]:
  """{'compile_s', 'gflop', memory...} of the train step of `config` on every visible device."""
  from bench import __main__ as bench_main  # pylint: disable=g-import-not-at-top
  from bench import common  # pylint: disable=g-import-not-at-top
  h, w = config.data.image_hw
  batch = bench_main.synthetic_batch((h, w), config.data.frames_per_clip,
                                     config.data.num_sources, batch=config.train.batch_size)
  step, state, device_batch, mesh = bench_main._train_step_parts(  # pylint: disable=protected-access
      config, batch, abstract=True)
  start = time.perf_counter()
  compiled = step.lower(state, device_batch).compile()
  return {"compile_s": time.perf_counter() - start, "mesh": dict(mesh.shape),
          "gflop": common.flops(compiled) / 1e9, **common.memory(compiled)}


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
  parser.add_argument("--config", required=True, help="config file[:args]")
  parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                      help="override a config field (Python literal), repeatable")
  parser.add_argument("--json", help="also write the row as JSON to this file ('-': stdout)")
  args = parser.parse_args(argv)
  from bench import __main__ as bench_main  # pylint: disable=g-import-not-at-top
  from bench import common  # pylint: disable=g-import-not-at-top
  gb = lambda x: "?" if x is None else f"{common.gb(x):.2f}"
  config = bench_main._load_config(args.config)  # pylint: disable=protected-access
  for item in args.set:
    key, sep, text = item.partition("=")
    if not sep:
      parser.error(f"--set {item!r}: expected KEY=VALUE")
    _override(config, key, text)
  row = {"config": args.config, "overrides": args.set,
         "frames": config.data.frames_per_clip, "batch": config.train.batch_size,
         "remat": list(config.model.get("remat", ())), **measure(config)}
  print(f"{args.config} {' '.join(args.set)}: T={row['frames']} batch {row['batch']} "
        f"remat {row['remat']}: compile {row['compile_s']:.0f} s, "
        f"{row['gflop']:.0f} GFLOP (loop bodies counted once), "
        f"state+batch {gb(row.get('argument_bytes'))} GB, temporaries "
        f"{gb(row.get('temp_bytes'))} GB, peak {gb(row.get('peak_bytes'))} GB",
        flush=True)
  if args.json == "-":
    print(json.dumps(row))
  elif args.json:
    with open(args.json, "w", encoding="utf-8") as f:
      json.dump(row, f, indent=1)
  return 0


if __name__ == "__main__":
  jax.config.parse_flags_with_absl()
  sys.exit(main())
