"""Command line of the clip importers: `python -m drivemvs_jax.data.make_clip IMPORTER ...`.

Each importer is a subcommand with its own `--help`; all take `--out CLIP` and `--overwrite`.
On success one line summarises the clip (the clip reader's `--check` line); a problem with an
input is one line naming the file and what was expected, exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import Sequence

from drivemvs_jax import cli

PROG = "python -m drivemvs_jax.data.make_clip"
# Subcommand -> (module, one-line help).
IMPORTERS = {
    "folder": ("drivemvs_jax.data.make_clip.folder",
               "images (or a video) + a pose file + intrinsics [+ LiDAR / prompt PNGs]"),
    "kitti_raw": ("drivemvs_jax.data.make_clip.kitti_raw",
                  "one KITTI raw drive: camera 02 or 03, velodyne sweeps, oxts poses"),
    "colmap": ("drivemvs_jax.data.make_clip.colmap",
               "a COLMAP sparse model + undistorted images, scaled by --scale or LiDAR"),
    "nuscenes": ("drivemvs_jax.data.make_clip.nuscenes",
                 "one scene of a nuScenes-format dataset: a camera + LIDAR_TOP, ego poses"),
}


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, object]]:
  parser = argparse.ArgumentParser(
      prog=cli.prog_name(PROG), description="Turns your data into a clip folder (images, intrinsics, poses, "
      "optional LiDAR or prompt depth images) that train.py, eval.py and predict read.")
  sub = parser.add_subparsers(dest="importer", required=True, metavar="IMPORTER")
  modules = {}
  for name, (module_name, help_text) in IMPORTERS.items():
    module = importlib.import_module(module_name)
    modules[name] = module
    p = sub.add_parser(name, help=help_text, description=module.__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    module.add_arguments(p)
    p.add_argument("--out", required=True, metavar="CLIP", help="the clip folder to write")
    p.add_argument("--overwrite", action="store_true",
                   help="replace a clip already in --out (only the clip format's files)")
  return parser, modules


def main(argv: Sequence[str] | None = None) -> int:
  parser, modules = build_parser()
  args = parser.parse_args(argv)
  from drivemvs_jax.data.sources.base import DataError  # pylint: disable=g-import-not-at-top
  try:
    seq = modules[args.importer].run(args)
  except (DataError, FileNotFoundError, NotADirectoryError, PermissionError) as e:
    # The message names the file and what was expected; a traceback would only bury it.
    cli.usage_error(f"{cli.prog_name(PROG)} {args.importer}", e)
  from drivemvs_jax.data import clip_folder  # pylint: disable=g-import-not-at-top
  print(clip_folder.summary_line(seq))
  return 0


def run() -> None:
  """The `drivemvs-make-clip` console script and `python -m drivemvs_jax.data.make_clip`."""
  sys.exit(main())


if __name__ == "__main__":
  run()
