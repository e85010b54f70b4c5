"""Compiled memory of one train step of a config, without running it (nothing is allocated).

  python -m bench.train_memory --config configs/full.py:synthetic,batch=1 \
      --set model.remat='("mono","combiner","decoder")' --set data.frames_per_clip=2

Prints XLA's memory analysis of the training loop's jitted step (arguments = train state and
batch, temporaries, peak) and its FLOPs, for the config and `--set` overrides: what a user checks
before a long compile-and-run, e.g. which `model.remat` parts a frame count needs on a device.
The state is abstract (`jax.eval_shape`), so the full model's 4-minute initialisation is skipped;
compile time is the only cost.

On paper, at scale (`--fsdp N`): the same step compiled, not run, for an N-device mesh
(`mesh.data=D`, `mesh.fsdp=N/D`, default D=1: parameters and optimiser state sharded over all
N) of N fake host devices, once per global batch (default N, 2N, 4N: 1, 2, 4 clips per device),
each in a fresh process (`XLA_FLAGS=--xla_force_host_platform_device_count=N`,
`JAX_PLATFORMS=cpu`):

  python -m bench.train_memory --config configs/full.py --fsdp 8 [--batches 8,16,32] \
      [--mesh-data 2] [--json OUT.json]

prints per-device compiled memory (state + batch shard, temporaries, peak) and the
accelerators whose HBM holds the peak with 10% to spare (`common.ACCELERATOR_MEMORY`). This is
the CPU backend's buffer assignment of the same SPMD-partitioned program: it approximates what
a GPU or TPU compiler assigns (other fusion, scheduling, collective and convolution buffers)
but is not it; no accelerator has been measured against it here.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import re
import subprocess
import sys
import time
from typing import Any, Sequence

import jax

from bench import common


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
  h, w = config.data.image_hw
  batch = bench_main.synthetic_batch((h, w), config.data.frames_per_clip,
                                     config.data.num_sources, batch=config.train.batch_size)
  step, state, device_batch, mesh = bench_main._train_step_parts(  # pylint: disable=protected-access
      config, batch, abstract=True)
  from drivemvs_jax.models import vit  # pylint: disable=g-import-not-at-top
  start = time.perf_counter()
  with vit.cpu_query_blocks(False):  # the program an accelerator runs (one attention call)
    compiled = step.lower(state, device_batch).compile()
  return {"compile_s": time.perf_counter() - start, "mesh": dict(mesh.shape),
          "gflop": common.flops(compiled) / 1e9, **common.memory(compiled)}


def _fake_device_env(devices: int) -> dict[str, str]:
  """This process's environment with `devices` fake CPU devices (other XLA flags kept)."""
  flags = re.sub(r"--xla_force_host_platform_device_count=\S+", "",
                 os.environ.get("XLA_FLAGS", "")).strip()
  return dict(os.environ, JAX_PLATFORMS="cpu",
              XLA_FLAGS=f"{flags} --xla_force_host_platform_device_count={devices}".strip())


def fsdp_rows(config_name: str, devices: int, batches: Sequence[int], *, mesh_data: int = 1,
              sets: Sequence[str] = (), timeout_s: float | None = None,
              log=None) -> list[dict[str, Any]]:
  """Per-device compiled memory of `config_name`'s train step on a `devices`-device mesh
  (data = `mesh_data`, fsdp = devices / mesh_data) for each global batch, compiled only, each
  in a fresh process with `devices` fake host devices. A batch whose process fails gives a row
  with 'error' (the last line it wrote to stderr); past `timeout_s` one with 'error' too."""
  if devices % mesh_data:
    raise ValueError(f"--mesh-data {mesh_data} does not divide --fsdp {devices}")
  rows = []
  for batch in batches:
    cmd = [sys.executable, "-m", "bench.train_memory", "--config", config_name,
           "--set", f"mesh.data={mesh_data}", "--set", f"mesh.fsdp={devices // mesh_data}",
           "--set", "mesh.tensor=1", "--set", f"train.batch_size={batch}", "--json", "-"]
    for item in sets:
      cmd += ["--set", item]
    if log:
      log(f"compile-only {config_name} on {devices} fake devices, global batch {batch}")
    base = {"config": config_name, "devices": devices, "batch": batch,
            "per_device_batch": batch / devices, "overrides": list(sets),
            "mesh": {"data": mesh_data, "fsdp": devices // mesh_data, "tensor": 1}}
    try:
      out = subprocess.run(cmd, env=_fake_device_env(devices), capture_output=True, text=True,
                           timeout=timeout_s, check=False)
    except subprocess.TimeoutExpired:
      rows.append({**base, "error": f"compile did not finish within {timeout_s:.0f} s"})
      continue
    if out.returncode != 0:
      lines = out.stderr.strip().splitlines() or ["(no output)"]
      rows.append({**base, "error": lines[-1][:300]})
      continue
    row = json.loads(out.stdout.strip().splitlines()[-1])
    row.update({k: v for k, v in base.items() if k not in ("mesh", "overrides")})
    row["fits"] = common.fits(row.get("peak_bytes"))
    rows.append(row)
  return rows


def format_fsdp_table(rows: Sequence[dict[str, Any]]) -> str:
  """Markdown table of `fsdp_rows` (GB = 1e9 bytes, per device)."""
  gb = lambda x: "-" if x is None else f"{common.gb(x):.2f}"
  lines = ["| config | devices | mesh | global batch | per device | compile s | state+batch GB "
           "| temp GB | peak GB | fits (peak <= 90% HBM) |",
           "|---|---|---|---|---|---|---|---|---|---|"]
  for r in rows:
    mesh = "x".join(f"{k}={v}" for k, v in r.get("mesh", {}).items() if v != 1) or "1"
    head = (f"| {r['config']} | {r['devices']} | {mesh} | {r['batch']} | "
            f"{r['per_device_batch']:g} |")
    if "error" in r:
      lines.append(f"{head} - | - | - | - | error: {r['error'][:80]} |")
      continue
    lines.append(f"{head} {r['compile_s']:.0f} | {gb(r.get('argument_bytes'))} | "
                 f"{gb(r.get('temp_bytes'))} | {gb(r.get('peak_bytes'))} | "
                 f"{', '.join(r['fits']) or 'none'} |")
  return "\n".join(lines)


def parse_batches(text: str, devices: int) -> list[int]:
  """'8,16,32' -> [8, 16, 32]; empty: devices x (1, 2, 4)."""
  if not text:
    return [devices, 2 * devices, 4 * devices]
  try:
    values = [int(x) for x in text.split(",") if x.strip()]
  except ValueError:
    values = []
  if not values or any(v <= 0 or v % devices for v in values):
    raise ValueError(f"--batches {text!r}: expected global batches (positive multiples of "
                     f"--fsdp {devices}) separated by commas")
  return values


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
  parser.add_argument("--config", required=True, help="config file[:args]")
  parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                      help="override a config field (Python literal), repeatable")
  parser.add_argument("--json", help="also write the row as JSON to this file ('-': stdout)")
  parser.add_argument("--fsdp", type=int, default=0, metavar="N",
                      help="compile for an N-device mesh of fake host devices instead (one "
                           "process per --batches entry) and print per-device memory")
  parser.add_argument("--batches", default="", help="with --fsdp: global batches, e.g. "
                      "8,16,32 (default N, 2N, 4N)")
  parser.add_argument("--mesh-data", type=int, default=1, metavar="D",
                      help="with --fsdp: mesh.data (fsdp = N / D)")
  args = parser.parse_args(argv)
  from bench import __main__ as bench_main  # pylint: disable=g-import-not-at-top
  gb = lambda x: "?" if x is None else f"{common.gb(x):.2f}"
  for item in args.set:
    if "=" not in item:
      parser.error(f"--set {item!r}: expected KEY=VALUE")
  if args.fsdp:
    if args.fsdp < 1 or args.mesh_data < 1 or args.fsdp % args.mesh_data:
      parser.error(f"--fsdp {args.fsdp} --mesh-data {args.mesh_data}: expected positive "
                   "device counts with --mesh-data dividing --fsdp")
    try:
      batches = parse_batches(args.batches, args.fsdp)
    except ValueError as e:
      parser.error(str(e))
    rows = fsdp_rows(args.config, args.fsdp, batches, mesh_data=args.mesh_data, sets=args.set,
                     log=lambda m: print(m, file=sys.stderr, flush=True))
    print(format_fsdp_table(rows))
    print("Per device, compiled (not run) on the CPU backend with fake host devices: an "
          "approximation of an accelerator's buffer assignment, not a measurement of one.")
    if args.json == "-":
      print(json.dumps(rows))
    elif args.json:
      with open(args.json, "w", encoding="utf-8") as f:
        json.dump(rows, f, indent=1)
    return 0
  config = bench_main._load_config(args.config)  # pylint: disable=protected-access
  for item in args.set:
    key, _, text = item.partition("=")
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
