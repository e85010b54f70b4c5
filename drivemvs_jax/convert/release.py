"""The DriveMVS release's weights (`Akina2001/DriveMVS`, RELEASE.md) -> our Flax params.

Small map functions, one per release module, each writing into a `common.KeyMapper`; the
vector files' `params/` hold one module's tensors without prefix (src_prefix ''), a release
checkpoint holds them under the module's attribute path (e.g. 'cost_volume.hint_mlp.',
'cost_volume_net.prompt_embed.'). Names and shapes: vectors README R.8. `convert_release`
assembles them (and the MVSAnywhere / ViT / DPT maps) into the whole release-form model.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from drivemvs_jax.convert import common
from drivemvs_jax.convert import mvsanywhere as convert_mvsa
from drivemvs_jax.convert import prompt_refiner as convert_refiner
from drivemvs_jax.convert import vit_dpt
from drivemvs_jax.models import temporal


def _join(*parts: str) -> str:
  return "/".join(p for p in parts if p)


# ------------------------------------------------------------------------------------------
# Cost volume: the prompt hint MLP (RELEASE §5.3).
# ------------------------------------------------------------------------------------------

HINT_MLP_PREFIX = "cost_volume.hint_mlp."


def map_hint_mlp(mapper: common.KeyMapper, src_prefix: str = HINT_MLP_PREFIX,
                 dst_prefix: str = "cost_volume") -> None:
  """`hint_mlp.net.{0,2,4}` (Linear 6->16->16->2) -> `hint_fc0`, `hint_fc1`, `hint_out` of
  `models.cost_volume.CostVolume(hints=True)`.

  Args:
    mapper: the KeyMapper to write into.
    src_prefix: source prefix up to and including 'hint_mlp.' ('cost_volume.hint_mlp.' in a
      release checkpoint, 'hint_mlp.' in the hint cost-volume vector file).
    dst_prefix: module path of the CostVolume ('' for a standalone CostVolume).
  """
  for src, dst in (("net.0", "hint_fc0"), ("net.2", "hint_fc1"), ("net.4", "hint_out")):
    mapper.linear(f"{src_prefix}{src}", _join(dst_prefix, dst))


# ------------------------------------------------------------------------------------------
# CV encoder: the prompt tokens `SparsePromptPatchEmbed` (RELEASE §5.4).
# ------------------------------------------------------------------------------------------

PROMPT_EMBED_PREFIX = "cost_volume_net.prompt_embed."
PROMPT_EMBED_NUM_STAGES = 3  # `stage1` / `stage2` lists after the stem


def map_prompt_embed(mapper: common.KeyMapper, src_prefix: str = PROMPT_EMBED_PREFIX,
                     dst_prefix: str = "prompt_embed") -> None:
  """`SparsePromptPatchEmbed` -> `models.prompt_encoder.PromptEncoder(style="release")`.

  The release's `stem.{0,1}` are our `stage0/{conv,norm}{0,1}`; its `stage1.{i}` and
  `stage2.{i}` (the two ConvGNReLU of stage i + 1) are our `stage{i+1}/{conv,norm}0` and
  `.../{conv,norm}1`. Convs have no bias; `proj` (1x1, bias) and `token_ln` keep their names.

  Args:
    mapper: the KeyMapper to write into.
    src_prefix: 'cost_volume_net.prompt_embed.' in a release checkpoint, '' in the prompt
      encoder vector file.
    dst_prefix: module path of the PromptEncoder ('' for a standalone encoder).
  """
  d = lambda *parts: _join(dst_prefix, *parts)
  sources = [(0, j, f"stem.{j}") for j in range(2)]
  for i in range(PROMPT_EMBED_NUM_STAGES):
    sources += [(i + 1, 0, f"stage1.{i}"), (i + 1, 1, f"stage2.{i}")]
  for stage, j, src in sources:
    mapper.conv(f"{src_prefix}{src}.conv", d(f"stage{stage}", f"conv{j}"), bias=False)
    mapper.norm(f"{src_prefix}{src}.norm", d(f"stage{stage}", f"norm{j}"))
  mapper.conv(f"{src_prefix}proj", d("proj"))
  mapper.norm(f"{src_prefix}token_ln", d("token_ln"))


# ------------------------------------------------------------------------------------------
# Temporal DPT head: Video-Depth-Anything's motion modules (RELEASE §5.6, REFERENCE §15.2).
#
# `models.temporal.TemporalLayer(use_motion=False)` at each of `dpt.DPTHead`'s four hook
# points. Sources: the release's `DPTHeadTemporal` (`depth_decoder.motion_modules.{0..3}.` in
# a checkpoint, `motion_modules.{i}.` in the temporal-DPT vector file, none in the
# motion-module vector file) and Video-Depth-Anything's checkpoints
# (`head.motion_modules.{0..3}.`; the release initialises its temporal head from
# `video_depth_anything_vitb.pth`). Names under `temporal_transformer.` -> ours: `norm`
# (GroupNorm), `proj_in`, `proj_out` keep their names; `transformer_blocks.0.norms.{m}` ->
# `attention_{m}/norm`; `transformer_blocks.0.attention_blocks.{m}.{to_q,to_k,to_v}` (no bias),
# `.to_out.0` -> `attention_{m}/{to_q,to_k,to_v,to_out}`; `transformer_blocks.0.ff_norm` ->
# `ff_norm`; `ff.net.0.proj` (GEGLU C -> 8C) -> `ff/proj`; `ff.net.2` -> `ff/out`. The constant
# buffer `attention_blocks.{m}.pos_encoder.pe` (1, max_len, C) is checked against the
# sinusoidal table TemporalLayer computes (`temporal.sinusoidal_frame_embedding`) and consumed.
# ------------------------------------------------------------------------------------------

NUM_MOTION_MODULES = 4
# Attention blocks of the one transformer block of each motion module (VDA / the release).
NUM_ATTENTION_BLOCKS = 2
# Key prefixes of the four motion modules: in a DriveMVS checkpoint, in VDA's checkpoints.
RELEASE_MOTION_PREFIX = "depth_decoder.motion_modules."
VDA_MOTION_PREFIX = "head.motion_modules."
# The buffer is float32 arithmetic in PyTorch (angles up to 31 rad): measured 8.3e-7 off ours.
FRAME_POSITION_ATOL = 1e-5


def _check_frame_positions(pe: np.ndarray, key: str) -> None:
  """`pos_encoder.pe` must be VDA's sinusoidal table, which TemporalLayer recomputes."""
  if pe.ndim != 3 or pe.shape[0] != 1 or pe.shape[1] < temporal.TEMPORAL_MAX_LEN:
    raise ValueError(f"'{key}': expected the (1, {temporal.TEMPORAL_MAX_LEN}, C) sinusoidal "
                     f"frame-position buffer, found shape {pe.shape}.")
  want = temporal.sinusoidal_frame_embedding(pe.shape[1], pe.shape[2])
  err = float(np.max(np.abs(pe[0] - want)))
  if err > FRAME_POSITION_ATOL:
    raise ValueError(f"'{key}': the frame-position buffer differs from the sinusoidal 'ape' "
                     f"table by {err:.3g} (> {FRAME_POSITION_ATOL:g}); other position "
                     "encodings (e.g. 'rope') are not supported.")


def map_motion_module(mapper: common.KeyMapper, src_prefix: str = "", dst: str = "", *,
                      zero_proj_out: bool = False) -> None:
  """One VDA `TemporalModule` (keys `{src_prefix}temporal_transformer.*`) -> the
  `TemporalLayer(use_motion=False)` at module path `dst`.

  zero_proj_out: write zeros for `proj_out` instead of the checkpoint's (the source tensors
  are marked skipped), as the release does after loading VDA's weights (RELEASE §5.6): the
  module then starts as the identity with VDA's attention weights.
  """
  t = f"{src_prefix}temporal_transformer."
  blk = f"{t}transformer_blocks.0."
  mapper.norm(f"{t}norm", _join(dst, "norm"))
  mapper.linear(f"{t}proj_in", _join(dst, "proj_in"))
  for m in range(NUM_ATTENTION_BLOCKS):
    att, att_dst = f"{blk}attention_blocks.{m}.", _join(dst, f"attention_{m}")
    mapper.norm(f"{blk}norms.{m}", _join(att_dst, "norm"))
    for name in ("to_q", "to_k", "to_v"):
      mapper.linear(f"{att}{name}", _join(att_dst, name), bias=False)
    mapper.linear(f"{att}to_out.0", _join(att_dst, "to_out"))
    pe_key = f"{att}pos_encoder.pe"
    _check_frame_positions(mapper.get(pe_key), pe_key)
  mapper.norm(f"{blk}ff_norm", _join(dst, "ff_norm"))
  mapper.linear(f"{blk}ff.net.0.proj", _join(dst, "ff", "proj"))
  mapper.linear(f"{blk}ff.net.2", _join(dst, "ff", "out"))
  if zero_proj_out:
    weight = mapper.get(f"{t}proj_out.weight")
    out_dst = ("params",) + tuple(_join(dst, "proj_out").split("/"))
    mapper.set(out_dst + ("kernel",), np.zeros_like(common.linear_kernel(weight)),
               source=f"{t}proj_out.weight (zeroed)")
    mapper.set(out_dst + ("bias",), np.zeros_like(mapper.get(f"{t}proj_out.bias")),
               source=f"{t}proj_out.bias (zeroed)")
  else:
    mapper.linear(f"{t}proj_out", _join(dst, "proj_out"))


def map_motion_modules(mapper: common.KeyMapper, src_prefix: str = RELEASE_MOTION_PREFIX,
                       dst: str = "decoder", *, zero_proj_out: bool = False) -> None:
  """The four motion modules `{src_prefix}{i}.temporal_transformer.*` -> `dst/temporal_{i}`
  (i = 0: layer_3, 1: layer_4, 2: path_4, 3: path_3, as `dpt.DPTHead` places them).

  src_prefix: RELEASE_MOTION_PREFIX (a DriveMVS checkpoint), VDA_MOTION_PREFIX (a
  Video-Depth-Anything checkpoint) or 'motion_modules.' (the temporal-DPT vector file).
  """
  for i in range(NUM_MOTION_MODULES):
    map_motion_module(mapper, f"{src_prefix}{i}.", _join(dst, f"temporal_{i}"),
                      zero_proj_out=zero_proj_out)


def map_temporal_dpt_head(mapper: common.KeyMapper, src_prefix: str = "depth_decoder.",
                          dst: str = "decoder") -> None:
  """The release's `DPTHeadTemporal` (`{src_prefix}{projects, resize_layers, scratch,
  output_convs, sky_convs, motion_modules}.*`) -> `dpt.DPTHead(temporal_layer=
  TemporalLayer(use_motion=False), head_scales="release")` at `dst`."""
  vit_dpt.map_dpt_head(mapper, src_prefix, dst)
  map_motion_modules(mapper, f"{src_prefix}motion_modules.", dst)


def convert_motion_module(state_dict: Mapping[str, np.ndarray], *, prefix: str = "",
                          template: Mapping[str, Any] | None = None
                          ) -> tuple[dict[str, Any], common.ConversionReport]:
  """One TemporalModule's state dict (keys `{prefix}temporal_transformer.*`) -> the variables
  `{"params": ...}` of a `TemporalLayer(use_motion=False)`."""
  mapper = common.KeyMapper(state_dict, template=template,
                            source_name=f"motion module ('{prefix}')")
  map_motion_module(mapper, prefix)
  return mapper.finish(prefix=prefix, strict_unused=True)


def convert_temporal_dpt_head(state_dict: Mapping[str, np.ndarray], *, prefix: str = "",
                              template: Mapping[str, Any] | None = None
                              ) -> tuple[dict[str, Any], common.ConversionReport]:
  """The release's DPTHeadTemporal (keys under `prefix`: '' in the vector file,
  'depth_decoder.' in a DriveMVS checkpoint) -> the variables `{"params": ...}` of the
  release-form `dpt.DPTHead`. refinenet4's never-run resConfUnit1 is skipped."""
  mapper = common.KeyMapper(state_dict, template=template,
                            source_name=f"temporal DPT head ('{prefix}')")
  map_temporal_dpt_head(mapper, prefix, "")
  return mapper.finish(prefix=prefix, strict_unused=True)


def vda_temporal_pattern(dst: str = "decoder") -> str:
  """Regex (full match) of the variables under the temporal layers `dst/temporal_{i}`."""
  return re.escape(_join("params", dst, "temporal_")) + r"\d/.*"


def vda_motion_pattern(dst: str = "decoder") -> str:
  """Regex of the temporal layers' motion embeddings (paper form), which VDA does not have."""
  return re.escape(_join("params", dst, "temporal_")) + r"\d/motion/.*"


def convert_vda_motion_modules(state_dict: Mapping[str, np.ndarray], *,
                               template: Mapping[str, Any], dst: str = "decoder",
                               zero_proj_out: bool = True
                               ) -> tuple[dict[str, Any], common.ConversionReport]:
  """The release's temporal initialisation from a Video-Depth-Anything checkpoint.

  Takes `head.motion_modules.{0..3}.temporal_transformer.*` into `dst/temporal_{i}` of
  `template` (initialised variables of the model, or of the decoder with dst=''), and with
  `zero_proj_out` (the release's `load_temporal_weights`) zeroes `proj_out` again. Every other
  leaf keeps the template's value (report.missing), the paper form's motion embedding
  (`temporal_{i}/motion`, `TemporalLayer(use_motion=True)`; VDA has none) included; every
  other VDA key is skipped.
  """
  mapper = common.KeyMapper(state_dict, template=template,
                            source_name="Video-Depth-Anything checkpoint")
  map_motion_modules(mapper, VDA_MOTION_PREFIX, dst, zero_proj_out=zero_proj_out)
  mapper.skip(f"(?!{re.escape(VDA_MOTION_PREFIX)}).*")
  return mapper.finish(allow_missing=[f"(?!{vda_temporal_pattern(dst)}).*",
                                      vda_motion_pattern(dst)], strict_unused=True)


# ------------------------------------------------------------------------------------------
# CV encoder: the additive prompt-token fusers (RELEASE §5.5).
# ------------------------------------------------------------------------------------------

PROMPT_FUSERS_PREFIX = "cost_volume_net.prompt_feat_fusers."
NUM_PROMPT_FUSERS = 4  # one per fuse block (2, 5, 8, 11)


def map_prompt_fusers(mapper: common.KeyMapper, src_prefix: str = PROMPT_FUSERS_PREFIX,
                      dst_prefix: str = "combiner", num_fusers: int = NUM_PROMPT_FUSERS
                      ) -> None:
  """`prompt_feat_fusers.{m}.{0,2}` (Linear C->C, GELU, Linear C->C) -> `prompt_fusers_{m}/
  {fc1,fc2}` of `models.combiner.TripleCuesCombiner(prompt_fusion="additive")`.

  Args:
    mapper: the KeyMapper to write into.
    src_prefix: 'cost_volume_net.prompt_feat_fusers.' in a release checkpoint,
      'prompt_feat_fusers.' in the CV-encoder vector file.
    dst_prefix: module path of the combiner ('' for a standalone combiner).
    num_fusers: fuse points.
  """
  for m in range(num_fusers):
    mapper.linear(f"{src_prefix}{m}.0", _join(dst_prefix, f"prompt_fusers_{m}", "fc1"))
    mapper.linear(f"{src_prefix}{m}.2", _join(dst_prefix, f"prompt_fusers_{m}", "fc2"))


# ------------------------------------------------------------------------------------------
# The whole release `DepthModel` (vectors README R.8) -> the release form's DriveMVS tree.
# ------------------------------------------------------------------------------------------

# Where the release keeps each of our top-level modules.
RELEASE_SOURCES = {
    "matching_encoder": "matching_model.",
    "cost_volume": "cost_volume.",
    "mono_encoder": "encoder.model.",
    "patch_embed": "cost_volume_net.patch_embed.",
    "combiner": "cost_volume_net.",
    "prompt_encoder": PROMPT_EMBED_PREFIX,
    "decoder": "depth_decoder.",
    "prompt_refiner": convert_refiner.RELEASE_PREFIX,
}
# Training-loss pixel grids (`compute_normals.*`, `mv_depth_loss.*`) and BatchNorm counters:
# in a release checkpoint, not part of the network.
RELEASE_LOSS_BUFFERS = (r"mv_depth_loss\..*", r"compute_normals\..*", r".*num_batches_tracked")


def convert_release(state_dict: Mapping[str, np.ndarray], *,
                    template: Mapping[str, Any] | None = None
                    ) -> tuple[dict[str, Any], common.ConversionReport]:
  """A DriveMVS release `DepthModel` state dict -> the variables {params, batch_stats} of the
  release form (`variants.model_config("release" | "release_vectors" | ...)`).

  Key map (vectors README R.8): `matching_model.*` -> matching_encoder; `cost_volume.mlp.*`
  and `cost_volume.hint_mlp.*` -> cost_volume (the buffers `linear_ramp_1d11`,
  `backprojector.pix_coords_13N` and `projector.eps` are checked against what this port
  computes, then dropped); `encoder.model.*` -> mono_encoder/vit;
  `cost_volume_net.patch_embed.*` -> patch_embed; `cost_volume_net.{model, cv_feat_fusers,
  prompt_feat_fusers}.*` -> combiner (the CV ViT's unused `patch_embed`, `norm`,
  `mask_token` skipped); `cost_volume_net.prompt_embed.*` -> prompt_encoder;
  `depth_decoder.*` with its `motion_modules` -> decoder (each `pos_encoder.pe` checked
  against the sinusoidal table our temporal layers compute, refinenet4's never-run
  `resConfUnit1` skipped); `prompt_refiner.*` -> prompt_refiner. The loss helpers
  (`RELEASE_LOSS_BUFFERS`) are skipped on purpose. The release's optional pathways (hint
  MLP, prompt tokens, refiner, motion modules) are converted when the checkpoint has them;
  the model config must have the same ones (a template leaf without a source, or a source
  the model lacks, raises naming it).

  Args:
    state_dict: flat PyTorch names -> arrays (`common.load_state_dict` unwraps a Lightning
      checkpoint's `state_dict`).
    template: release-form DriveMVS variables (or their shapes,
      `convert.__main__.template_variables(config, real=())`); every tensor is shape-checked
      against it and every leaf must be written; the result has its layout of transformer
      blocks (per block, or stacked with `scan_blocks`). None: the converted tensors as they
      are, per block.

  Returns:
    (variables, report); `report.unused` names source tensors that were not consumed.
  """
  tmpl = None
  if template is not None:
    if "params" not in template:
      raise KeyError(f"template must be a variables dict with 'params' (and 'batch_stats'); "
                     f"found top-level keys {sorted(template)}")
    tmpl = {k: v for k, v in template.items() if k in ("params", "batch_stats")}
  tmpl, layout = vit_dpt.per_block_template(tmpl)
  mapper = common.KeyMapper(state_dict, template=tmpl,
                            source_name="DriveMVS release checkpoint")
  has = lambda prefix: bool(mapper.keys(prefix))
  src = RELEASE_SOURCES
  convert_mvsa.map_matching_encoder(mapper, src["matching_encoder"], "matching_encoder")
  convert_mvsa.map_cost_volume(mapper, src["cost_volume"], "cost_volume")
  if has(HINT_MLP_PREFIX):
    map_hint_mlp(mapper, HINT_MLP_PREFIX, "cost_volume")
  depth_of = lambda prefix: vit_dpt.dinov2_arch(state_dict, prefix)["depth"]
  vit_dpt.map_dinov2(mapper, src["mono_encoder"], "mono_encoder/vit",
                     depth_of(src["mono_encoder"]))
  vit_dpt.map_cv_patch_embed(mapper, src["patch_embed"], "patch_embed")
  fusers = [k for k in mapper.keys(f"{src['combiner']}cv_feat_fusers.")
            if k.endswith(".0.weight")]
  vit_dpt.map_cv_vit(mapper, src["combiner"], "combiner", depth_of(f"{src['combiner']}model."),
                     num_fusers=len(fusers))
  if has(PROMPT_FUSERS_PREFIX):
    map_prompt_fusers(mapper, PROMPT_FUSERS_PREFIX, "combiner")
  if has(src["prompt_encoder"]):
    map_prompt_embed(mapper, src["prompt_encoder"], "prompt_encoder")
  if has(RELEASE_MOTION_PREFIX):
    map_temporal_dpt_head(mapper, src["decoder"], "decoder")
  else:  # the release's plain `dpt` decoder (configs/drivemvs/mvsanywhere_baseline.yaml)
    vit_dpt.map_dpt_head(mapper, src["decoder"], "decoder")
  if has(src["prompt_refiner"]):
    convert_refiner.map_prompt_refiner(mapper, src["prompt_refiner"], "prompt_refiner")
  variables, report = mapper.finish(allow_unused=RELEASE_LOSS_BUFFERS)
  return vit_dpt.apply_block_layout(variables, layout), report
