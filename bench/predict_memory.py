"""Peak RSS of `drivemvs_jax.predict` on 50 vs 200 frames of one clip: memory must stay flat.

  python -m bench.predict_memory [--clip DIR] [--size 48x64] [--baseline densify_nearest]
                                 [--workdir RUN [--config CFG]] [--keep DIR]

Without --clip, a 200-frame synthetic clip is exported into a temporary folder first (about
0.3-0.5 s per frame on CPU). Each run is a fresh subprocess that predicts the first N frames and
reports its own peak RSS (`resource.getrusage(RUSAGE_SELF).ru_maxrss`), so the two numbers
are independent. Sliding windows hold at most T frames of predictions and an LRU cache of
decoded frames, so the 200-frame peak should match the 50-frame one within a few MiB.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys
import tempfile

_CHILD = r"""
import json, resource, sys
from drivemvs_jax import predict
args = json.loads(sys.argv[1])
argv = ["--clip", args["clip"], "--out", args["out"], "--max_frames", str(args["frames"]),
        "--quiet", "--stride", "1"] + args["extra"]
predict.main(argv)
print("PEAK_RSS_KB", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


def _run(clip: str, frames: int, out: str, extra: list[str]) -> float:
  payload = json.dumps({"clip": clip, "frames": frames, "out": out, "extra": extra})
  res = subprocess.run([sys.executable, "-c", _CHILD, payload], capture_output=True, text=True,
                       check=True)
  line = next(l for l in res.stdout.splitlines() if l.startswith("PEAK_RSS_KB"))
  return int(line.split()[1]) / 1024.0


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--clip", help="existing clip folder with >= 200 frames")
  parser.add_argument("--size", default="48x64", help="HxW of the exported clip")
  parser.add_argument("--baseline", default="densify_nearest")
  parser.add_argument("--workdir", help="evaluate a training run instead of a baseline")
  parser.add_argument("--config", help="config file for --workdir")
  parser.add_argument("--frames", default="50,200")
  parser.add_argument("--keep", help="folder to keep the exported clip and the predictions in "
                      "(default: a temporary folder, removed)")
  args = parser.parse_args(argv)
  counts = [int(v) for v in args.frames.split(",")]
  extra = (["--workdir", args.workdir] + (["--config", args.config] if args.config else [])
           if args.workdir else ["--baseline", args.baseline])
  with tempfile.TemporaryDirectory() as tmp_dir:
    tmp = args.keep or tmp_dir
    pathlib.Path(tmp).mkdir(parents=True, exist_ok=True)
    clip = args.clip
    if clip is None:
      from drivemvs_jax.data.synthetic import export  # pylint: disable=g-import-not-at-top
      h, w = (int(v) for v in args.size.split("x"))
      clip = str(export.export_clip(pathlib.Path(tmp) / "clip", 1_000_000, "day", max(counts),
                                    (h, w), sheet_path=""))
    rows = []
    for n in counts:
      peak = _run(clip, n, str(pathlib.Path(tmp) / f"out_{n}"), extra)
      rows.append((n, peak))
      print(f"frames={n:4d}  peak RSS {peak:8.1f} MiB", flush=True)
    growth = rows[-1][1] - rows[0][1]
    print(f"growth {rows[0][0]} -> {rows[-1][0]} frames: {growth:+.1f} MiB")
  return 0


if __name__ == "__main__":
  sys.exit(main())
