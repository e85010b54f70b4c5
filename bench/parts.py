"""A per-part roofline of the DriveMVS forward (`python -m bench.parts`, issue #22).

  python -m bench.parts                                  # full and mvsanywhere, 480x640,
                                                         # N = 2, 7; T = 1, 4; float32
  python -m bench.parts --variant full --sources 2 --frames 1 --json OUT.json
  python -m bench.parts --variant test --hw 64x96 --profile /tmp/trace

How the parts are found: the real model's forward is traced once under
`flax.linen.intercept_methods`, and every call of a chosen submodule (PARTS below, found by
its module path) is recorded: the module, its variables' path and its arguments. The traced
forward returns those arguments as extra outputs, so one run of it gives each part its
concrete inputs. Each part is then jitted alone (`module.apply(variables, *args)` on the
recorded arguments) and measured like the whole forward: the median wall time over repeats
after warm-up, and XLA's `cost_analysis()` FLOPs and bytes accessed of the compiled program.
Depth decoding (`depth_bins.logits_to_log_depth`, a plain function) is recorded through a
shim installed only while the forward is traced.

Per part, against the matmul peak (f32 n x n matmul) and the memory bandwidth (a streaming
`x * a + b`) measured in the same run: achieved FLOP/s and bytes/s, their fractions of the
peaks, the arithmetic intensity FLOPs / byte, and `bound`: compute when the intensity is
above the ridge point (peak FLOP/s / peak bytes/s), else memory. A part called several times
in one forward (per block, per scale) reports its calls, the mean time per call and their sum;
calls with the same module settings and input shapes are compiled and timed once.
`unattributed` is the whole forward minus the parts: the glue between them (geometry, masks,
positional embeddings, reshapes) and what fusing across part boundaries saves (it can be
negative).

Caveats: XLA counts a while loop's body once (`lax.map` over the cost volume's plane chunks,
over query chunks of the full model's cross-attention), so the FLOPs and bytes of such parts
are lower bounds: their rows carry `loop`, and the JSON's `matmul_flops` counts their matrix
products through the loops (`common.matmul_flops`). Configs with scanned or rematerialised blocks
(`scan_blocks`, `remat`) are not supported: their parts run inside lifted transforms.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import platform
import re
import sys
import time
from typing import Any, Callable, Optional, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from bench import common

# The parts of the forward, in forward order, and the module paths (under DriveMVS) that
# make them up; `depth_decoding` is the function shim.
PARTS = ("matching_encoder", "mono_encoder", "prompt_encoder", "cost_volume", "patchifier",
         "combiner.merges", "combiner.blocks", "decoder.reassemble", "decoder.temporal",
         "decoder.fusion", "decoder.heads", "prompt_refiner", "depth_decoding")
_PATTERNS = (
    ("matching_encoder", r"matching_encoder"),
    ("mono_encoder", r"mono_encoder"),
    ("prompt_encoder", r"prompt_encoder"),
    ("cost_volume", r"cost_volume"),
    ("patchifier", r"patch_embed"),
    # The merge before each fuse block: SA_m, MaskSA_m, the mono fuser, CA_m, prompt fusers.
    ("combiner.merges", r"combiner/(mono_sa|metric_sa|metric_ca|fusers|prompt_fusers)_\d+"),
    ("combiner.blocks", r"combiner/blocks_\d+"),
    ("decoder.reassemble", r"decoder/(projects_\d|resize_layers_\d|layer\d_rn)"),
    ("decoder.temporal", r"decoder/temporal_\d"),
    ("decoder.fusion", r"decoder/refinenet\d"),
    ("decoder.heads", r"decoder/(output_convs|sky_convs)_\d"),
    ("prompt_refiner", r"prompt_refiner"),
)
VARIANTS = ("full", "mvsanywhere", "release", "tiny", "test", "release_tiny")
DEFAULT_VARIANTS = ("full", "mvsanywhere")
DEPTH_DECODING = "depth_decoding"


def part_of(path: Sequence[str]) -> Optional[str]:
  """The part a module path (names under DriveMVS) belongs to, or None."""
  joined = "/".join(path)
  for part, pattern in _PATTERNS:
    if re.fullmatch(pattern, joined):
      return part
  return None


# ------------------------------------------------------------------------------------------
# Recording the parts' calls.
# ------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Call:
  """One recorded call of a part.

  `module` is an unbound copy of the called module (None for depth decoding), `var_path` its
  variables' path under the model's collections, `treedef` / `is_array` / `statics` rebuild
  (args, kwargs) from the concrete array leaves `arrays`; `output` is the call's result."""
  part: str
  name: str
  module: Optional[nn.Module]
  fn: Optional[Callable]
  var_path: tuple[str, ...]
  treedef: Any
  is_array: tuple[bool, ...]
  statics: tuple[Any, ...]
  arrays: Any = None
  output: Any = None

  def variables(self, model_variables) -> dict[str, Any]:
    """This call's variables: each collection of the model's, at `var_path`."""
    out = {}
    for collection, tree in model_variables.items():
      node = tree
      for key in self.var_path:
        if key not in node:
          node = None
          break
        node = node[key]
      if node is not None:
        out[collection] = node
    return out

  def rebuild(self, arrays) -> tuple[tuple, dict]:
    it_a, it_s = iter(arrays), iter(self.statics)
    leaves = [next(it_a) if a else next(it_s) for a in self.is_array]
    return self.treedef.unflatten(leaves)

  def standalone(self) -> Callable:
    """fn(variables, arrays) -> the part's output, for `jax.jit`."""
    if self.module is None:
      def fn(variables, arrays):
        del variables
        args, kwargs = self.rebuild(arrays)
        return self.fn(*args, **kwargs)
    else:
      def fn(variables, arrays):
        args, kwargs = self.rebuild(arrays)
        return self.module.apply(variables, *args, **kwargs)
    return fn

  def key(self) -> str:
    """Calls with the same key are the same computation on other parameter values."""
    shapes = [(tuple(a.shape), str(a.dtype)) for a in self.arrays]
    return f"{self.part}|{self.module!r}|{self.fn}|{self.treedef}|{self.statics}|{shapes}"


def _is_array(x) -> bool:
  return isinstance(x, (jax.Array, np.ndarray))


@contextlib.contextmanager
def _depth_decoding_shim(on_call: Callable):
  """Routes `depth_bins.logits_to_log_depth` through `on_call(orig, args, kwargs)` meanwhile."""
  from drivemvs_jax.geometry import depth_bins  # pylint: disable=g-import-not-at-top
  orig = depth_bins.logits_to_log_depth

  def shim(*args, **kwargs):
    return on_call(orig, args, kwargs)

  depth_bins.logits_to_log_depth = shim
  try:
    yield
  finally:
    depth_bins.logits_to_log_depth = orig


def record_forward(model, variables, batch, keep_outputs: bool = False,
                   abstract: bool = False):
  """Runs the forward once and records every part's calls with their concrete inputs.

  Returns (calls in forward order, the forward's depth [B,T,H,W]). With `keep_outputs` each
  call's output is kept too. The outputs are computed either way (and else dropped at once:
  a transient ~2 GB at 480x640, T=4), so that the program is the same and a persistent
  compilation cache serves both. With `abstract` the forward is only traced
  (`jax.eval_shape`): the calls' arrays are shapes, nothing is compiled."""
  cfg = model.config
  if cfg.get("scan_blocks", False) or tuple(cfg.get("remat", ())):
    raise ValueError("bench.parts: configs with scan_blocks or remat are not supported (their "
                     "parts run inside lifted transforms)")
  calls: list[Call] = []
  traced_args: list[Any] = []
  traced_outs: list[Any] = []
  depth = [0]  # > 0 inside a recorded call: its own submodules are not parts

  def record(part, name, module, fn, var_path, args, kwargs, run):
    leaves, treedef = jax.tree.flatten((args, kwargs))
    is_array = tuple(isinstance(x, jax.core.Tracer) or _is_array(x) for x in leaves)
    depth[0] += 1
    try:
      out = run()
    finally:
      depth[0] -= 1
    calls.append(Call(part, name, module, fn, var_path, treedef, is_array,
                      tuple(x for x, a in zip(leaves, is_array) if not a)))
    traced_args.append([x for x, a in zip(leaves, is_array) if a])
    traced_outs.append(out)
    return out

  def interceptor(next_fun, args, kwargs, context):
    module = context.module
    if depth[0] or context.method_name not in ("__call__", "encode") or module.scope is None:
      return next_fun(*args, **kwargs)
    path = tuple(module.scope.path)
    part = part_of(path)
    if part is None:
      return next_fun(*args, **kwargs)
    name = "/".join(path) + ("" if context.method_name == "__call__"
                             else f".{context.method_name}")
    # The standalone module runs the same method.
    method = context.method_name
    unbound = module.clone(parent=None)  # same attributes, applied to given variables
    mod = unbound if method == "__call__" else _MethodModule(unbound, method)
    return record(part, name, mod, None, path, args, kwargs, lambda: next_fun(*args, **kwargs))

  def on_decode(orig, args, kwargs):
    if depth[0]:
      return orig(*args, **kwargs)
    return record(DEPTH_DECODING, DEPTH_DECODING, None, orig, (), args, kwargs,
                  lambda: orig(*args, **kwargs))

  def forward(v, b):
    del calls[:], traced_args[:], traced_outs[:]
    with nn.intercept_methods(interceptor), _depth_decoding_shim(on_decode):
      out = model.apply(v, b, train=False)
    return out["depth"], list(traced_args), list(traced_outs)

  if abstract:
    depth_out, arrays, outs = jax.eval_shape(forward, variables, batch)
  else:
    depth_out, arrays, outs = jax.jit(forward)(variables, batch)
  for call, a, o in zip(calls, arrays, outs):
    call.arrays, call.output = a, (o if keep_outputs else None)
  del outs
  return calls, depth_out


@dataclasses.dataclass(frozen=True)
class _MethodModule:
  """`apply` of a module's other method (the release prompt encoder's `encode`)."""
  module: nn.Module
  method: str

  def apply(self, variables, *args, **kwargs):
    return self.module.apply(variables, *args, method=self.method, **kwargs)

  def __repr__(self):
    return f"{self.module!r}.{self.method}"


# ------------------------------------------------------------------------------------------
# Measuring.
# ------------------------------------------------------------------------------------------


def has_loop(compiled) -> bool:
  """Whether the compiled program has a while loop (XLA then counts its body once)."""
  return bool(re.search(r"\bwhile\(", compiled.as_text() or ""))


def roofline(flops: float, nbytes: float, seconds: float, peak_flops: float,
             peak_bw: float) -> dict[str, Any]:
  """Achieved rates, fractions of the peaks, intensity and the ridge-rule bound.

  bound = "compute" when flops / bytes > peak_flops / peak_bw (the ridge point), else
  "memory"; "-" without bytes."""
  row: dict[str, Any] = {
      "gflops_per_s": flops / seconds / 1e9 if seconds > 0 else None,
      "gbytes_per_s": nbytes / seconds / 1e9 if seconds > 0 else None,
      "intensity": flops / nbytes if nbytes > 0 else None,
      "ridge": peak_flops / peak_bw,
  }
  row["fraction_of_peak_flops"] = (flops / seconds / peak_flops) if seconds > 0 else None
  row["fraction_of_peak_bw"] = (nbytes / seconds / peak_bw) if seconds > 0 else None
  if row["intensity"] is None:
    row["bound"] = "-"
  else:
    row["bound"] = "compute" if row["intensity"] > row["ridge"] else "memory"
  return row


def measure_computation(fn: Callable, args: Sequence[Any], repeats: int,
                        profile_dir: str = "") -> dict[str, Any]:
  """Compile time, XLA FLOPs and bytes, matmul FLOPs, loops and median time of jit(fn)(*args);
  with `profile_dir`, one more call under `jax.profiler.trace(profile_dir)`."""
  compiled, compile_s, matmul = common.compile_with_flops(fn, *args)
  t = common.time_compiled(compiled, *args, warmup=1, repeats=repeats)
  if profile_dir:
    os.makedirs(profile_dir, exist_ok=True)
    with jax.profiler.trace(profile_dir):
      jax.block_until_ready(compiled(*args))
  return {"compile_s": compile_s, "flops": common.flops(compiled),
          "bytes": common.bytes_accessed(compiled), "matmul_flops": matmul,
          "loop": has_loop(compiled),
          "seconds": t["median_s"], "min_seconds": t["min_s"]}


def measure_parts(calls: Sequence[Call], model_variables, repeats: int,
                  parts: Sequence[str] = PARTS, log=lambda *a: None) -> list[dict[str, Any]]:
  """One row per part (forward order) over its calls; identical computations measured once."""
  cache: dict[str, dict[str, Any]] = {}
  rows = []
  for part in parts:
    mine = [c for c in calls if c.part == part]
    if not mine:
      continue
    per_call = []
    for c in mine:
      key = c.key()
      if key not in cache:
        log(f"  {part}: {c.name}")
        cache[key] = measure_computation(c.standalone(), (c.variables(model_variables),
                                                          c.arrays), repeats)
      per_call.append(dict(cache[key], name=c.name))
    total = {k: sum(p[k] for p in per_call) for k in ("flops", "bytes", "matmul_flops",
                                                      "seconds")}
    keys = {c.key() for c in mine}
    total["compile_s"] = sum(cache[k]["compile_s"] for k in keys)  # each compiled once
    rows.append({"part": part, "calls": len(mine), "distinct": len(keys),
                 "loop": any(p["loop"] for p in per_call), **total,
                 "seconds_per_call": total["seconds"] / len(mine), "per_call": per_call})
  return rows


# ------------------------------------------------------------------------------------------
# One configuration.
# ------------------------------------------------------------------------------------------


def model_variables(model, batch, seed: int = 0):
  """Random parameters N(0, 0.02) (timing does not depend on them; every zero-initialised
  branch is then active) and BatchNorm statistics mean 0 / variance 1 (a random variance
  would be negative: NaN)."""
  # pylint: disable-next=g-import-not-at-top
  from bench.__main__ import _abstract_variables, _random_like
  abstract = nn.meta.unbox(_abstract_variables(model, batch))
  out = dict(abstract)
  out["params"] = _random_like(abstract["params"], seed)
  if "batch_stats" in abstract:
    out["batch_stats"] = jax.tree_util.tree_map_with_path(
        lambda p, s: jnp.full(s.shape, 1.0 if p[-1].key == "var" else 0.0, s.dtype),
        abstract["batch_stats"])
  return out


def whole_forward(model, variables, batch, repeats: int, profile_dir: str = ""
                  ) -> dict[str, Any]:
  """The jitted forward (depth only), measured as a part (and profiled into `profile_dir`)."""
  fwd = lambda v, b: model.apply(v, b, train=False)["depth"]
  return measure_computation(fwd, (variables, batch), repeats, profile_dir)


def run_config(variant: str, image_hw, sources: int, frames: int, repeats: int,
               peak_flops: float, peak_bw: float, parts: Sequence[str] = PARTS,
               log=lambda *a: None, profile_dir: str = "") -> dict[str, Any]:
  """The per-part table of one variant / size / N / T (float32); with `profile_dir`, a
  profiler trace of one whole forward written there."""
  from bench.__main__ import _model, synthetic_batch  # pylint: disable=g-import-not-at-top
  model = _model(variant, "float32")
  batch = synthetic_batch(image_hw, frames, sources)
  variables = model_variables(model, batch)
  start = time.perf_counter()
  calls, _ = record_forward(model, variables, batch)
  record_s = time.perf_counter() - start
  log(f"{variant} {image_hw[0]}x{image_hw[1]} N={sources} T={frames}: recorded {len(calls)} "
      f"calls in {record_s:.1f} s; whole forward")
  fwd = whole_forward(model, variables, batch, repeats, profile_dir)
  rows = measure_parts(calls, variables, repeats, parts, log)
  for r in rows:
    r["fraction_of_forward"] = r["seconds"] / fwd["seconds"]
  parts_s = sum(r["seconds"] for r in rows)
  out = {"variant": variant, "image_hw": list(image_hw), "sources": sources, "frames": frames,
         "dtype": "float32", "record_s": record_s, "forward": fwd, "parts": rows,
         "parts_seconds": parts_s, "unattributed_seconds": fwd["seconds"] - parts_s,
         "parts_flops": sum(r["flops"] for r in rows),
         "all_parts": tuple(parts) == PARTS,
         "missing_parts": [p for p in parts if p not in {r["part"] for r in rows}],
         # Every part the forward called, chosen or not.
         "recorded_calls": {p: sum(c.part == p for c in calls) for p in PARTS}}
  rescore(out, peak_flops, peak_bw)
  if profile_dir:
    out["profile_dir"] = os.path.abspath(profile_dir)
  return out


# ------------------------------------------------------------------------------------------
# Output.
# ------------------------------------------------------------------------------------------


def machine_info() -> dict[str, Any]:
  dev = jax.devices()[0]
  return {"device": getattr(dev, "device_kind", str(dev)), "backend": jax.default_backend(),
          "processor": platform.processor() or platform.machine(),
          "cpu_count": os.cpu_count(), "platform": platform.platform(), "jax": jax.__version__}


def _f(x, nd=1) -> str:
  if x is None:
    return "-"
  if isinstance(x, float):
    return f"{x:.{nd}f}"
  return str(x)


def _pct(x) -> str:
  return "-" if x is None else f"{100 * x:.1f}"


TABLE_HEADER = ("| part | calls | ms / call | ms | % of fwd | GFLOP | GB | GFLOP/s | GB/s "
                "| % peak FLOP/s | % peak BW | FLOP/B | bound |")


def format_table(result: dict[str, Any]) -> str:
  """Markdown: one table per config, whole forward and unattributed last."""
  m, pk = result["machine"], result["peaks"]
  lines = [f"# per-part roofline on {m['device']} ({m['backend']}, {m['processor']}, "
           f"{m['cpu_count']} CPUs, jax {m['jax']})", "",
           f"peaks: f32 matmul {pk['flops_per_s'] / 1e9:.1f} GFLOP/s (n={pk['matmul_n']}), "
           f"memory {pk['bytes_per_s'] / 1e9:.1f} GB/s (x*a+b on "
           f"{pk['stream_bytes'] / 2**20:.0f} MiB); ridge "
           f"{pk['flops_per_s'] / pk['bytes_per_s']:.1f} FLOP/B. `loop`: XLA counted a loop "
           "body once (FLOPs and bytes are lower bounds).",
           ""]
  for c in result["configs"]:
    fwd = c["forward"]
    lines += [f"## {c['variant']} {c['image_hw'][0]}x{c['image_hw'][1]} N={c['sources']} "
              f"T={c['frames']} float32: forward {1e3 * fwd['seconds']:.1f} ms", "",
              TABLE_HEADER, "|" + "---|" * 13]

    def row(name, calls, per_call, r, frac):
      flops_loop = "" if not r.get("loop") else " loop"
      return (f"| {name}{flops_loop} | {calls} | {per_call} | {_f(1e3 * r['seconds'])} | "
              f"{frac} | {_f(r['flops'] / 1e9, 2)} | {_f(r['bytes'] / 1e9, 3)} | "
              f"{_f(r['gflops_per_s'])} | {_f(r['gbytes_per_s'], 2)} | "
              f"{_pct(r['fraction_of_peak_flops'])} | {_pct(r['fraction_of_peak_bw'])} | "
              f"{_f(r['intensity'])} | {r['bound']} |")

    for r in c["parts"]:
      lines.append(row(r["part"], r["calls"], _f(1e3 * r["seconds_per_call"], 2), r,
                       _pct(r["fraction_of_forward"])))
    un = c["unattributed_seconds"]
    label = "unattributed" if c["all_parts"] else "not in the chosen parts"
    lines.append(f"| {label} | | | {_f(1e3 * un)} | {_pct(un / fwd['seconds'])} | "
                 f"{_f((fwd['flops'] - c['parts_flops']) / 1e9, 2)} | | | | | | | |")
    lines.append(row("whole forward", 1, _f(1e3 * fwd["seconds"], 2), fwd, "100.0"))
    if c["missing_parts"]:
      lines.append(f"\nnot in this variant: {', '.join(c['missing_parts'])}")
    lines.append("")
  return "\n".join(lines)


def _json_ready(result):
  def clean(x):
    if isinstance(x, dict):
      return {k: clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
      return [clean(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
      return x.item()
    return x
  return clean(result)


# ------------------------------------------------------------------------------------------
# CLI.
# ------------------------------------------------------------------------------------------


class UsageError(ValueError):
  pass


def _choices(value: str, choices: Sequence[str], flag: str) -> list[str]:
  items = [v.strip() for v in value.split(",") if v.strip()]
  bad = [v for v in items if v not in choices]
  if bad or not items:
    raise UsageError(f"{flag} {value!r}: unknown {bad[0] if bad else 'empty list'}; expected a "
                     f"comma list of: {', '.join(choices)}")
  return items


def _ints(value: str, flag: str) -> list[int]:
  try:
    items = [int(v) for v in value.split(",") if v.strip()]
  except ValueError:
    items = []
  if not items or min(items) < 1:
    raise UsageError(f"{flag} {value!r}: expected a comma list of positive integers")
  return items


def _hw(value: str) -> tuple[int, int]:
  m = re.fullmatch(r"(\d+)x(\d+)", value.strip())
  if not m or int(m.group(1)) % 16 or int(m.group(2)) % 16 or not int(m.group(1)):
    raise UsageError(f"--hw {value!r}: expected HxW with H and W positive multiples of 16 "
                     "(e.g. 480x640)")
  return int(m.group(1)), int(m.group(2))


def parse_args(argv=None):
  parser = argparse.ArgumentParser(prog="python -m bench.parts", description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--variant", default=",".join(DEFAULT_VARIANTS),
                      help=f"comma list of: {', '.join(VARIANTS)}")
  parser.add_argument("--hw", default="480x640", help="image H x W (default 480x640)")
  parser.add_argument("--sources", default="2,7", help="source views N (comma list)")
  parser.add_argument("--frames", default="1,4", help="frames T (comma list)")
  parser.add_argument("--repeats", type=int, default=3)
  parser.add_argument("--parts", default="", help=f"comma list of: {', '.join(PARTS)} "
                      "(default all)")
  parser.add_argument("--json", default="", help="also write the results here")
  parser.add_argument("--profile", default="", help="write a profiler trace of one whole "
                      "forward (the first config's) into this directory (created)")
  parser.add_argument("--quiet", action="store_true")
  args = parser.parse_args(argv)
  args.variants = _choices(args.variant, VARIANTS, "--variant")
  args.part_list = _choices(args.parts, PARTS, "--parts") if args.parts else list(PARTS)
  args.part_list = [p for p in PARTS if p in args.part_list]  # forward order
  args.image_hw = _hw(args.hw)
  args.source_list = _ints(args.sources, "--sources")
  args.frame_list = _ints(args.frames, "--frames")
  if args.repeats < 1:
    raise UsageError(f"--repeats {args.repeats}: expected a positive integer")
  return args


def measure_peaks(log=lambda *a: None) -> dict[str, Any]:
  n = 2048 if jax.default_backend() == "cpu" else 8192
  mm = common.matmul_peak(n, jnp.float32)
  bw = common.memory_bandwidth()
  log(f"peaks: f32 {mm['flops_per_s'] / 1e9:.1f} GFLOP/s, memory {bw['bytes_per_s'] / 1e9:.1f}"
      " GB/s")
  return {"flops_per_s": mm["flops_per_s"], "matmul_n": n, "bytes_per_s": bw["bytes_per_s"],
          "stream_bytes": bw["array_bytes"]}


def rescore(config: dict[str, Any], peak_flops: float, peak_bw: float) -> None:
  """Recompute a `run_config` result's roofline columns against other peaks (in place)."""
  for r in [config["forward"]] + config["parts"]:
    r.update(roofline(r["flops"], r["bytes"], r["seconds"], peak_flops, peak_bw))


def run_grid(variants: Sequence[str], image_hw, sources: Sequence[int],
             frames: Sequence[int], repeats: int, parts: Sequence[str] = PARTS,
             profile_dir: str = "", log=lambda *a: None) -> dict[str, Any]:
  """Peaks, then `run_config` for every variant x N x T: {'machine', 'peaks', 'repeats',
  'configs'} (what `format_table` prints); the profile is of the first config."""
  result: dict[str, Any] = {"machine": machine_info(), "peaks": measure_peaks(log),
                            "repeats": repeats, "configs": []}
  grid = [(v, n, t) for v in variants for n in sources for t in frames]
  for i, (v, n, t) in enumerate(grid):
    where = profile_dir if i == 0 else ""
    result["configs"].append(run_config(v, image_hw, n, t, repeats,
                                        result["peaks"]["flops_per_s"],
                                        result["peaks"]["bytes_per_s"], parts, log, where))
    if where:
      result["profile_dir"] = os.path.abspath(where)
      log(f"profiler trace of one {v} N={n} T={t} forward written to {result['profile_dir']}")
    # On a shared or throttled host one measurement of the peaks can be well below what the
    # parts then reach (85 vs 123 GFLOP/s minutes apart on the 2-core VM): measure again
    # after every config and score every row against the highest seen, as bench/__main__.py
    # does for its forward rows.
    again = measure_peaks(log)
    for key in ("flops_per_s", "bytes_per_s"):
      result["peaks"][key] = max(result["peaks"][key], again[key])
  for config in result["configs"]:
    rescore(config, result["peaks"]["flops_per_s"], result["peaks"]["bytes_per_s"])
  return result


def main(argv=None) -> int:
  try:
    args = parse_args(argv)
  except UsageError as e:
    print(f"python -m bench.parts: {e}", file=sys.stderr)
    return 2
  log = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr, flush=True))
  result = run_grid(args.variants, args.image_hw, args.source_list, args.frame_list,
                    args.repeats, args.part_list, args.profile, log)
  if not args.quiet:
    print(format_table(result))
  if args.json:
    with open(args.json, "w") as f:
      json.dump(_json_ready(result), f, indent=1, default=float)
  return 0


if __name__ == "__main__":
  sys.exit(main())
