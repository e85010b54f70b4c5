"""Model configurations of the variants (DESIGN.md §4.8).

* `full`: the paper: ViT-B mono encoder and combiner, 64 planes, PACV, TCC, STD.
* `mvsanywhere`: MVSAnywhere exactly (real ViT-B sizes): no PACV, no prompt encoder, the TCC
  reduced to MVSAnywhere's CV ViT with fusers, no temporal layers.
* `vectors`: MVSAnywhere at the reduced widths of the reference test vectors
  (`tests/data/*_public.safetensors`: ViT width 40, 4 heads, DPT 16 / [16, 24, 32, 48], 32
  planes).
* `vectors_drivemvs`: DriveMVS (`full`'s switches: PACV, prompt encoder, TCC refinements,
  temporal layers with the motion module) at the widths of `vectors`: initialised from the
  MVSAnywhere vector weights with the new branches at their zero init, it must reproduce the
  vectors (`python -m drivemvs_jax.tools.parity FILE --as drivemvs`).
* `tiny`: DriveMVS at CPU size (narrow 12-layer ViT, 32 planes) for CI training and the demo.
* `test`: `tiny` with 6-block ViTs (mono layers 0..5, fusion/outputs after blocks 2..5) and 16
  planes: the same code paths at a fraction of the compile time, for unit tests.
* `release`: the authors' DriveMVS release (`model.form="release"`, RELEASE.md §4) at the real
  ViT-B widths: cost volume with the prompt hint MLP (no PACV), the release prompt encoder
  (`SparsePromptPatchEmbed`, stages 64..512) feeding additive prompt fusers in the plain CV
  ViT (no TCC refinements), the DPT head with x2 heads and Video-Depth-Anything's temporal
  modules (no motion embedding), the output-space prompt refiner (hidden 64), source
  prompts transferred into the reference view, no modality dropout.
* `release_vectors`: `release` at the reduced widths of the release vectors (vectors README
  R.3: ViT 40 / 4 heads, DPT 32 / [16, 24, 32, 32], prompt stages [16, 24, 32, 48], refiner
  hidden 32, 32 planes).
* `release_tiny`: `release` at `tiny`'s widths (refiner hidden 8), for CPU training.

`model_config(variant, **overrides)` returns an ml_collections ConfigDict; `configs/*.py` embed
it as `config.model`, and ablations flip single switches (`cost_volume.pacv`,
`combiner.metric`, `combiner.mono_refine`, `prompt_encoder.enabled`, `decoder.temporal`,
`decoder.motion`, `transfer_source_prompts`).
"""

from __future__ import annotations

import ml_collections

VARIANTS = ("full", "mvsanywhere", "vectors", "vectors_drivemvs", "tiny", "test", "release",
            "release_vectors", "release_tiny")
# `model.form`: how the parts are wired (models/drivemvs.py). "paper": the paper's DriveMVS
# (prompts encoded once with the clip's range, the refiner's prompts as `depth_to_logit`);
# "release": the authors' release (RELEASE §4: the release's prompt encoding with each pass's
# range feeds the prompt encoder and the refiner). No key = "paper".
FORMS = ("paper", "release")
# `remat` entries: the matching encoder (whole); the mono ViT's blocks; the TCC's blocks and
# refine/cross attentions; the prompt encoder's conv blocks; the DPT decoder's temporal layers,
# fusion blocks and heads.
REMAT_PARTS = ("matching", "mono", "combiner", "prompt", "decoder")


def _base(embed_dim: int, heads: int, planes: int, dpt_features: int,
          dpt_out: tuple[int, int, int, int], patch_outs: tuple[int, int],
          patch_proj: tuple[int, int]) -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.dtype = "float32"               # compute dtype ('bfloat16' on GPU/TPU); params stay f32
  # Mono ViT / combiner blocks under nn.scan (params `blocks_scan_{a}_{b}`, stacked on a
  # leading "layers" axis; convert/vit_dpt.py::to_model_layout): same outputs, faster compile.
  c.scan_blocks = False
  # Parts rematerialised in the backward pass (REMAT_PARTS): their activations are recomputed
  # instead of kept, ~1/3 more train-step compute for a fraction of the memory. The cost
  # volume has its own per-plane switch (`cost_volume.remat`).
  c.remat = ()
  c.form = "paper"                  # FORMS
  c.num_planes = planes
  # Source prompts transferred into the reference view (geometry/prompt_transfer.py) as two
  # more prompt-encoder channels and two more PACV absolute inputs per source. Off for
  # checkpoints made before it existed (their config.json lacks it).
  c.transfer_source_prompts = False
  c.matching = ml_collections.ConfigDict(dict(feature_dim=16, stem_dim=64, head_dim=128))
  # hints: the release's prompt hint MLP on the cost volume's (s, w) (RELEASE §5.3); off for
  # checkpoints made before it existed (no key = off).
  c.cost_volume = ml_collections.ConfigDict(dict(
      pacv=True, plane_chunk=8, abs_hidden=(16, 16), remat=True, hints=False))
  c.mono = ml_collections.ConfigDict(dict(
      embed_dim=embed_dim, depth=12, num_heads=heads, mlp_ratio=4.0,
      layers=(0, 2, 4, 5, 8, 11)))
  c.patch_embed = ml_collections.ConfigDict(dict(num_ch_outs=patch_outs,
                                                 num_ch_proj=patch_proj))
  c.combiner = ml_collections.ConfigDict(dict(
      embed_dim=embed_dim, depth=12, num_heads=heads, mlp_ratio=4.0,
      fuse_blocks=(2, 5, 8, 11), output_blocks=(2, 5, 8, 11),
      mono_refine=True, metric=True, spatial_radius=4, temporal_radius=1,
      # SA_m, MaskSA_m and CA_m over chunks of this many queries, one after the other (0: all
      # at once); the full model's CA logits [B*T, heads, L, T*L] are 1.1 GB at 640x480, T=4.
      query_chunk=0,
      # Prompt tokens also added to the CV stream after each fuser, masked (models/combiner.py:
      # "none" or the release's "additive"; params `prompt_fusers_{m}`; no key = "none").
      prompt_fusion="none"))
  # style: "paper" or "release" (models/prompt_encoder.py; no key = "paper").
  c.prompt_encoder = ml_collections.ConfigDict(dict(enabled=True,
                                                    stage_channels=(32, 64, 128, 256),
                                                    style="paper"))
  c.decoder = ml_collections.ConfigDict(dict(
      features=dpt_features, out_channels=dpt_out, prediction_scale=1.0, sky_heads=True,
      temporal=True, motion=True, temporal_heads=8,
      # Output/sky head upsampling (models/dpt.py): "mvsanywhere" (x2, x1, x1/2, x1/4) or the
      # release's x2 for all four heads (no key = "mvsanywhere").
      head_scales="mvsanywhere"))
  c.modality_dropout = ml_collections.ConfigDict(dict(metric=0.5, mono=0.5))
  # The release's output-space prompt refiner on s0 (models/prompt_refiner.py; params
  # `prompt_refiner`). Off for checkpoints made before it existed (no key = disabled).
  # `nearest_fill`: our extra nearest-prompt map (not in the release; no key = off).
  c.prompt_refiner = ml_collections.ConfigDict(dict(
      enabled=False, hidden=64, feature_proj=32, levels=7, max_residual=8.0,
      nearest_fill=False))
  return c


def _mvsanywhere_switches(c: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  c.cost_volume.pacv = False
  c.combiner.mono_refine = False
  c.combiner.metric = False
  c.prompt_encoder.enabled = False
  c.decoder.temporal = False
  c.decoder.motion = False
  c.transfer_source_prompts = False
  c.prompt_refiner.enabled = False
  c.modality_dropout.metric = 0.0
  c.modality_dropout.mono = 0.0
  return c


def _release_switches(c: ml_collections.ConfigDict, prompt_stages: tuple[int, ...],
                      refiner_hidden: int) -> ml_collections.ConfigDict:
  """The release's form and parts (RELEASE §4-§5) on a `_base` config."""
  c.form = "release"
  c.transfer_source_prompts = True
  c.cost_volume.pacv = False
  c.cost_volume.hints = True
  c.combiner.mono_refine = False
  c.combiner.metric = False
  c.combiner.prompt_fusion = "additive"
  c.prompt_encoder.enabled = True
  c.prompt_encoder.style = "release"
  c.prompt_encoder.stage_channels = prompt_stages
  c.decoder.temporal = True
  c.decoder.motion = False  # VDA's temporal modules, without our motion embedding
  c.decoder.temporal_heads = 8
  c.decoder.head_scales = "release"
  c.prompt_refiner.enabled = True
  c.prompt_refiner.hidden = refiner_hidden
  c.modality_dropout.metric = 0.0
  c.modality_dropout.mono = 0.0
  return c


def model_config(variant: str = "full", **overrides) -> ml_collections.ConfigDict:
  """The model config of a variant; keyword overrides replace top-level fields."""
  if variant == "full":
    c = _base(768, 12, 64, 128, (96, 192, 384, 768), (128, 256), (96, 192))
    c.combiner.query_chunk = 300
  elif variant == "mvsanywhere":
    c = _mvsanywhere_switches(_base(768, 12, 64, 128, (96, 192, 384, 768), (128, 256),
                                    (96, 192)))
  elif variant == "vectors":
    c = _mvsanywhere_switches(_base(40, 4, 32, 16, (16, 24, 32, 48), (24, 32), (16, 24)))
  elif variant == "vectors_drivemvs":
    c = _base(40, 4, 32, 16, (16, 24, 32, 48), (24, 32), (16, 24))
  elif variant == "tiny":
    c = _base(96, 4, 32, 32, (32, 48, 64, 96), (32, 48), (24, 32))
    c.prompt_encoder.stage_channels = (16, 32, 48, 64)
    c.combiner.spatial_radius = 2
  elif variant == "test":
    c = _base(32, 2, 16, 16, (16, 24, 32, 32), (16, 24), (16, 16))
    c.prompt_encoder.stage_channels = (8, 16, 16, 32)
    c.mono.depth = 6
    c.mono.layers = (0, 1, 2, 3, 4, 5)
    c.combiner.depth = 6
    c.combiner.fuse_blocks = (2, 3, 4, 5)
    c.combiner.output_blocks = (2, 3, 4, 5)
    c.combiner.spatial_radius = 2
    c.decoder.temporal_heads = 4
  elif variant == "release":
    c = _release_switches(_base(768, 12, 64, 128, (96, 192, 384, 768), (128, 256), (96, 192)),
                          (64, 128, 256, 512), 64)
  elif variant == "release_vectors":
    c = _release_switches(_base(40, 4, 32, 32, (16, 24, 32, 32), (24, 32), (16, 24)),
                          (16, 24, 32, 48), 32)
  elif variant == "release_tiny":
    c = _release_switches(_base(96, 4, 32, 32, (32, 48, 64, 96), (32, 48), (24, 32)),
                          (16, 32, 48, 64), 8)
  else:
    raise ValueError(f"unknown model variant {variant!r}; expected one of {VARIANTS}")
  c.update(overrides)
  return c
