"""Frames/second of the synthetic world's renderer on one CPU core.

  python -m bench.synthetic_render [--frames 8] [--seed 0]

Prints a table for 640x480 and 128x160: camera only (image, depth, sky), camera + LiDAR (one
64-beam 360-degree sweep at 0.2 deg) and camera + LiDAR limited to +-60 deg of azimuth.
Pinned to one core with os.sched_setaffinity where the platform has it; OpenCV is limited to
one thread. Frames per CPU-second are the one-core figure even on a busy machine.
"""
from __future__ import annotations

import argparse
import os
import time


def _pin_one_core() -> str:
  if hasattr(os, "sched_setaffinity"):
    core = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {core})
    return f"pinned to core {core}"
  return "not pinned (no sched_setaffinity)"


def _fps(seq, frames: int, lidar: bool) -> tuple[float, float]:
  """(frames per CPU-second of this process, frames per wall-second)."""
  seq.frame(0) if lidar else seq.render_camera(0)  # warm caches (chunks, ray directions)
  cpu, wall = time.process_time(), time.perf_counter()
  for i in range(1, frames + 1):
    if lidar:
      seq.frame(i)
    else:
      seq.render_camera(i)
  return frames / (time.process_time() - cpu), frames / (time.perf_counter() - wall)


def main(argv: list[str] | None = None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--frames", type=int, default=8, help="timed frames per case (640x480)")
  parser.add_argument("--seed", type=int, default=0)
  args = parser.parse_args(argv)
  pinned = _pin_one_core()
  import cv2
  cv2.setNumThreads(1)
  from drivemvs_jax.data.synthetic import LidarSpec
  from drivemvs_jax.data.synthetic import SyntheticSequence

  print(f"synthetic renderer, seed {args.seed}, {pinned}; fps per CPU-second (wall-clock fps)")
  print(f"{'size':>9} | {'camera':>14} | {'camera+LiDAR 360':>16} | {'camera+LiDAR FOV':>16}")
  for hw, frames in (((480, 640), args.frames), ((128, 160), args.frames * 4)):
    seq = SyntheticSequence(args.seed, "day", num_frames=frames + 1, image_hw=hw)
    fov = SyntheticSequence(args.seed, "day", num_frames=frames + 1, image_hw=hw,
                            lidar=LidarSpec(azimuth_range_deg=(-60.0, 60.0)))
    cells = [_fps(seq, frames, lidar=False), _fps(seq, frames, lidar=True),
             _fps(fov, frames, lidar=True)]
    text = [f"{c:6.1f} ({w:5.1f})" for c, w in cells]
    print(f"{hw[1]:>4}x{hw[0]:<4} | {text[0]:>14} | {text[1]:>16} | {text[2]:>16}")


if __name__ == "__main__":
  main()
