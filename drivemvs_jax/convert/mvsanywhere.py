"""Converters from MVSAnywhere (and torchvision / antialiased-cnns ResNet-18) PyTorch weights.

Covered here: the matching encoder (`models.matching_encoder.MatchingEncoder`) and the cost
volume MLP (`models.cost_volume.CostVolume`); and, composing these with `convert/vit_dpt.py`,
the whole-model converters onto the DriveMVS parameter tree: a full MVSAnywhere checkpoint
(`convert_mvsanywhere_checkpoint`) and the partial initialisations from Depth-Anything-V2,
DINOv2 and ResNet-18 checkpoints (`convert_depth_anything_v2`, `convert_dinov2`,
`convert_resnet18`).

Source key names (REFERENCE §2, §4.3, §14; vectors README §5):
* MVSAnywhere matching encoder, `matching_model.` in a full checkpoint, top level in the vector
  set: `net.0` conv1, `net.1` bn1, `net.3.1.filt` BlurPool buffer, `net.4.{0,1}.{conv1,bn1,
  conv2,bn2}`, `net.5` 1x1 head conv, `net.8` 3x3 head conv.
* torchvision / antialiased-cnns ResNet-18: `conv1`, `bn1`, `maxpool.1.filt` (antialiased
  only), `layer1.{0,1}.*` (the same layers as `net.0`, `net.1`, `net.3.1`, `net.4`); layer2-4
  and fc are not used. The 16-channel head has no counterpart and keeps its initial values.
* Cost volume, `cost_volume.` in a full checkpoint: `mlp.net.{0,2,4}` Linear 46->32->32->2 and
  the constant buffers `linear_ramp_1d11`, `backprojector.pix_coords_13N`, `projector.eps`
  (checked against the values this port computes, then skipped).

Every function returning `(variables, report)` raises on missing or mis-shaped tensors (see
`convert.common.KeyMapper`); `report.unused` lists source tensors that were not consumed.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from drivemvs_jax.convert import common
from drivemvs_jax.convert import vit_dpt
from drivemvs_jax.geometry import depth_bins
from drivemvs_jax.models import matching_encoder as me

Variables = dict[str, Any]

MATCHING_PREFIX = "matching_model."
COST_VOLUME_PREFIX = "cost_volume."


def _join(*parts: str) -> str:
  return "/".join(p for p in parts if p)


def _check_blur_filter(filt: np.ndarray, key: str) -> None:
  """The BlurPool buffer must be the fixed binomial filter this port hard-codes."""
  want = me.blur_filter_4x4()
  if filt.ndim != 4 or filt.shape[1:] != (1, 4, 4) or not np.allclose(
      filt, want[None, None], atol=1e-7):
    raise ValueError(f"'{key}': expected the 4x4 binomial BlurPool filter "
                     f"outer([1,3,3,1],[1,3,3,1])/64 of shape (C, 1, 4, 4), found shape "
                     f"{filt.shape}; a different anti-aliasing filter is not supported.")


def map_matching_encoder(mapper: common.KeyMapper, src_prefix: str = "",
                         dst_prefix: str = "", key_style: str = "mvsanywhere") -> None:
  """Maps matching-encoder tensors into `mapper`.

  Args:
    mapper: the KeyMapper to write into.
    src_prefix: source key prefix, e.g. 'matching_model.' for a full MVSAnywhere checkpoint.
    dst_prefix: module path of the MatchingEncoder in the target tree ('' at the top).
    key_style: 'mvsanywhere' (`net.<i>` names, head included) or 'resnet' (torchvision /
      antialiased-cnns ResNet-18 names; the head is not converted).
  """
  if key_style == "mvsanywhere":
    names = {"conv1": "net.0", "bn1": "net.1", "layer1_0": "net.4.0", "layer1_1": "net.4.1",
             "filt": "net.3.1.filt"}
  elif key_style == "resnet":
    names = {"conv1": "conv1", "bn1": "bn1", "layer1_0": "layer1.0", "layer1_1": "layer1.1",
             "filt": "maxpool.1.filt"}
  else:
    raise ValueError(f"key_style must be 'mvsanywhere' or 'resnet', found {key_style!r}.")
  s = lambda name: src_prefix + names[name]
  d = lambda *parts: _join(dst_prefix, *parts)
  mapper.conv(s("conv1"), d("conv1"), bias=False)
  mapper.batch_norm(s("bn1"), d("bn1"))
  filt_key = s("filt")
  if mapper.has(filt_key):
    _check_blur_filter(mapper.get(filt_key), filt_key)
  elif key_style == "mvsanywhere":
    mapper.get(filt_key)  # raises a KeyError naming it
  for block in ("layer1_0", "layer1_1"):
    for conv, bn in (("conv1", "bn1"), ("conv2", "bn2")):
      mapper.conv(f"{s(block)}.{conv}", d(block, conv), bias=False)
      mapper.batch_norm(f"{s(block)}.{bn}", d(block, bn))
  if key_style == "mvsanywhere":
    mapper.conv(src_prefix + "net.5", d("head_conv1x1"))
    mapper.conv(src_prefix + "net.8", d("head_conv3x3"))


def map_cost_volume(mapper: common.KeyMapper, src_prefix: str = "",
                    dst_prefix: str = "") -> None:
  """Maps MVSAnywhere's cost-volume MLP (and checks its constant buffers).

  `mlp.net.0` -> rel_fc0, `mlp.net.2` -> rel_fc1, `mlp.net.4` -> fusion_rel. The PACV's
  `abs_fc*` and `fusion_abs` have no source and keep their initial values (fusion_abs = 0).
  """
  d = lambda *parts: _join(dst_prefix, *parts)
  mapper.linear(f"{src_prefix}mlp.net.0", d("rel_fc0"))
  mapper.linear(f"{src_prefix}mlp.net.2", d("rel_fc1"))
  mapper.linear(f"{src_prefix}mlp.net.4", d("fusion_rel"))
  ramp_key = f"{src_prefix}linear_ramp_1d11"
  if mapper.has(ramp_key):
    ramp = mapper.get(ramp_key).reshape(-1)
    # Within 1e-6: torch's vectorised linspace can differ from ours by an ulp.
    if not np.allclose(ramp, depth_bins.linear_ramp(ramp.size), rtol=0, atol=1e-6):
      raise ValueError(f"'{ramp_key}': expected torch.linspace(0, 1, {ramp.size}) in float32, "
                       f"found {ramp[:4]}...")
  pix_key = f"{src_prefix}backprojector.pix_coords_13N"
  if mapper.has(pix_key):
    pix = mapper.get(pix_key)
    if pix.ndim != 3 or pix.shape[:2] != (1, 3) or not np.allclose(pix[0, 2], 1.0) or not (
        np.allclose(np.min(pix[0, :2], axis=1), 0.5)):
      raise ValueError(f"'{pix_key}': expected the (1, 3, h*w) pixel-centre grid "
                       f"(x + 0.5, y + 0.5, 1), found shape {pix.shape}.")
  eps_key = f"{src_prefix}projector.eps"
  if mapper.has(eps_key):
    eps = float(np.asarray(mapper.get(eps_key)).reshape(-1)[0])
    if not np.isclose(eps, 1e-8, rtol=1e-6, atol=0):
      raise ValueError(f"'{eps_key}': expected the projection guard 1e-8, found {eps}.")


_PACV_ONLY = r"params/(.*/)?(abs_fc\d+|fusion_abs|hint_fc\d+|hint_out)/.*"


def convert_matching_encoder(state_dict: Mapping[str, np.ndarray], *, prefix: str = "",
                             template: Variables | None = None, key_style: str = "mvsanywhere",
                             source_name: str = "matching encoder weights"
                             ) -> tuple[Variables, common.ConversionReport]:
  """PyTorch matching-encoder weights -> MatchingEncoder variables {params, batch_stats}.

  Args:
    state_dict: flat PyTorch names -> arrays (`common.load_state_dict`).
    prefix: e.g. 'matching_model.' for a full MVSAnywhere checkpoint.
    template: `MatchingEncoder().init(...)` variables (or `jax.eval_shape` of it) for shape
      checks; with key_style='resnet' it must hold real values (the head is kept from it).
    key_style: 'mvsanywhere' or 'resnet' (torchvision / antialiased-cnns ResNet-18).
  """
  mapper = common.KeyMapper(state_dict, template=template, source_name=source_name)
  map_matching_encoder(mapper, prefix, "", key_style)
  allow_missing = (r"params/head_conv(1x1|3x3)/.*",) if key_style == "resnet" else ()
  allow_unused = ((re.escape(prefix) + r"(layer[234]|fc)\..*",
                   re.escape(prefix) + r".*num_batches_tracked")
                  if key_style == "resnet" else ())
  return mapper.finish(prefix=prefix, allow_missing=allow_missing, allow_unused=allow_unused)


def convert_cost_volume(state_dict: Mapping[str, np.ndarray], *, prefix: str = "",
                        template: Variables | None = None,
                        source_name: str = "cost volume weights"
                        ) -> tuple[Variables, common.ConversionReport]:
  """MVSAnywhere cost-volume weights -> CostVolume variables {params}.

  With a PACV model pass its initialised variables as `template`: the absolute branch then
  keeps its initial values (fusion_abs zero), so the converted model computes MVSAnywhere's
  volume exactly.
  """
  mapper = common.KeyMapper(state_dict, template=template, source_name=source_name)
  map_cost_volume(mapper, prefix, "")
  return mapper.finish(prefix=prefix, allow_missing=(_PACV_ONLY,))



# ------------------------------------------------------------------------------------------
# Whole-model converters onto the DriveMVS parameter tree.
# ------------------------------------------------------------------------------------------

# DriveMVS top-level modules (models/drivemvs.py) and where MVSAnywhere keeps them.
MVSA_SOURCES = {
    "matching_encoder": "matching_model.",
    "cost_volume": "cost_volume.",
    "mono_encoder": "encoder.model.",
    "patch_embed": "cost_volume_net.patch_embed.",
    "combiner": "cost_volume_net.",
    "decoder": "depth_decoder.",
}
# Parameters DriveMVS adds to MVSAnywhere (zero-initialised output projections and their
# inputs); a converted MVSAnywhere checkpoint leaves them at the template's values.
PAPER_NEW_BRANCHES = (
    r"params/prompt_encoder/.*",
    r"params/cost_volume/(abs_fc\d+|fusion_abs)/.*",
    r"params/combiner/(mono_sa|metric_sa|metric_ca)_\d+/.*",
    r"params/decoder/temporal_\d+/.*",
)
# What the release form (`model.form="release"`) adds besides the prompt encoder and the
# temporal layers: the cost volume's prompt hint MLP (`hint_out` zero), the CV ViT's additive
# prompt fusers (`fc2` zero) and the output-space prompt refiner (head conv kernel zero; its
# bias is the release's blend prior, so with prompts the refiner moves s0 towards them at
# init, and without prompts it is the identity).
RELEASE_NEW_BRANCHES = (
    r"params/cost_volume/(hint_fc\d+|hint_out)/.*",
    r"params/combiner/prompt_fusers_\d+/.*",
    r"params/prompt_refiner/.*",
)
NEW_BRANCHES = PAPER_NEW_BRANCHES + RELEASE_NEW_BRANCHES
# Constant buffers of the MVSAnywhere training losses (not part of the network).
_MVSA_LOSS_BUFFERS = (r"mv_depth_loss\..*", r"compute_normals\..*", r".*num_batches_tracked")


@dataclasses.dataclass
class ModelConversionReport(common.ConversionReport):
  """A `ConversionReport` for a whole DriveMVS tree.

  `new`: template leaves without a source in the checkpoint that belong to DriveMVS's own
  branches (kept at their, zero-initialised, template values); `kept`: other template
  leaves left unchanged on purpose (partial conversions: everything outside the replaced
  parts). `missing` is `new + kept`.
  """
  new: list[str] = dataclasses.field(default_factory=list)
  kept: list[str] = dataclasses.field(default_factory=list)

  def __str__(self) -> str:
    lines = [f"converted {len(self.used)} tensors, skipped {len(self.skipped)} on purpose"]
    if self.unused:
      lines.append(f"{len(self.unused)} source tensors unused: " + ", ".join(self.unused))
    if self.new:
      tops = sorted({"/".join(p.split("/")[1:3]) for p in self.new})
      lines.append(f"{len(self.new)} new DriveMVS leaves kept at init: " + ", ".join(tops))
    if self.kept:
      tops = sorted({p.split("/")[1] for p in self.kept})
      lines.append(f"{len(self.kept)} leaves kept from the template in: " + ", ".join(tops))
    return "\n".join(lines)


def _template_tree(template: Mapping[str, Any] | None) -> dict[str, Any] | None:
  """Unboxed {params, batch_stats} of a DriveMVS template (arrays or ShapeDtypeStructs)."""
  if template is None:
    return None
  template = dict(template)
  if "params" not in template:
    raise KeyError(f"template must be a variables dict with 'params' (and 'batch_stats'); "
                   f"found top-level keys {sorted(template)}")
  return {k: v for k, v in template.items() if k in ("params", "batch_stats")}


def _finish(mapper: common.KeyMapper, template: Mapping[str, Any] | None, *,
            new_patterns: tuple[str, ...] = (), keep_patterns: tuple[str, ...] = (),
            allow_unused: tuple[str, ...] = ()) -> tuple[Variables, ModelConversionReport]:
  variables, report = mapper.finish(allow_missing=new_patterns + keep_patterns,
                                    allow_unused=allow_unused)
  new_rx = [re.compile(p) for p in new_patterns]
  new = [p for p in report.missing if any(rx.fullmatch(p) for rx in new_rx)]
  kept = [p for p in report.missing if p not in set(new)]
  del template
  return variables, ModelConversionReport(used=report.used, unused=report.unused,
                                          skipped=report.skipped, missing=report.missing,
                                          new=new, kept=kept)


def _num_blocks(state_dict: Mapping[str, np.ndarray], prefix: str) -> int:
  rx = re.compile(re.escape(prefix) + r"blocks\.(\d+)\.")
  found = [int(m.group(1)) for k in state_dict if (m := rx.match(k))]
  if not found:
    raise KeyError(f"no '{prefix}blocks.<i>.*' tensors: not a DINOv2 ViT under '{prefix}'")
  return 1 + max(found)


def _num_fusers(state_dict: Mapping[str, np.ndarray], prefix: str) -> int:
  rx = re.compile(re.escape(prefix) + r"cv_feat_fusers\.(\d+)\.0\.weight")
  return len([k for k in state_dict if rx.fullmatch(k)])


def convert_mvsanywhere_checkpoint(state_dict: Mapping[str, np.ndarray], *,
                                   template: Mapping[str, Any] | None = None
                                   ) -> tuple[Variables, ModelConversionReport]:
  """A whole MVSAnywhere `DepthModel` state dict -> DriveMVS variables {params, batch_stats}.

  Key map (REFERENCE §14, vectors README §5): `matching_model.*` -> matching_encoder,
  `cost_volume.mlp.*` -> cost_volume (buffers `linear_ramp_1d11`, `backprojector.pix_coords_13N`,
  `projector.eps` checked, then skipped), `encoder.model.*` -> mono_encoder/vit,
  `cost_volume_net.patch_embed.*` -> patch_embed, `cost_volume_net.{model,cv_feat_fusers}.*`
  -> combiner (its unused `patch_embed`, `norm`, `mask_token` skipped), `depth_decoder.*` ->
  decoder. The loss helpers `mv_depth_loss.*`, `compute_normals.*` and every
  `num_batches_tracked` are skipped on purpose.

  Args:
    state_dict: flat PyTorch names -> arrays (`common.load_state_dict` unwraps Lightning's
      `state_dict`).
    template: DriveMVS variables (`drivemvs.init_variables`) of either form; every converted
      tensor is shape-checked against it. Its leaves for DriveMVS's own branches
      (`NEW_BRANCHES`: prompt encoder, temporal layers; in the paper form the PACV absolute
      branch and the TCC refinements, in the release form (`model.form="release"`) the prompt
      hint MLP, the additive prompt fusers and the prompt refiner) have no source and are
      kept (zero-initialised output projections; every one of them is listed in
      `report.new`); any other template leaf without a source raises. A template in the
      scanned block layout (`scan_blocks=True`) gets its result in that layout. Without a
      template the result holds exactly the converted tensors (enough for the `mvsanywhere` /
      `vectors` variants).

  Returns:
    (variables, report); `report.unused` names source tensors that were not consumed.

  Raises:
    KeyError / ValueError naming the tensor: missing tensors, shape mismatches.
  """
  tmpl, layout = vit_dpt.per_block_template(_template_tree(template))
  mapper = common.KeyMapper(state_dict, template=tmpl, source_name="MVSAnywhere checkpoint")
  map_matching_encoder(mapper, MVSA_SOURCES["matching_encoder"], "matching_encoder")
  map_cost_volume(mapper, MVSA_SOURCES["cost_volume"], "cost_volume")
  mono_depth = _num_blocks(state_dict, "encoder.model.")
  vit_dpt.map_dinov2(mapper, "encoder.model.", "mono_encoder/vit", mono_depth)
  vit_dpt.map_cv_patch_embed(mapper, MVSA_SOURCES["patch_embed"], "patch_embed")
  cv_depth = _num_blocks(state_dict, "cost_volume_net.model.")
  vit_dpt.map_cv_vit(mapper, "cost_volume_net.", "combiner", cv_depth,
                     num_fusers=_num_fusers(state_dict, "cost_volume_net."))
  vit_dpt.map_dpt_head(mapper, MVSA_SOURCES["decoder"], "decoder")
  variables, report = _finish(mapper, tmpl,
                              new_patterns=NEW_BRANCHES if tmpl is not None else (),
                              allow_unused=_MVSA_LOSS_BUFFERS)
  return vit_dpt.apply_block_layout(variables, layout), report


def _require_template(template: Mapping[str, Any] | None, what: str) -> dict[str, Any]:
  tmpl = _template_tree(template)
  if tmpl is None:
    raise ValueError(f"converting {what} is a partial initialisation: pass the DriveMVS "
                     "variables to fill in as `template`")
  return tmpl


def _others(tmpl: Mapping[str, Any], replaced: tuple[str, ...]) -> tuple[str, ...]:
  """Regexes for every template top-level module not in `replaced` (kept as they are)."""
  tops = sorted({name for coll in tmpl.values() for name in coll})
  return tuple(rf"(params|batch_stats)/{re.escape(t)}/.*" for t in tops if t not in replaced)


def convert_depth_anything_v2(state_dict: Mapping[str, np.ndarray], *,
                              template: Mapping[str, Any], decoder: bool = True
                              ) -> tuple[Variables, ModelConversionReport]:
  """Depth-Anything-V2 (`pretrained.*`, `depth_head.*`; ViT-S/B/L) into a DriveMVS template.

  `pretrained.*` -> mono_encoder/vit (all blocks, final norm, patch embed); with `decoder`,
  `depth_head.{projects, resize_layers, scratch.layer*_rn, scratch.refinenet*}` -> decoder
  (DA-V2's own `scratch.output_conv*` head is a different one and is skipped; MVSAnywhere's
  depth and sky heads and the temporal layers keep the template's values). Everything else
  keeps the template's values. Shapes must match the template's config (e.g. ViT-L weights
  need a ViT-L mono encoder).
  """
  tmpl = _require_template(template, "Depth-Anything-V2 weights")
  mapper = common.KeyMapper(state_dict, template=tmpl, source_name="Depth-Anything-V2")
  depth = _num_blocks(state_dict, "pretrained.")
  vit_dpt.map_dinov2(mapper, "pretrained.", "mono_encoder/vit", depth)
  replaced = ("mono_encoder",)
  keep = ()
  if decoder:
    vit_dpt.map_dpt_head(mapper, "depth_head.", "decoder", output_heads=False, sky_heads=False)
    replaced += ("decoder",)
    keep = (r"params/decoder/(output_convs|sky_convs)_\d+/.*",)
  else:
    mapper.skip(r"depth_head\..*")
  return _finish(mapper, tmpl, new_patterns=NEW_BRANCHES, keep_patterns=keep + _others(
      tmpl, replaced))


def convert_dinov2(state_dict: Mapping[str, np.ndarray], *, template: Mapping[str, Any],
                   targets: tuple[str, ...] = ("mono_encoder", "combiner"), prefix: str = ""
                   ) -> tuple[Variables, ModelConversionReport]:
  """A DINOv2 hub checkpoint (keys without prefix) into a DriveMVS template.

  Args:
    state_dict: `dinov2_vit{s,b,l}14_pretrain.pth` weights (`cls_token`, `pos_embed`,
      `patch_embed.proj.*`, `blocks.{i}.*`, `norm.*`, `mask_token`).
    template: DriveMVS variables to fill in.
    targets: 'mono_encoder' (the whole ViT) and/or 'combiner' (cls token, pos embed and the
      blocks; the combiner has no patch embed and no final norm). The combiner's fusers and
      refinement branches keep the template's values.
    prefix: key prefix of the ViT in `state_dict` ('' for hub files).
  """
  tmpl = _require_template(template, "DINOv2 weights")
  bad = [t for t in targets if t not in ("mono_encoder", "combiner")]
  if bad or not targets:
    raise ValueError(f"targets must be a non-empty subset of ('mono_encoder', 'combiner'), "
                     f"found {targets}")
  mapper = common.KeyMapper(state_dict, template=tmpl, source_name="DINOv2 checkpoint")
  depth = _num_blocks(state_dict, prefix)
  keep: tuple[str, ...] = ()
  if "mono_encoder" in targets:
    vit_dpt.map_dinov2(mapper, prefix, "mono_encoder/vit", depth)
  if "combiner" in targets:
    # A second KeyMapper pass over the same tensors: the mapper marks them used once.
    vit_dpt.map_dinov2(mapper, prefix, "combiner", depth, patch_embed=False, final_norm=False)
    keep = (r"params/combiner/fusers_\d+/.*",)
  return _finish(mapper, tmpl, new_patterns=NEW_BRANCHES,
                 keep_patterns=keep + _others(tmpl, targets))


def convert_resnet18(state_dict: Mapping[str, np.ndarray], *, template: Mapping[str, Any]
                     ) -> tuple[Variables, ModelConversionReport]:
  """An (anti-aliased) ResNet-18 (torchvision names) into a DriveMVS template.

  conv1, bn1 and layer1 -> matching_encoder (the antialiased `maxpool.1.filt` is checked);
  the matching head (1x1 / 3x3 convs, no ImageNet counterpart), layer2-4 and fc are not used;
  everything else keeps the template's values.
  """
  tmpl = _require_template(template, "ResNet-18 weights")
  mapper = common.KeyMapper(state_dict, template=tmpl, source_name="ResNet-18 checkpoint")
  map_matching_encoder(mapper, "", "matching_encoder", key_style="resnet")
  keep = (r"params/matching_encoder/head_conv(1x1|3x3)/.*",) + _others(tmpl,
                                                                      ("matching_encoder",))
  return _finish(mapper, tmpl, new_patterns=NEW_BRANCHES, keep_patterns=keep,
                 allow_unused=(r"(layer[234]|fc)\..*", r".*num_batches_tracked",
                               r"maxpool\.1\.filt"))
