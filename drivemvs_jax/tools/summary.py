"""Parameter counts per top-level module and the FLOPs of one forward, without running it.

    python -m drivemvs_jax.tools.summary --config configs/full.py
    python -m drivemvs_jax.tools.summary --variant test --image_hw 64x96 --frames 2 --sources 2

Shapes come from the config's `data.image_hw`, `data.frames_per_clip`, `data.num_sources`
(batch 1) or from the flags. Parameters come from `jax.eval_shape` of `init` (nothing is
allocated); FLOPs and memory from XLA's cost and memory analysis of the compiled (not run)
eval-mode forward (`depth_range_mode="batch"`, no refinement; `--refine N` adds passes).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Sequence
from typing import Any

import jax
import ml_collections
import numpy as np
from flax.core import meta as flax_meta

from drivemvs_jax.models import drivemvs
from drivemvs_jax.models import variants


@dataclasses.dataclass
class Summary:
  """What `summarize` found."""
  params_per_module: dict[str, int]
  batch_stats: int
  flops: float | None
  temp_bytes: int | None
  argument_bytes: int | None
  output_bytes: int | None
  shapes: dict[str, tuple[int, ...]]

  @property
  def total_params(self) -> int:
    return sum(self.params_per_module.values())


def _abstract(tree: Any) -> Any:
  return jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype), tree)


def summarize(model_config: ml_collections.ConfigDict, image_hw: tuple[int, int],
              frames: int, sources: int, *, batch_size: int = 1, flops: bool = True,
              num_refinement_steps: int = 0) -> Summary:
  """Counts parameters (eval_shape) and, with `flops`, compiles the forward for its costs."""
  model = drivemvs.build_model(model_config)
  batch = drivemvs.example_batch(model_config, batch_size=batch_size, frames=frames,
                                 views=sources + 1, image_hw=tuple(image_hw))
  variables = flax_meta.unbox(jax.eval_shape(
      lambda: model.init({"params": jax.random.key(0), "dropout": jax.random.key(0)},
                         drivemvs.example_batch(model_config))))
  per_module = {name: int(sum(np.prod(x.shape) for x in jax.tree.leaves(tree)))
                for name, tree in variables["params"].items()}
  n_stats = int(sum(np.prod(x.shape) for x in jax.tree.leaves(variables.get("batch_stats",
                                                                              {}))))
  result = Summary(per_module, n_stats, None, None, None, None,
                   {k: tuple(v.shape) for k, v in batch.items()})
  if not flops:
    return result
  mode = "mvsanywhere" if num_refinement_steps else "batch"
  fn = jax.jit(lambda v, b: model.apply(v, b, depth_range_mode=mode,
                                        num_refinement_steps=num_refinement_steps)["depth"])
  compiled = fn.lower(variables, _abstract(batch)).compile()
  cost = compiled.cost_analysis()
  if isinstance(cost, (list, tuple)):
    cost = cost[0] if cost else {}
  result.flops = float(cost.get("flops", float("nan"))) if cost else None
  mem = compiled.memory_analysis()
  if mem is not None:
    result.temp_bytes = int(mem.temp_size_in_bytes)
    result.argument_bytes = int(mem.argument_size_in_bytes)
    result.output_bytes = int(mem.output_size_in_bytes)
  return result


def format_summary(s: Summary, title: str) -> str:
  lines = [title, f"{'module':<18} {'params':>14} {'share':>7}"]
  total = max(s.total_params, 1)
  for name, n in sorted(s.params_per_module.items(), key=lambda kv: -kv[1]):
    lines.append(f"{name:<18} {n:>14,d} {100 * n / total:>6.1f}%")
  lines.append(f"{'total':<18} {s.total_params:>14,d}")
  lines.append(f"batch_stats: {s.batch_stats:,d} values")
  lines.append("input shapes: " + ", ".join(f"{k} {list(v)}" for k, v in s.shapes.items()))
  if s.flops is not None:
    lines.append(f"forward: {s.flops / 1e9:,.2f} GFLOP (XLA cost analysis, compiled, not run)")
  if s.temp_bytes is not None:
    lines.append(f"memory: temp {s.temp_bytes / 2**20:,.1f} MiB, arguments "
                 f"{s.argument_bytes / 2**20:,.1f} MiB, outputs {s.output_bytes / 2**20:,.1f} MiB")
  return "\n".join(lines)


def _parse_hw(text: str) -> tuple[int, int]:
  try:
    h, w = (int(x) for x in text.lower().split("x"))
  except ValueError as e:
    raise argparse.ArgumentTypeError(f"expected HxW such as 64x96, found {text!r}") from e
  return h, w


def _load_config(spec_text: str) -> ml_collections.ConfigDict:
  """`get_config(arg)` of a `configs/*.py[:arg]` file."""
  import importlib.util  # pylint: disable=g-import-not-at-top
  import pathlib  # pylint: disable=g-import-not-at-top
  path, _, arg = spec_text.partition(":")
  if not pathlib.Path(path).is_file():
    raise FileNotFoundError(f"--config: {path} does not exist")
  spec = importlib.util.spec_from_file_location("_summary_config", path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module.get_config(arg) if arg else module.get_config()


def main(argv: Sequence[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog="python -m drivemvs_jax.tools.summary",
                                   description=__doc__.split("\n\n")[0])
  parser.add_argument("--config", default=None, help="configs/*.py[:arg] with get_config()")
  parser.add_argument("--variant", default=None, help=f"one of {variants.VARIANTS}")
  parser.add_argument("--image_hw", type=_parse_hw, default=None, help="HxW, e.g. 64x96")
  parser.add_argument("--frames", type=int, default=None)
  parser.add_argument("--sources", type=int, default=None)
  parser.add_argument("--refine", type=int, default=0, help="refinement passes in the forward")
  parser.add_argument("--no_flops", action="store_true", help="parameters only (no compile)")
  args = parser.parse_args(argv)
  if args.config:
    config = _load_config(args.config)
    model_config = config.model
    image_hw = args.image_hw or tuple(config.data.image_hw)
    frames = args.frames or int(config.data.frames_per_clip)
    sources = args.sources or int(config.data.num_sources)
    title = f"== {args.config}"
  else:
    if not args.variant:
      parser.error("give --config FILE or --variant NAME (with --image_hw, --frames, --sources)")
    model_config = variants.model_config(args.variant)
    image_hw = args.image_hw or (64, 96)
    frames, sources = args.frames or 1, args.sources or 2
    title = f"== variant {args.variant}"
  title += f": {image_hw[0]}x{image_hw[1]}, T={frames}, N={sources} sources, B=1"
  s = summarize(model_config, image_hw, frames, sources, flops=not args.no_flops,
                num_refinement_steps=args.refine)
  print(format_summary(s, title))
  return 0


if __name__ == "__main__":
  sys.exit(main())
