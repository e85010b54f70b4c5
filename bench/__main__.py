"""Speed, memory and scaling of DriveMVS: one command, one table (`python -m bench`).

  python -m bench --quick --json OUT.json     # ~7 minutes on a 2-core CPU: the headline rows
  python -m bench --json OUT.json             # everything below
  python -m bench --only forward,memory       # a subset

Rows (every number is measured in this run, on this machine):
  peak       jitted f32 / bf16 matmul FLOP/s: the machine's practical limit
  forward    latency of the `mvsanywhere` and `full` variants at 640x480 (median of repeats
             after warm-up; compile time separately), XLA's FLOPs, achieved FLOP/s and the
             fraction of the matmul peak, compiled peak memory; N = 2 and 7 sources, T = 1 and
             4, float32 and bfloat16
  memory     compiled peak memory of the forward as the number of source views, depth planes
             and frames grow (compile only)
  train      train-step throughput (examples/s) and compiled memory of the tiny and full
             configs, and the data pipeline's batches/s beside it
  sharded    the tiny train step on 1 vs 8 (virtual host) devices
  fsdp       on paper, at scale: per-device compiled memory of configs/full.py's train step on
             an 8-device FSDP mesh of fake host devices for global batches 8, 16, 32, and the
             accelerators whose HBM holds it (`bench.train_memory --fsdp`; compiled, not run)
  parts      only with `--only parts` (hours on a 2-core CPU): the per-part roofline of the
             forward, `python -m bench.parts` with its defaults (full and mvsanywhere at
             640x480, N = 2 and 7, T = 1 and 4)

The same script runs on a GPU host: JAX picks the accelerator, nothing else changes.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from bench import common

PAPER_A100 = {  # the paper's runtime table (A100, 640x480): ms and GB
    "DriveMVS": (65.6, 4.47), "MVSAnywhere": (38.8, 4.02), "PriorDA": (246.8, 2.45),
    "PromptDA": (300.6, 3.75)}


def synthetic_batch(image_hw, frames, sources, batch=1, seed=0) -> dict[str, np.ndarray]:
  """A valid batch (DESIGN §3) of random images and a sideways camera rig; 5% prompt pixels."""
  h, w = image_hw
  v = sources + 1
  rng = np.random.default_rng(seed)
  K = np.array([[0.58 * w, 0, w / 2], [0, 0.58 * w, h / 2], [0, 0, 1]], np.float32)
  pose = np.broadcast_to(np.eye(4, dtype=np.float32), (batch, frames, v, 4, 4)).copy()
  for j in range(1, v):
    pose[:, :, j, 0, 3] = 0.3 * ((j + 1) // 2) * (-1) ** j
  for t in range(frames):
    pose[:, t, :, 2, 3] -= 1.0 * t
  prompt = np.where(rng.uniform(size=(batch, frames, v, h, w)) < 0.05,
                    rng.uniform(3, 60, (batch, frames, v, h, w)), 0).astype(np.float32)
  return {
      "images": rng.uniform(0, 1, (batch, frames, v, h, w, 3)).astype(np.float32),
      "K": np.broadcast_to(K, (batch, frames, v, 3, 3)).copy(),
      "cam_T_world": pose,
      "view_valid": np.ones((batch, frames, v), bool),
      "prompt": prompt,
      "depth_range": np.tile(np.array([[1.0, 80.0]], np.float32), (batch, 1)),
      "depth": rng.uniform(2, 60, (batch, frames, h, w)).astype(np.float32),
      "sky": np.zeros((batch, frames, h, w), bool),
  }


def _random_like(tree, seed=0):
  """Random parameters of the right shapes (timing does not depend on the values), drawn on
  the host: drawing them with jax.random would compile one kernel per parameter shape."""
  rng = np.random.default_rng(seed)

  def draw(s):
    if jnp.issubdtype(s.dtype, jnp.floating):
      return jnp.asarray((0.02 * rng.standard_normal(s.shape)).astype(s.dtype))
    return jnp.zeros(s.shape, s.dtype)

  return jax.tree.map(draw, tree)


def _model(variant: str, dtype: str = "float32", **model_overrides):
  from drivemvs_jax.models import drivemvs, variants  # pylint: disable=g-import-not-at-top
  cfg = variants.model_config(variant)
  cfg.dtype = dtype
  for key, value in model_overrides.items():
    node = cfg
    *parents, leaf = key.split(".")
    for p in parents:
      node = node[p]
    node[leaf] = value
  return drivemvs.build_model(cfg)


def _abstract_variables(model, batch):
  from drivemvs_jax.models import drivemvs  # pylint: disable=g-import-not-at-top
  return jax.eval_shape(lambda b: drivemvs.init_variables(model, b, jax.random.key(0)), batch)


def forward_row(variant: str, image_hw, sources: int, frames: int, dtype: str,
                repeats: int, peak: float, run: bool = True, remeasure_peak: bool = True,
                **overrides) -> dict[str, Any]:
  """Compile time, XLA's FLOPs and memory, and (with `run`) the latency of one forward.

  `matmul_gflop` is the traced forward's matrix products and convolutions with loops counted
  as often as they run (`common.matmul_flops`); `gflop` is XLA's count (loop bodies once).
  With `remeasure_peak`, the f32 matmul peak is measured again after the row and the higher
  of it and `peak` is the one `fraction_of_peak` is taken against."""
  model = _model(variant, dtype, **overrides)
  batch = synthetic_batch(image_hw, frames, sources)
  abstract = _abstract_variables(model, batch)
  fwd = lambda v, b: model.apply(v, b, train=False)["depth"]
  spec = lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype)
  compiled, compile_s, matmul = common.compile_with_flops(fwd, abstract,
                                                          jax.tree.map(spec, batch))
  row = {"variant": variant, "image_hw": list(image_hw), "sources": sources, "frames": frames,
         "dtype": dtype, "compile_s": compile_s, "gflop": common.flops(compiled) / 1e9,
         "matmul_gflop": matmul / 1e9, **common.memory(compiled)}
  if run:
    variables = _random_like(abstract)
    t = common.time_compiled(compiled, variables, batch, warmup=1, repeats=repeats)
    # The peak is re-measured right after the row (on a shared machine the available compute
    # drifts); the higher of the two estimates is the limit this row is compared with.
    if remeasure_peak:
      peak = max(peak, common.matmul_peak(2048, jnp.float32, repeats=3)["flops_per_s"])
    row.update(latency_ms=1e3 * t["median_s"], latency_min_ms=1e3 * t["min_s"],
               peak_gflops=peak / 1e9)
    if row["gflop"] > 0:
      row["achieved_gflops"] = row["gflop"] / t["median_s"]
      row["fraction_of_peak"] = row["achieved_gflops"] * 1e9 / peak
  return row


def _train_step_parts(config, batch: dict[str, np.ndarray], abstract: bool = False,
                      devices=None):
  """The training loop's jitted step, sharded state and batch for `config`
  (`train.builder.build_training`, without data, checkpoints or logging):
  (step, state, device batch, mesh).

  With `abstract`, state and batch are ShapeDtypeStructs on their shardings (to lower and
  compile the step without initialising anything). `devices`: the mesh's devices (default
  all; `config.mesh` must multiply to their number)."""
  from drivemvs_jax.train import builder  # pylint: disable=g-import-not-at-top
  from drivemvs_jax.train import sharding as sharding_lib  # pylint: disable=g-import-not-at-top
  mesh = sharding_lib.make_mesh(config.mesh, devices)
  training = builder.build_training(config, batch, mesh, rng=jax.random.PRNGKey(0))
  if abstract:
    batch_sharding = sharding_lib.batch_sharding(mesh)
    device_batch = {k: jax.ShapeDtypeStruct(np.shape(v), np.asarray(v).dtype,
                                            sharding=batch_sharding)
                    for k, v in batch.items()}
    return training.train_step, training.abstract_state(), device_batch, mesh
  return (training.train_step, _host_state(training.abstract_state()),
          sharding_lib.shard_batch(batch, mesh), mesh)


def _host_state(abstract_state, seed: int = 0):
  """A train state on its shardings from host numbers: params N(0, 0.02), every other leaf
  (step, Adam moments, BatchNorm statistics, rng) zero. Timing does not depend on the values,
  and this skips compiling the initialiser (minutes for the full model on CPU)."""
  rng = np.random.default_rng(seed)

  def put(a, random: bool):
    if random and jnp.issubdtype(a.dtype, jnp.floating):
      x = (0.02 * rng.standard_normal(a.shape)).astype(a.dtype)
    else:
      x = np.zeros(a.shape, a.dtype)
    return jax.device_put(x, a.sharding)

  state = jax.tree.map(lambda a: put(a, False), abstract_state)
  return state.replace(params=jax.tree.map(lambda a: put(a, True), abstract_state.params))


def train_row(config_name: str, batch_size: int, repeats: int) -> dict[str, Any]:
  """Compiled memory and examples/s of one optimizer step of a config file (the training
  loop's step and shardings, on every visible device)."""
  config = _load_config(config_name)
  config.train.batch_size = batch_size
  return train_config_row(config, config_name, repeats)


def train_model_flops(config, batch: dict[str, np.ndarray]) -> float:
  """Model FLOPs of one train step: 3 x the matrix products and convolutions of the training
  forward and loss (`common.matmul_flops`; the backward pass costs twice the forward), without
  the recomputation that `model.remat` adds: what model-FLOP utilisation is taken against."""
  import flax.linen as nn  # pylint: disable=g-import-not-at-top
  from drivemvs_jax.models import drivemvs  # pylint: disable=g-import-not-at-top
  from drivemvs_jax.train import step as step_lib  # pylint: disable=g-import-not-at-top
  model = drivemvs.build_model(config.model)
  spec = {k: jax.ShapeDtypeStruct(np.shape(v), np.asarray(v).dtype) for k, v in batch.items()}
  variables = nn.meta.unbox(_abstract_variables(model, spec))
  loss_fn = step_lib.model_loss_fn(model, config.loss)
  params = variables["params"]
  stats = variables.get("batch_stats", {})
  jaxpr = jax.make_jaxpr(loss_fn)(params, stats, spec, jax.random.PRNGKey(0))
  return 3.0 * common.matmul_flops(jaxpr)


def train_config_row(config, label: str, repeats: int, devices=None,
                     model_flops: bool = False) -> dict[str, Any]:
  """`train_row` for a config object, on `devices` (default all; `config.mesh` must fit them).

  `executed_gflop` counts the matrix products of the traced step (forward, backward and the
  recomputation of rematerialised parts; `common.matmul_flops`); with `model_flops`, also
  `model_gflop` (`train_model_flops`) and `step_s` of the median over `repeats` steps."""
  batch_size = int(config.train.batch_size)
  h, w = config.data.image_hw
  batch = synthetic_batch((h, w), config.data.frames_per_clip, config.data.num_sources,
                          batch=batch_size)
  step, state, device_batch, mesh = _train_step_parts(config, batch, devices=devices)
  compiled, compile_s, executed = common.compile_with_flops(step, state, device_batch)
  row = {"config": label, "batch": batch_size, "compile_s": compile_s,
         "mesh": dict(mesh.shape), "gflop": common.flops(compiled) / 1e9,
         "executed_gflop": executed / 1e9, "dtype": str(config.model.get("dtype", "float32")),
         **common.memory(compiled)}
  if model_flops:
    row["model_gflop"] = train_model_flops(config, batch) / 1e9
  batch = device_batch
  state, _ = compiled(state, batch)
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    state, metrics = compiled(state, batch)
    jax.block_until_ready(metrics)
    times.append(time.perf_counter() - start)
  step_s = float(np.median(times))
  row.update(step_s=step_s, examples_per_s=batch_size / step_s)
  return row


def _load_config(name: str):
  from ml_collections import config_flags  # pylint: disable=g-import-not-at-top
  path, _, arg = name.partition(":")
  loader = config_flags.config_flags._LoadConfigModule  # pylint: disable=protected-access
  module = loader(f"bench_{os.path.basename(path)}", path)
  return module.get_config(arg or None)


def data_row(config_name: str, batches: int) -> dict[str, Any]:
  from drivemvs_jax import data  # pylint: disable=g-import-not-at-top
  config = _load_config(config_name)
  it = data.make_iterator(config.data, "train", seed=0)
  next(it)
  start = time.perf_counter()
  for _ in range(batches):
    next(it)
  dt = time.perf_counter() - start
  return {"config": config_name, "workers": config.data.worker_count,
          "batches_per_s": batches / dt, "examples_per_s": batches * config.data.batch_size / dt}


def sharded_rows(batch_size: int) -> list[dict[str, Any]]:
  """The tiny train step on 1 and on 8 host devices, each in a fresh process."""
  rows = []
  for devices in (1, 8):
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}",
               JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", ""))
    cmd = [sys.executable, "-m", "bench", "--only", "train", "--train-configs",
           "configs/tiny.py", "--train-batch", str(batch_size), "--json", "-", "--quiet"]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
      rows.append({"devices": devices, "error": out.stderr[-2000:]})
      continue
    result = json.loads(out.stdout.strip().splitlines()[-1])
    row = result["train"][0]
    row["devices"] = devices
    rows.append(row)
  return rows


def _fmt(x, nd=1):
  if x is None:
    return "-"
  if isinstance(x, float):
    return f"{x:.{nd}f}"
  return str(x)


def print_table(results: dict[str, Any]) -> None:
  print(f"\n# drivemvs_jax benchmarks on {results['machine']['device']} "
        f"({results['machine']['backend']}, {results['machine']['cpu_count']} CPUs)")
  if "peak" in results:
    p = results["peak"]
    print(f"\nmatmul peak: f32 {p['f32']['flops_per_s'] / 1e9:.0f} GFLOP/s, "
          f"bf16 {p['bf16']['flops_per_s'] / 1e9:.0f} GFLOP/s (n={p['f32']['n']})")
  if results.get("forward"):
    print("\n| variant | HxW | N | T | dtype | compile s | latency ms | GFLOP | achieved GFLOP/s "
          "| % of peak | peak mem GB |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in results["forward"]:
      print(f"| {r['variant']} | {r['image_hw'][0]}x{r['image_hw'][1]} | {r['sources']} | "
            f"{r['frames']} | {r['dtype']} | {_fmt(r['compile_s'])} | "
            f"{_fmt(r.get('latency_ms'))} | {_fmt(r['gflop'])} | "
            f"{_fmt(r.get('achieved_gflops'))} | "
            f"{_fmt(100 * r['fraction_of_peak'] if 'fraction_of_peak' in r else None)} | "
            f"{_fmt(common.gb(r.get('peak_bytes', 0)), 2)} |")
    print("\npaper (A100, 640x480): " + ", ".join(
        f"{k} {ms} ms / {gb_} GB" for k, (ms, gb_) in PAPER_A100.items()))
  if results.get("memory"):
    print("\n| variant | axis | value | peak mem GB | temp GB |")
    print("|---|---|---|---|---|")
    for r in results["memory"]:
      print(f"| {r['variant']} | {r['axis']} | {r['value']} | "
            f"{_fmt(common.gb(r.get('peak_bytes', 0)), 2)} | "
            f"{_fmt(common.gb(r.get('temp_bytes', 0)), 2)} |")
  if results.get("train"):
    print("\n| config | batch | compile s | step s | examples/s | peak mem GB |")
    print("|---|---|---|---|---|---|")
    for r in results["train"]:
      if "error" in r:
        print(f"| {r.get('config')} | - | error: {r['error'][:60]} |")
        continue
      print(f"| {r['config']} | {r['batch']} | {_fmt(r['compile_s'])} | {_fmt(r['step_s'], 2)} | "
            f"{_fmt(r['examples_per_s'], 2)} | {_fmt(common.gb(r.get('peak_bytes', 0)), 2)} |")
  if results.get("data"):
    print("\n| data config | workers | batches/s | examples/s |")
    print("|---|---|---|---|")
    for r in results["data"]:
      print(f"| {r['config']} | {r['workers']} | {_fmt(r['batches_per_s'], 2)} | "
            f"{_fmt(r['examples_per_s'], 2)} |")
  if results.get("fsdp"):
    from bench import train_memory  # pylint: disable=g-import-not-at-top
    print("\ncompile-only train step, per device (CPU backend, fake host devices):\n")
    print(train_memory.format_fsdp_table(results["fsdp"]))
  if results.get("parts"):
    from bench import parts as parts_lib  # pylint: disable=g-import-not-at-top
    print("\n" + parts_lib.format_table(results["parts"]))
  if results.get("sharded"):
    print("\n| devices | step s | examples/s |")
    print("|---|---|---|")
    for r in results["sharded"]:
      if "error" in r:
        print(f"| {r['devices']} | error | {r['error'][-80:]} |")
      else:
        print(f"| {r['devices']} | {_fmt(r['step_s'], 2)} | {_fmt(r['examples_per_s'], 2)} |")


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog="python -m bench", description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--quick", action="store_true", help="headline rows only (~7 min on 2 CPU cores)")
  parser.add_argument("--json", default="", help="write the results here ('-' = stdout)")
  parser.add_argument("--only", default="", help="comma list of: peak,forward,memory,train,"
                      "data,sharded,fsdp,parts (parts only when named)")
  parser.add_argument("--repeats", type=int, default=0)
  parser.add_argument("--train-configs", default="")
  parser.add_argument("--train-batch", type=int, default=0)
  parser.add_argument("--fsdp-config", default="configs/full.py",
                      help="fsdp rows: the config whose train step is compiled")
  parser.add_argument("--fsdp-devices", type=int, default=8, help="fsdp rows: fake devices")
  parser.add_argument("--fsdp-batches", default="",
                      help="fsdp rows: global batches (default devices x 1, 2, 4)")
  parser.add_argument("--quiet", action="store_true")
  args = parser.parse_args(argv)

  sections = set(filter(None, args.only.split(","))) or {"peak", "forward", "memory", "train",
                                                          "data", "sharded", "fsdp"}
  if args.quick and not args.only:
    sections = {"peak", "forward", "memory", "train", "data"}
  from bench import train_memory  # pylint: disable=g-import-not-at-top
  fsdp_batches = []
  if "fsdp" in sections:
    if args.fsdp_devices < 1:
      parser.error(f"--fsdp-devices {args.fsdp_devices}: expected a positive device count")
    try:
      fsdp_batches = train_memory.parse_batches(args.fsdp_batches, args.fsdp_devices)
    except ValueError as e:
      parser.error(str(e).replace("--batches", "--fsdp-batches").replace("--fsdp ",
                                                                         "--fsdp-devices "))
  repeats = args.repeats or (2 if args.quick else 5)
  dev = jax.devices()[0]
  results: dict[str, Any] = {"machine": {
      "device": getattr(dev, "device_kind", str(dev)), "backend": jax.default_backend(),
      "cpu_count": os.cpu_count(), "platform": platform.platform(),
      "jax": jax.__version__, "devices": jax.device_count()},
      "quick": args.quick}
  log = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr, flush=True))

  peak = 1.0
  if "peak" in sections or "forward" in sections:
    n = 2048 if args.quick or dev.platform == "cpu" else 8192
    f32 = common.matmul_peak(n, jnp.float32)
    bf16 = common.matmul_peak(n, jnp.bfloat16)
    results["peak"] = {"f32": f32, "bf16": bf16}
    peak = f32["flops_per_s"]
    log(f"peak f32 {f32['flops_per_s'] / 1e9:.0f} GFLOP/s")

  if "forward" in sections:
    rows = []
    if args.quick:
      grid = [("mvsanywhere", 2, 1, "float32"), ("full", 2, 1, "float32")]
    else:
      grid = [(v, n, t, d) for v in ("mvsanywhere", "full") for n in (2, 7) for t in (1, 4)
              for d in ("float32", "bfloat16") if not (v == "mvsanywhere" and t == 4)]
    for variant, n, t, dtype in grid:
      log(f"forward {variant} N={n} T={t} {dtype}")
      rows.append(forward_row(variant, (480, 640), n, t, dtype, repeats, peak))
    results["forward"] = rows

  if "memory" in sections:
    rows = []
    axes = {"sources": (2, 7)} if args.quick else {"sources": (2, 4, 7), "planes": (16, 32, 64),
                                                   "frames": (1, 2, 4)}
    for axis, values in axes.items():
      for value in values:
        kw = dict(sources=2, frames=1)
        overrides = {}
        if axis == "planes":
          overrides["num_planes"] = value
        else:
          kw[axis] = value
        log(f"memory full {axis}={value}")
        r = forward_row("full", (480, 640), kw["sources"], kw["frames"], "float32", 0, peak,
                        run=False, **overrides)
        rows.append({"variant": "full", "axis": axis, "value": value,
                     "peak_bytes": r.get("peak_bytes"), "temp_bytes": r.get("temp_bytes")})
    if not args.quick:
      # The train step of configs/full.py:synthetic (remat, scanned blocks) over T, compiled
      # only: the rows say what a device must hold before anything is run.
      from bench import train_memory  # pylint: disable=g-import-not-at-top
      for frames in (1, 2, 4):
        log(f"train memory full T={frames}")
        # N=2 keeps the rows comparable with the published ones (full.py's default is N=7).
        config = _load_config(f"configs/full.py:synthetic,batch=1,frames={frames},sources=2")
        r = train_memory.measure(config)
        rows.append({"variant": "full train step", "axis": "frames", "value": frames,
                     "peak_bytes": r.get("peak_bytes"), "temp_bytes": r.get("temp_bytes")})
    results["memory"] = rows

  if "train" in sections:
    configs = args.train_configs.split(",") if args.train_configs else (
        ["configs/tiny.py"] if args.quick else ["configs/tiny.py", "configs/full.py:synthetic"])
    rows = []
    for name in configs:
      batch = args.train_batch or (2 if "tiny" in name else 1)
      log(f"train {name} batch={batch}")
      try:
        rows.append(train_row(name, batch, repeats))
      except Exception as e:  # pylint: disable=broad-except
        rows.append({"config": name, "error": f"{type(e).__name__}: {e}"})
    results["train"] = rows

  if "data" in sections:
    rows = []
    names = ["configs/tiny.py"] if args.quick else ["configs/tiny.py", "configs/full.py:synthetic"]
    for name in names:
      log(f"data {name}")
      try:
        rows.append(data_row(name, 4 if args.quick else 10))
      except Exception as e:  # pylint: disable=broad-except
        rows.append({"config": name, "workers": "-", "batches_per_s": None,
                     "examples_per_s": None, "error": str(e)})
    results["data"] = rows

  if "sharded" in sections:
    log("sharded 1 vs 8 devices")
    results["sharded"] = sharded_rows(args.train_batch or 8)

  if "fsdp" in sections:
    results["fsdp"] = train_memory.fsdp_rows(args.fsdp_config, args.fsdp_devices,
                                             fsdp_batches, log=log)

  if "parts" in sections:
    from bench import parts as parts_lib  # pylint: disable=g-import-not-at-top
    results["parts"] = parts_lib.run_grid(parts_lib.DEFAULT_VARIANTS, (480, 640), (2, 7),
                                          (1, 4), args.repeats or 3, log=log)

  if args.json == "-":
    print(json.dumps(results, default=float))
  else:
    if not args.quiet:
      print_table(results)
    if args.json:
      with open(args.json, "w") as f:
        json.dump(results, f, indent=1, default=float)
  return 0


if __name__ == "__main__":
  sys.exit(main())
