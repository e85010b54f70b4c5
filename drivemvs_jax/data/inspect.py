"""Look at what the model will see: pictures of a few batches and per-field statistics.

  python -m drivemvs_jax.data.inspect --config configs/tiny.py --split train --batches 2 \
      --out /tmp/inspect

`--config` is a Python file with `get_config()` returning either a data config or a full
config holding one under `.data`; `default` uses `default_data_config()`. Writes, for batch b,
element i, frame t, view v: `b{b}_i{i}_t{t}_v{v}.png`, a row of [image | image with the prompt
overlaid | depth (reference view only)], all with a turbo colour map in log depth. Nothing is
written outside `--out`.
"""

from __future__ import annotations

import argparse
import importlib.util
import pathlib
import sys

import cv2
import numpy as np

from drivemvs_jax.data import config as config_lib
from drivemvs_jax.data import pipeline


def load_data_config(path: str, overrides: list[str] = ()):
  """The data config of a config file (or 'default'); `key=value` overrides (python literals)."""
  if path == "default":
    cfg = config_lib.default_data_config()
  else:
    spec = importlib.util.spec_from_file_location("_inspect_config", path)
    if spec is None or not pathlib.Path(path).is_file():
      raise FileNotFoundError(f"--config {path}: no such file")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    cfg = module.get_config()
    cfg = cfg.data if "data" in cfg else cfg
  import ast  # pylint: disable=g-import-not-at-top
  for item in overrides:
    key, value = item.split("=", 1)
    node = cfg
    *parents, leaf = key.split(".")
    for p in parents:
      node = node[p]
    try:
      node[leaf] = ast.literal_eval(value)
    except (ValueError, SyntaxError):
      node[leaf] = value
  return cfg


def colorize_depth(depth: np.ndarray, d_min: float, d_max: float) -> np.ndarray:
  """uint8 [H,W,3] RGB turbo colours of log depth in [d_min, d_max]; black where depth is 0."""
  valid = depth > 0
  x = (np.log(np.maximum(depth, 1e-6)) - np.log(d_min)) / max(np.log(d_max / d_min), 1e-6)
  x = np.clip(1.0 - x, 0.0, 1.0)  # near = red
  rgb = cv2.applyColorMap((x * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1]
  return np.where(valid[..., None], rgb, 0).astype(np.uint8)


def view_picture(batch: dict, i: int, t: int, v: int) -> np.ndarray:
  """[image | prompt overlay | depth] of one view, uint8 RGB."""
  image = (np.clip(batch["images"][i, t, v], 0, 1) * 255).astype(np.uint8)
  d_min, d_max = (float(x) for x in batch["depth_range"][i])
  prompt = batch["prompt"][i, t, v]
  overlay = image.copy()
  hit = prompt > 0
  if hit.any():
    overlay[hit] = colorize_depth(prompt, d_min, d_max)[hit]
  depth = (colorize_depth(batch["depth"][i, t], d_min, d_max) if v == 0
           else np.zeros_like(image))
  pad = np.full((image.shape[0], 2, 3), 255, np.uint8)
  row = np.concatenate([image, pad, overlay, pad, depth], axis=1)
  if not batch["view_valid"][i, t, v]:
    row = (row * 0.3).astype(np.uint8)
  return row


def field_stats(batch: dict) -> list[str]:
  """One line per array field: shape, dtype, min/mean/max, fraction nonzero."""
  lines = []
  arrays, _ = pipeline.split_batch(batch)
  for key in sorted(arrays):
    a = np.asarray(arrays[key])
    f = a.astype(np.float64)
    lines.append(f"  {key:12s} {str(list(a.shape)):24s} {a.dtype.name:8s} min {f.min():10.4g} "
                 f"mean {f.mean():10.4g} max {f.max():10.4g} nonzero {np.mean(a != 0):6.3f}")
  return lines


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--config", default="default")
  parser.add_argument("--split", default="train", choices=pipeline.SPLITS)
  parser.add_argument("--batches", type=int, default=1)
  parser.add_argument("--out", required=True)
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--set", action="append", default=[],
                      help="override a data-config field, e.g. --set image_hw=(64,96)")
  args = parser.parse_args(argv)
  cfg = load_data_config(args.config, args.set)
  out = pathlib.Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  it = pipeline.make_iterator(cfg, args.split, seed=args.seed)
  for b in range(args.batches):
    batch = next(it)
    _, meta = pipeline.split_batch(batch)
    print(f"batch {b}:")
    for line in field_stats(batch):
      print(line)
    B, T, V = batch["view_valid"].shape
    for i in range(B):
      print(f"  [{i}] {meta['scene'][i]} frames {meta['frame_ids'][i].tolist()} condition "
            f"{str(meta['condition'][i])!r} range {batch['depth_range'][i].round(2).tolist()}")
      for t in range(T):
        for v in range(V):
          pic = view_picture(batch, i, t, v)
          path = out / f"b{b}_i{i}_t{t}_v{v}.png"
          cv2.imwrite(str(path), pic[..., ::-1])
  print(f"wrote pictures to {out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
