r"""Command line of the synthetic driving world.

  python -m drivemvs_jax.data.synthetic export --out DIR --clips N --frames F --size HxW \
      --seed S [--condition day|dark|rain|static] [--no-lidar] [--overwrite]

writes N clip folders DIR/clip_000000 ... (DESIGN §8 format; seeds S..S+N-1; without
--condition the clips cycle through day, dark, rain, static) and one contact sheet per clip,
DIR/clip_000000.png (image | depth | LiDAR overlay).
"""
from __future__ import annotations

import argparse
import sys

from drivemvs_jax.data.synthetic import conditions as conditions_lib


def _parse_size(text: str) -> tuple[int, int]:
  try:
    h, w = (int(v) for v in text.lower().split("x"))
  except ValueError as e:
    raise argparse.ArgumentTypeError(f"--size: expected HxW like 96x128, found {text!r}") from e
  if h < 8 or w < 8:
    raise argparse.ArgumentTypeError(f"--size: expected at least 8x8, found {text!r}")
  return h, w


def _positive(text: str) -> int:
  value = int(text)
  if value < 1:
    raise argparse.ArgumentTypeError(f"expected a positive integer, found {text!r}")
  return value


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog="python -m drivemvs_jax.data.synthetic",
                                   description=__doc__.split("\n\n")[0])
  sub = parser.add_subparsers(dest="command", required=True)
  exp = sub.add_parser("export", help="render clips into clip folders")
  exp.add_argument("--out", required=True, help="output directory")
  exp.add_argument("--clips", type=_positive, default=1)
  exp.add_argument("--frames", type=_positive, default=24)
  exp.add_argument("--size", type=_parse_size, default=(96, 128), help="HxW, e.g. 480x640")
  exp.add_argument("--seed", type=int, default=0)
  exp.add_argument("--condition", choices=conditions_lib.CONDITIONS, default=None)
  exp.add_argument("--no-lidar", action="store_true", help="skip the LiDAR sweeps")
  exp.add_argument("--overwrite", action="store_true", help="allow existing clip folders")
  exp.add_argument("--quiet", action="store_true", help="no progress bar")
  args = parser.parse_args(argv)

  from drivemvs_jax.data.synthetic import export  # after parsing: --help stays fast
  roots = export.export_clips(args.out, args.clips, args.frames, args.size, seed=args.seed,
                              condition=args.condition, with_lidar=not args.no_lidar,
                              overwrite=args.overwrite, show_progress=not args.quiet)
  print(f"wrote {len(roots)} clip(s) to {args.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
