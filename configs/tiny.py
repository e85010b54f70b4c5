"""DriveMVS-tiny on the built-in synthetic world: the CPU demo, CI and the results table.

  python train.py --config configs/tiny.py --workdir runs/tiny
  python eval.py --config configs/tiny.py --workdir runs/tiny --out runs/tiny/eval

Same code as the paper model at CPU size: a 12-block ViT of width 96 for the mono encoder and
the Triple-Cues Combiner, 32 depth planes, 128x160 images, clips of T=2 frames with N=2
sources, batch 2, prompts synthesised from the GT with 8..64 beams (the benchmark uses 16).
Plus the parts the authors' release added to make the prompt pay (RELEASE.md): source prompts
transferred into the reference view, the output-space prompt refiner (plus our nearest-prompt
map), prompt modes drawn per clip, clip-consistent augmentation, stereo-failure augmentation
and a far-range prompt cut.
Arguments (`configs/tiny.py:steps=300,size=64x96`): `steps`, `size` (HxW,
multiples of 16), `batch`.
"""

import ml_collections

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
  # Prompts as the paper makes them for training sets without a usable sweep: virtual LiDAR
  # from the dense GT with 8..64 beams, mounting jitter, noise, dropouts and flying points.
  # The synthetic sweep itself always has 64 beams while the benchmark prompts with 16, so
  # training on it would never show the model the sparsity it is evaluated at.
  config.data.sources.synthetic.prompt = "synthesize"
  # 32 scenes x 24 frames rendered once and kept in the frame cache (~0.3 GB at 128x160):
  # after the first epoch the loader no longer competes with the train step for the CPU.
  config.data.sources.synthetic.num_sequences = 32
  config.data.frame_cache_size = 1024
  # A run of a few hundred steps cannot afford to hide each cue half of the time (the paper's
  # 0.5): the prompt branches start at zero and only learn from batches that carry prompts.
  # The metric cue is now dropped through the prompt mode `none` (below), not the model's
  # modality dropout; the mono cue keeps its 0.2.
  config.model.modality_dropout.update(metric=0.0, mono=0.2)
  # The release's prompt pathways (docs/DECISIONS.md "Prompts that pay"): source prompts in
  # the reference view (prompt-encoder channels and PACV inputs) and the output-space prompt
  # refiner, narrow here (hidden 8: the train step stays within 10% of the one without these
  # pathways on this CPU, bench row in the README; hidden 16 cost +14%; the release uses 64).
  config.model.transfer_source_prompts = True
  config.model.prompt_refiner.update(enabled=True, hidden=8, feature_proj=8)
  # Ours, not the release's (DECISIONS "The refiner's nearest-fill map"): the refiner may
  # also blend in the residual to the nearest return, so that above the LiDAR's top beam a
  # pixel the image calls far can take the depth of the return below it (the dark suite's
  # shortfall, README "Where the prompt still loses"); `ablations/nearest_fill_off.py`.
  config.model.prompt_refiner.nearest_fill = True
  # Prompt modes per clip (the release's 40/20/20/20) and stereo failures (static sources 15%,
  # pose-scale error +-30% 25%). The release's far-range prompt cut stays off here: with the
  # prompt-derived range in training (below) a cut also shrinks the planes' range below the
  # scene, and the synthetic LiDAR has no range limit to imitate.
  config.data.prompt_modes = ml_collections.ConfigDict(
      dict(both=0.4, cur_only=0.2, src_only=0.2, none=0.2))
  config.data.stereo_failure.update(static_prob=0.15, pose_scale_prob=0.25,
                                    pose_scale_range=0.3)
  config.data.prompt_range_cut.prob = 0.0
  # The depth range the planes and the output sigmoid span comes from the prompts in
  # training too (0.5 q02, 2 q98), the rule evaluation uses: the GT rule (min U[0.5,1),
  # max U[1,2)) is dominated by the far background here (~400 m against ~100 m from the
  # prompts), and a network that learnt depth relative to one range is miscalibrated on the
  # other. Only ~2% of the GT pixels lie beyond the prompt range.
  config.data.depth_range.train = "prompt"
  # Clips without prompts (mode `none`) get the pose heuristic, as evaluation's 'auto' rule.
  config.data.depth_range.no_prompt = "heuristic"
  return config
