"""DriveMVS-tiny on the built-in synthetic world: the CPU demo, CI and the results table.

  python train.py --config configs/tiny.py --workdir runs/tiny
  python eval.py --config configs/tiny.py --workdir runs/tiny --out runs/tiny/eval

Same code as the paper model at CPU size: a 12-block ViT of width 96 for the mono encoder and
the Triple-Cues Combiner, 32 depth planes, 128x160 images, clips of T=2 frames with N=2
sources, batch 2. Arguments (`configs/tiny.py:steps=300,size=64x96`): `steps`, `size` (HxW,
multiples of 16), `batch`.
"""

from drivemvs_jax.config_lib import base_config, parse_arg


def get_config(arg=None):
  args = parse_arg(arg, steps=2000, size="128x160", batch=2)
  h, w = (int(x) for x in args.size.lower().split("x"))
  config = base_config(variant="tiny", image_hw=(h, w), frames=2, sources=2,
                       batch_size=args.batch, num_steps=args.steps)
  config.data.sources.synthetic.image_hw = (h, w)
  config.train.log_every = 10
  config.train.checkpoint_every = 200
  config.train.eval_every = 500
  config.train.eval_batches = 8
  # Trained from scratch (no pretrained weights offline), so the paper's fine-tuning learning
  # rates (5e-6 for the mono encoder) are far too low: every group starts at 2e-4 after a
  # short warm-up; the matching group drops x0.1 at 80% of the run (not the paper's 10%,
  # which would starve the from-scratch matching encoder), the others decay linearly to 1%.
  sched = config.optim.schedules
  sched.matching.update(base_lr=2e-4, warmup_steps=20,
                        boundaries=(max(1, round(0.8 * args.steps)),))
  sched.tcc.update(base_lr=2e-4, end_lr=2e-6, warmup_steps=20)
  sched.mono.update(base_lr=2e-4, end_lr=2e-6, warmup_steps=20)
  return config
