"""DriveMVS as in the paper: ViT-B, 640x480, clips of T=4 frames, 240k steps.

  python train.py --config configs/full.py --workdir runs/full \
      --config.data_root=/data/drivemvs      # TartanAir, TartanGround, VKITTI2, MVS-Synth
  python train.py --config configs/full.py:synthetic --workdir runs/full_synth

Paper recipe (DESIGN §6): 4 x A100, 240k steps, batch 6 (global), 640x480; learning rates
1e-4 (matching encoder + cost-volume MLPs, x0.1 after 24k), 5e-5 -> 5e-8 linear (TCC, prompt
encoder, STD), 5e-6 -> 5e-9 linear (mono encoder); AdamW, weight decay 1e-4; modality dropout
0.5; prompt availability 0.5 / 0.25 / 0.25; flips 0.5.

The training mixture reads, under `data_root`: `tartanair/`, `tartanground/`, `vkitti2/`,
`mvssynth/` (each in its dataset's own layout; see drivemvs_jax/data/sources). A missing folder
raises an error naming it when training starts. Prompts are synthesised from the dense ground
truth (virtual LiDAR, 8-64 beams).

Arguments: `synthetic` (the same model and recipe on the built-in synthetic world: no
download), `steps=N`, `batch=B`, `sources=N` (source views per frame, 2..7), `frames=T`.

Training memory: the ViT blocks run under `nn.scan` and every part is rematerialised
(`model.remat`), and the TCC's attentions run over query chunks: XLA's compiled peak of the
train step at T=4, batch 1, 640x480 is 21.4 GB on the CPU backend (71 GB without; see
`python -m bench.train_memory`). Set `--config.model.remat='()'` where memory is plentiful:
the step is ~1/3 cheaper without recomputation.
"""

from drivemvs_jax.config_lib import base_config, parse_arg
from drivemvs_jax.data import config as data_config
from drivemvs_jax.models import variants as model_variants

PAPER_SOURCES = ("tartanair", "tartanground", "vkitti2", "mvssynth")


def get_config(arg=None):
  args = parse_arg(arg, synthetic=False, steps=240_000, batch=6, sources=2, frames=4,
                   root="")
  config = base_config(variant="full", image_hw=(480, 640), frames=args.frames,
                       sources=args.sources, batch_size=args.batch, num_steps=args.steps)
  # Memory for compute (module docstring); scanned blocks are also faster to compile.
  config.model.scan_blocks = True
  config.model.remat = model_variants.REMAT_PARTS
  config.train.log_every = 50
  config.train.checkpoint_every = 2000
  config.train.eval_every = 5000
  config.data.worker_count = 8
  config.data_root = args.root
  if args.synthetic:
    config.data.sources.synthetic.image_hw = (480, 640)
    config.data.sources.synthetic.num_sequences = 256
    config.data.sources.synthetic.num_frames = 40
    # As for the paper's mixture: virtual 8-64 beam LiDAR from the dense GT (the world's own
    # sweep always has 64 beams).
    config.data.sources.synthetic.prompt = "synthesize"
  else:
    # Roots follow `--config.data_root` lazily (FieldReference), so one flag moves them all.
    config.data.sources = {}
    for name in PAPER_SOURCES:
      source = data_config.source_config(name, weight=1.0, prompt="synthesize")
      source.root = config.get_ref("data_root") + f"/{name}"
      source.root_hint = ("set --config.data_root to the folder holding "
                          + ", ".join(f"{n}/" for n in PAPER_SOURCES))
      config.data.sources[name] = source
  return config
