"""XLA compile time of DriveMVS with the transformer blocks unrolled vs under `nn.scan`.

  python -m bench.compile_time                              # test + tiny, 128x160, T=2, N=2
  python -m bench.compile_time --variants test --repeats 3 --json out.json

For each variant and `scan_blocks` in (False, True) it traces and compiles, from abstract
shapes only (nothing is run):
  forward  `model.apply(variables, batch, train=False)['depth']` (the eval step's forward);
  grad     `jax.value_and_grad` of the training loss (`train.step.model_loss_fn`: forward with
           train=True, modality dropout, `losses.total_loss`) with respect to the params.
Times are wall clock: `trace_s` is `jax.jit(f).lower(...)` (Python tracing + lowering to
StableHLO), `compile_s` is `.compile()` (XLA). Scan off and on are interleaved, repeat by
repeat, so that drifting load on a shared machine hits both alike; the summary gives the
minimum and the maximum over repeats. The persistent compilation cache is switched off.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from typing import Any

import jax

from bench import __main__ as bench_main


def _abstract(tree):
  return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), tree)


def _functions(variant: str, scan: bool, image_hw, frames: int, sources: int, batch_size: int):
  """(forward fn, grad fn, abstract variables, abstract batch) for one model."""
  from drivemvs_jax import losses  # pylint: disable=g-import-not-at-top
  from drivemvs_jax.models import drivemvs, variants  # pylint: disable=g-import-not-at-top
  from drivemvs_jax.train import step as step_lib  # pylint: disable=g-import-not-at-top
  cfg = variants.model_config(variant, scan_blocks=scan)
  model = drivemvs.build_model(cfg)
  batch = bench_main.synthetic_batch(image_hw, frames, sources, batch=batch_size)
  abstract_batch = _abstract(batch)
  variables = jax.eval_shape(
      lambda b: drivemvs.init_variables(model, b, jax.random.key(0)), abstract_batch)
  loss_fn = step_lib.model_loss_fn(model, losses.default_loss_config())

  def forward(v, b):
    return model.apply(v, b, train=False)["depth"]

  def grad(params, batch_stats, b, rng):
    return jax.value_and_grad(loss_fn, has_aux=True)(params, batch_stats, b, rng)

  rng = jax.eval_shape(lambda: jax.random.key(0))
  return {
      "forward": (forward, (variables, abstract_batch)),
      "grad": (grad, (variables["params"], variables.get("batch_stats", {}), abstract_batch,
                      rng)),
  }


def measure(fn, args) -> dict[str, float]:
  """Trace/lower and XLA compile seconds of `jax.jit(fn)` for abstract `args`."""
  start = time.perf_counter()
  lowered = jax.jit(fn).lower(*args)
  traced = time.perf_counter()
  lowered.compile()
  done = time.perf_counter()
  return {"trace_s": traced - start, "compile_s": done - traced}


def run(variants=("test", "tiny"), image_hw=(128, 160), frames: int = 2, sources: int = 2,
        batch_size: int = 2, repeats: int = 1, what=("forward", "grad"),
        log=functools.partial(print, flush=True)) -> list[dict[str, Any]]:
  """All measurements, one dict per (variant, what, scan, repeat)."""
  jax.config.update("jax_enable_compilation_cache", False)
  rows = []
  for variant in variants:
    fns = {scan: _functions(variant, scan, image_hw, frames, sources, batch_size)
           for scan in (False, True)}
    for name in what:
      for rep in range(repeats):
        for scan in (False, True):
          fn, args = fns[scan][name]
          row = {"variant": variant, "what": name, "scan_blocks": scan, "repeat": rep,
                 **measure(fn, args)}
          rows.append(row)
          log(f"{variant:5s} {name:8s} scan={str(scan):5s} rep {rep}: trace "
              f"{row['trace_s']:6.1f} s  compile {row['compile_s']:6.1f} s")
  return rows


def summarize(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
  """Min / max of trace and compile seconds per (variant, what, scan_blocks)."""
  groups: dict[tuple, list[dict[str, Any]]] = {}
  for r in rows:
    groups.setdefault((r["variant"], r["what"], r["scan_blocks"]), []).append(r)
  out = []
  for (variant, what, scan), rs in groups.items():
    out.append({"variant": variant, "what": what, "scan_blocks": scan, "n": len(rs),
                **{f"{k}_{agg.__name__}": agg(r[k] for r in rs)
                   for k in ("trace_s", "compile_s") for agg in (min, max)}})
  return out


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog="python -m bench.compile_time", description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--variants", default="test,tiny")
  parser.add_argument("--what", default="forward,grad")
  parser.add_argument("--size", default="128x160", help="HxW, multiples of 16")
  parser.add_argument("--frames", type=int, default=2)
  parser.add_argument("--sources", type=int, default=2)
  parser.add_argument("--batch", type=int, default=2)
  parser.add_argument("--repeats", type=int, default=1)
  parser.add_argument("--json", default="", help="write rows + summary here")
  args = parser.parse_args(argv)
  h, w = (int(x) for x in args.size.lower().split("x"))
  if h % 16 or w % 16:
    parser.error(f"--size {args.size}: H and W must be multiples of 16")
  rows = run(tuple(args.variants.split(",")), (h, w), args.frames, args.sources, args.batch,
             args.repeats, tuple(args.what.split(",")))
  summary = summarize(rows)
  print(f"\ncompile seconds (min-max over {args.repeats} repeats), {h}x{w}, T={args.frames}, "
        f"N={args.sources}, batch {args.batch}, backend {jax.default_backend()}")
  print(f"{'variant':8s} {'what':8s} {'unrolled':>15s} {'scanned':>15s}  speed-up")
  by_key = {(s["variant"], s["what"], s["scan_blocks"]): s for s in summary}
  for variant in args.variants.split(","):
    for what in args.what.split(","):
      off, on = by_key[(variant, what, False)], by_key[(variant, what, True)]
      fmt = lambda s: f"{s['compile_s_min']:6.1f}-{s['compile_s_max']:6.1f}"
      print(f"{variant:8s} {what:8s} {fmt(off):>15s} {fmt(on):>15s}  "
            f"{off['compile_s_min'] / on['compile_s_min']:5.2f}x")
  if args.json:
    with open(args.json, "w") as f:
      json.dump({"rows": rows, "summary": summary, "image_hw": [h, w], "frames": args.frames,
                 "sources": args.sources, "batch": args.batch,
                 "backend": jax.default_backend()}, f, indent=1)
  return 0


if __name__ == "__main__":
  sys.exit(main())
