"""float32 vs bfloat16 compute in training: the same run twice, loss curves side by side.

  python -m bench.train_precision [--config configs/tiny.py:steps=20] [--json OUT.json]

Trains the config (default configs/tiny.py, 20 steps) with `model.dtype='float32'` and then
`'bfloat16'` (parameters and optimiser state float32 in both; train/step.py: Precision), from
the same initialisation and the same batches, each in a fresh temporary workdir, and prints
the two loss curves, their relative difference per step and each run's wall time (compile
included). bfloat16 pays off on GPUs and TPUs; on a CPU it is emulated and slower,
so there the curves are the point, not the time.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from typing import Sequence

from drivemvs_jax import cli
from drivemvs_jax.train import loop

DTYPES = ("float32", "bfloat16")


def train_curve(config_path: str, dtype: str) -> dict[str, list[float]]:
  """{'loss': the loss of every step, 'total_s': the run's wall time} of one run in `dtype`."""
  config = cli.load_config_file(config_path)
  with config.unlocked():
    config.model.dtype = dtype
    config.train.log_every = 1
    config.train.eval_every = 0
    config.train.checkpoint_every = int(config.train.num_steps)
    config.train.tensorboard = "false"
    config.train.async_checkpoints = False
  with tempfile.TemporaryDirectory(prefix=f"train_precision_{dtype}_") as workdir:
    t0 = time.time()
    loop.train_and_evaluate(config, workdir)
    total = time.time() - t0
    rows = [json.loads(line) for line in open(f"{workdir}/metrics.jsonl")]
  losses = [r["loss"] for r in rows if "loss" in r]
  return {"loss": losses, "total_s": total}


def main(argv: Sequence[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog="python -m bench.train_precision",
                                   description=__doc__.split("\n\n")[0])
  parser.add_argument("--config", default="configs/tiny.py:steps=20")
  parser.add_argument("--json", default="", help="also write the curves here")
  args = parser.parse_args(argv)
  curves = {dtype: train_curve(args.config, dtype) for dtype in DTYPES}
  f32, bf16 = curves["float32"]["loss"], curves["bfloat16"]["loss"]
  print(f"{args.config}: loss per step (float32 | bfloat16 | relative difference)")
  for i, (a, b) in enumerate(zip(f32, bf16)):
    print(f"  step {i + 1:3d}  {a:9.5f}  {b:9.5f}  {abs(b - a) / max(abs(a), 1e-12):8.2e}")
  for dtype in DTYPES:
    print(f"{dtype}: {curves[dtype]['total_s']:.0f} s in all (compile included)")
  if args.json:
    with open(args.json, "w") as f:
      json.dump({"config": args.config, **curves}, f, indent=1)
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
