"""Look at what the model will see: pictures of a few batches and per-field statistics.

  python -m drivemvs_jax.data.inspect --config configs/tiny.py --split train --batches 2 \
      --out /tmp/inspect --config.data.image_hw='(96,128)'

`--config` is a Python file with `get_config()` returning either a data config or a full
config holding one under `.data`; `default` uses `default_data_config()`. `--config.data.a.b=v`
overrides a field (`--set a.b=v` is the same on the data section). Writes, for batch b,
element i, frame t, view v: `b{b}_i{i}_t{t}_v{v}.png`, a row of [image | image with the prompt
overlaid | depth (reference view only)], all with a turbo colour map in log depth. Nothing is
written outside `--out`.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
from typing import Sequence

import cv2
import ml_collections
import numpy as np

from drivemvs_jax import cli
from drivemvs_jax.data import config as config_lib
from drivemvs_jax.data import pipeline

PROG = "python -m drivemvs_jax.data.inspect"


def load_data_config(path: str, overrides: Sequence[str] = (), sets: Sequence[str] = (),
                     prog: str = PROG):
  """The data config of a config file (or 'default'), after `--config.data.a.b=v` overrides
  (`cli.apply_overrides`, as every command's) and `--set a.b=v` ones (the same, on the data
  section: `--set image_hw='(64,96)'` is `--config.data.image_hw='(64,96)'`)."""
  if path == "default":
    cfg = config_lib.default_data_config()
  else:
    if not pathlib.Path(path.partition(":")[0]).is_file():
      raise FileNotFoundError(f"--config {path}: no such file")
    cfg = cli.load_config_file(path)
  # A file may return the data config itself: as the `data` section of a full one, so that
  # the overrides are spelt as for every other command.
  full = cfg if "data" in cfg else ml_collections.ConfigDict({"data": cfg})
  for item in sets:
    key, has_value, value = item.partition("=")
    if not has_value:
      cli.usage_error(prog, f"--set {item!r}: expected KEY=VALUE (a field of the data config)")
    overrides = list(overrides) + [f"--config.data.{key}={value}"]
  return cli.apply_overrides(full, overrides, prog).data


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
  prog = cli.prog_name(PROG)
  overrides, argv = cli.split_overrides(sys.argv[1:] if argv is None else list(argv))
  parser = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0],
                                   epilog="--config.data.a.b=v overrides a field of the "
                                          "data config")
  parser.add_argument("--config", default="default")
  parser.add_argument("--split", default="train", choices=pipeline.SPLITS)
  parser.add_argument("--batches", type=int, default=1)
  parser.add_argument("--out", required=True)
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--set", action="append", default=[],
                      help="override a data-config field, e.g. --set image_hw='(64,96)' "
                           "(= --config.data.image_hw='(64,96)')")
  args = parser.parse_args(argv)
  try:
    cfg = load_data_config(args.config, overrides, args.set, prog)
  except (FileNotFoundError, cli.ConfigFileError) as e:
    cli.usage_error(prog, e)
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


def run() -> None:
  """The `drivemvs-inspect` console script and `python -m drivemvs_jax.data.inspect`."""
  sys.exit(main())


if __name__ == "__main__":
  run()
