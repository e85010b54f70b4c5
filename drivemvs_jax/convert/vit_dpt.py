"""PyTorch -> Flax converters for DINOv2, MVSAnywhere's DPT head and its cost-volume encoder.

Sources understood:
* DINOv2 ViT under any prefix: the vector files (`model.`), official hub checkpoints (no
  prefix), Depth-Anything-V2 (`pretrained.`), MVSAnywhere (`encoder.model.` for the mono ViT,
  `cost_volume_net.model.` for the CV ViT). `mask_token` is never used; for the CV ViT its
  `patch_embed.*` and `norm.*` are unused too (skipped on purpose, listed in the report).
* DPT head: the vector file (top level), MVSAnywhere (`depth_decoder.`), Depth-Anything-V2
  (`depth_head.`, whose `scratch.output_conv*` head is a different one and is skipped; the
  depth/sky heads then stay at their initial values). `refinenet4.resConfUnit1` is never used
  (refinenet4 has no skip input) and is skipped.
* Cost-volume encoder (`cost_volume_net.`): `patch_embed.*` (CostVolumePatchEmbed),
  `cv_feat_fusers.{m}.0` and the CV ViT.

Every converter returns (params, report) where params is the module's `params` collection
(a nested dict of numpy arrays, no boxes) and report a `common.ConversionReport`. With
`template` (the module's initialised or `jax.eval_shape`d variables) every tensor is
shape-checked and any model parameter without a source raises, naming it.

Scanned blocks: the mappers always write the per-block layout (`blocks_{i}`). A `template`
in the scanned layout (`blocks_scan_{start}_{stop-1}`, models built with `scan_blocks=True`)
is checked per block and the result is stacked into the template's layout, so the converters
return what the model expects either way. `to_scanned_layout(params, model_config)` /
`from_scanned_layout(params)` convert a whole DriveMVS tree (`mono_encoder/vit`, `combiner`);
`block_layout` / `apply_block_layout` do the same for any tree (e.g. another converter's).

Flax target layout (see the modules): Conv kernel (kh, kw, in, out); Dense kernel (in, out);
ConvTransposeKS kernel (s, s, in, out) = PyTorch (in, out, s, s) transposed (2, 3, 0, 1) with no
flip (layers.ConvTransposeKS computes the PyTorch formula directly); LayerNorm weight -> scale.
"""
from __future__ import annotations

import re
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple

import numpy as np

from drivemvs_jax.convert import common
from drivemvs_jax.models import vit

StateDict = Mapping[str, np.ndarray]
Template = Optional[Mapping[str, Any]]

DINOV2_PREFIXES = ("model.", "", "pretrained.", "encoder.model.", "cost_volume_net.model.")
DPT_PREFIXES = ("", "depth_decoder.", "depth_head.")
# Heads per embed dim of the public DINOv2 sizes (heads cannot be read from the weights).
DINOV2_HEADS_BY_WIDTH = {384: 6, 768: 12, 1024: 16, 1536: 24}


# ----------------------------------------------------------------------------------------------
# Helpers.
# ----------------------------------------------------------------------------------------------


def conv_transpose_ks_kernel(w: np.ndarray) -> np.ndarray:
  """PyTorch ConvTranspose2d weight (in, out, s, s) -> layers.ConvTransposeKS (s, s, in, out)."""
  if w.ndim != 4:
    raise ValueError(f"ConvTranspose2d weight must be 4-D (in, out, kh, kw), found {w.shape}")
  return np.ascontiguousarray(np.transpose(w, (2, 3, 0, 1)))


def _conv_transpose_ks(mapper: common.KeyMapper, src: str, dst: str) -> None:
  mapper.set(f"params/{dst}/kernel", conv_transpose_ks_kernel(mapper.get(f"{src}.weight")),
             source=f"{src}.weight")
  mapper.set(f"params/{dst}/bias", mapper.get(f"{src}.bias"), source=f"{src}.bias")


def _join(prefix: str, name: str) -> str:
  return f"{prefix}/{name}" if prefix else name


def _params_only(variables: Mapping[str, Any]) -> Dict[str, Any]:
  return dict(variables.get("params", {}))


def _as_variables(template: Template) -> Optional[Dict[str, Any]]:
  """Accepts either a full variables dict or a bare params tree as a template."""
  if template is None:
    return None
  template = dict(template)
  return template if "params" in template else {"params": template}


def detect_prefix(state_dict: StateDict, probe: str, candidates: Sequence[str]) -> str:
  """Returns the first candidate prefix p for which `p + probe` is a key.

  Raises:
    KeyError: naming the probe and the candidates when none matches.
  """
  for p in candidates:
    if f"{p}{probe}" in state_dict:
      return p
  raise KeyError(f"no '{probe}' under any of the prefixes {list(candidates)}; "
                 f"first keys: {sorted(state_dict)[:8]}")


def dinov2_arch(state_dict: StateDict, prefix: str) -> Dict[str, Any]:
  """Reads embed_dim, depth, mlp_ratio (and heads for the public widths) from the weights."""
  key = f"{prefix}blocks.0.mlp.fc1.weight"
  if key not in state_dict:
    raise KeyError(f"'{key}' missing: not a DINOv2 state dict under prefix '{prefix}' "
                   "(SwiGLU / chunked-block checkpoints are not supported)")
  if f"{prefix}register_tokens" in state_dict:
    raise ValueError(f"'{prefix}register_tokens' present: DINOv2 with registers is not supported "
                     "(MVSAnywhere and Depth-Anything-V2 use none)")
  hidden, width = state_dict[key].shape
  rx = re.compile(re.escape(prefix) + r"blocks\.(\d+)\.")
  depth = 1 + max(int(m.group(1)) for k in state_dict if (m := rx.match(k)))
  return dict(embed_dim=int(width), depth=int(depth), mlp_ratio=hidden / width,
              num_heads=DINOV2_HEADS_BY_WIDTH.get(int(width)))


# ----------------------------------------------------------------------------------------------
# Per-block <-> scanned block layouts of whole trees.
# ----------------------------------------------------------------------------------------------

TreePath = Tuple[str, ...]
BlockLayout = Dict[TreePath, Tuple[vit.BlockRun, ...]]


def _is_module_dict(x: Any) -> bool:
  return isinstance(x, Mapping)


def block_layout(tree: Mapping[str, Any]) -> BlockLayout:
  """{path of a module's params dict: its scanned runs} for every dict with `blocks_scan_*`.

  Works on variables ({'params': ...}) or bare params, arrays / ShapeDtypeStructs / boxes.
  An empty result means the tree is in the per-block layout.
  """
  out: BlockLayout = {}

  def visit(node: Mapping[str, Any], path: TreePath) -> None:
    runs = vit.scanned_runs(node)
    if runs:
      out[path] = runs
    for k, v in node.items():
      if _is_module_dict(v):
        visit(v, path + (str(k),))

  visit(tree, ())
  return out


def from_scanned_layout(tree: Mapping[str, Any]) -> Dict[str, Any]:
  """Unstacks every scanned run anywhere in `tree` (the per-block layout; config-free)."""
  node = vit.unstack_scanned_blocks(tree) if vit.scanned_runs(tree) else dict(tree)
  return {k: from_scanned_layout(v) if _is_module_dict(v) else v for k, v in node.items()}


def apply_block_layout(tree: Mapping[str, Any], layout: BlockLayout) -> Dict[str, Any]:
  """`tree` (either layout) in `layout`: unstacked everywhere, then stacked at layout's paths.

  Raises:
    KeyError: a layout path is not in the tree, naming it.
  """
  out = from_scanned_layout(tree)
  for path, runs in sorted(layout.items(), key=lambda kv: len(kv[0])):
    node, parent = out, None
    for depth, k in enumerate(path):
      if not _is_module_dict(node) or k not in node:
        raise KeyError(f"apply_block_layout: no '{'/'.join(path[:depth + 1])}' in the tree "
                       f"(has {sorted(node) if _is_module_dict(node) else type(node).__name__})")
      parent, node = node, node[k]
    stacked = vit.stack_scanned_blocks(node, runs)
    if parent is None:
      out = stacked
    else:
      parent[path[-1]] = stacked
  return out


def per_block_template(template: Template) -> Tuple[Template, BlockLayout]:
  """(the template in the per-block layout, its block layout): what a KeyMapper can check
  against, and what `apply_block_layout` must restore on the converted params."""
  if template is None:
    return None, {}
  return from_scanned_layout(template), block_layout(template)


def drivemvs_block_layout(model_config: Any) -> BlockLayout:
  """The scanned layout of a DriveMVS params tree for `model_config` (variants.model_config):
  `mono_encoder/vit` one run of all blocks, `combiner` one run per stretch between fuse points."""
  mono, comb = model_config.mono, model_config.combiner
  return {
      ("mono_encoder", "vit"): vit.block_runs(int(mono.depth)),
      ("combiner",): vit.block_runs(int(comb.depth), tuple(comb.fuse_blocks)),
  }


def _params_root(tree: Mapping[str, Any]) -> TreePath:
  return ("params",) if "params" in tree else ()


def to_scanned_layout(params: Mapping[str, Any], model_config: Any) -> Dict[str, Any]:
  """A DriveMVS params tree (or variables) in the layout of `scan_blocks=True`.

  Args:
    params: the model's params (or {'params': ...} variables) in either layout, e.g. from
      `convert/mvsanywhere.py` (per-block `mono_encoder/vit/blocks_{i}`, `combiner/blocks_{i}`).
    model_config: the model config (`variants.model_config(...)`): mono.depth,
      combiner.depth, combiner.fuse_blocks give the runs.
  """
  root = _params_root(params)
  layout = {root + path: runs for path, runs in drivemvs_block_layout(model_config).items()}
  return apply_block_layout(params, layout)


def to_model_layout(params: Mapping[str, Any], model_config: Any) -> Dict[str, Any]:
  """`params` in the layout the model of `model_config` expects (its `scan_blocks` field)."""
  if model_config.get("scan_blocks", False):
    return to_scanned_layout(params, model_config)
  return from_scanned_layout(params)


# ----------------------------------------------------------------------------------------------
# Mapping functions (composable: each writes one module's params into a shared KeyMapper).
# ----------------------------------------------------------------------------------------------


def map_vit_block(mapper: common.KeyMapper, src: str, dst: str) -> None:
  """One DINOv2 block `src` (e.g. 'model.blocks.3') -> vit.Block at `dst`."""
  mapper.norm(f"{src}.norm1", f"{dst}/norm1")
  mapper.linear(f"{src}.attn.qkv", f"{dst}/attn/qkv")
  mapper.linear(f"{src}.attn.proj", f"{dst}/attn/proj")
  mapper.copy(f"{src}.ls1.gamma", f"params/{dst}/ls1/gamma")
  mapper.norm(f"{src}.norm2", f"{dst}/norm2")
  mapper.linear(f"{src}.mlp.fc1", f"{dst}/mlp/fc1")
  mapper.linear(f"{src}.mlp.fc2", f"{dst}/mlp/fc2")
  mapper.copy(f"{src}.ls2.gamma", f"params/{dst}/ls2/gamma")


def map_dinov2(mapper: common.KeyMapper, src_prefix: str, dst: str, depth: int, *,
               patch_embed: bool = True, final_norm: bool = True) -> None:
  """DINOv2 tokens, blocks (and optionally patch_embed / norm) -> VisionTransformer at `dst`.

  Tensors not taken (mask_token; patch_embed/norm when disabled) are marked skipped.
  """
  mapper.copy(f"{src_prefix}cls_token", f"params/{_join(dst, 'cls_token')}")
  mapper.copy(f"{src_prefix}pos_embed", f"params/{_join(dst, 'pos_embed')}")
  if patch_embed:
    mapper.conv(f"{src_prefix}patch_embed.proj", _join(dst, "patch_embed/proj"))
  else:
    mapper.skip(re.escape(f"{src_prefix}patch_embed.") + ".*")
  for i in range(depth):
    map_vit_block(mapper, f"{src_prefix}blocks.{i}", _join(dst, f"blocks_{i}"))
  if final_norm:
    mapper.norm(f"{src_prefix}norm", _join(dst, "norm"))
  else:
    mapper.skip(re.escape(f"{src_prefix}norm.") + ".*")
  mapper.skip(re.escape(f"{src_prefix}mask_token"))


def _map_head(mapper: common.KeyMapper, src: str, dst: str) -> None:
  """MVSAnywhere output/sky head Sequential (indices 0, 2, 4) -> dpt.OutputHead."""
  mapper.conv(f"{src}.0", f"{dst}/conv1")
  mapper.conv(f"{src}.2", f"{dst}/conv2")
  mapper.conv(f"{src}.4", f"{dst}/conv3")


def map_dpt_head(mapper: common.KeyMapper, src_prefix: str, dst: str, *,
                 output_heads: bool = True, sky_heads: bool = True) -> None:
  """MVSAnywhere DPTHead (or DA-V2 depth_head without its output convs) -> dpt.DPTHead."""
  for i in range(4):
    mapper.conv(f"{src_prefix}projects.{i}", _join(dst, f"projects_{i}"))
  _conv_transpose_ks(mapper, f"{src_prefix}resize_layers.0", _join(dst, "resize_layers_0"))
  _conv_transpose_ks(mapper, f"{src_prefix}resize_layers.1", _join(dst, "resize_layers_1"))
  mapper.conv(f"{src_prefix}resize_layers.3", _join(dst, "resize_layers_3"))
  for i in range(1, 5):
    mapper.conv(f"{src_prefix}scratch.layer{i}_rn", _join(dst, f"layer{i}_rn"), bias=False)
  for i in range(1, 5):
    rn_src, rn_dst = f"{src_prefix}scratch.refinenet{i}", _join(dst, f"refinenet{i}")
    units = ("resConfUnit2",) if i == 4 else ("resConfUnit1", "resConfUnit2")
    for unit in units:
      for conv in ("conv1", "conv2"):
        mapper.conv(f"{rn_src}.{unit}.{conv}", f"{rn_dst}/{unit}/{conv}")
    mapper.conv(f"{rn_src}.out_conv", f"{rn_dst}/out_conv")
  # refinenet4 has one input, so its resConfUnit1 exists in checkpoints but is never run.
  mapper.skip(re.escape(f"{src_prefix}scratch.refinenet4.resConfUnit1.") + ".*")
  # Depth-Anything-V2's own head (a different one); MVSAnywhere also drops it.
  mapper.skip(re.escape(f"{src_prefix}scratch.output_conv") + ".*")
  for i in range(4):
    if output_heads:
      _map_head(mapper, f"{src_prefix}output_convs.{i}", _join(dst, f"output_convs_{i}"))
    if sky_heads:
      _map_head(mapper, f"{src_prefix}sky_convs.{i}", _join(dst, f"sky_convs_{i}"))


def _map_basic_block(mapper: common.KeyMapper, src: str, dst: str) -> None:
  mapper.conv(f"{src}.conv1", f"{dst}/conv1")
  mapper.conv(f"{src}.conv2", f"{dst}/conv2")
  if mapper.has(f"{src}.downsample.0.weight"):
    mapper.conv(f"{src}.downsample.0", f"{dst}/downsample")


def map_cv_patch_embed(mapper: common.KeyMapper, src_prefix: str, dst: str) -> None:
  """MVSAnywhere CostVolumePatchEmbed (`...patch_embed.`) -> cv_encoder.CostVolumePatchEmbed."""
  for i in range(3):
    _map_basic_block(mapper, f"{src_prefix}convs.ds_conv_{i}", _join(dst, f"ds_conv_{i}"))
  for i in range(2):
    for j in range(2):
      _map_basic_block(mapper, f"{src_prefix}convs.conv_{i}.{j}", _join(dst, f"conv_{i}_{j}"))
    mapper.conv(f"{src_prefix}projects.{i}", _join(dst, f"projects_{i}"))
    _conv_transpose_ks(mapper, f"{src_prefix}resize_layers.{i}", _join(dst, f"resize_layers_{i}"))


def map_cv_vit(mapper: common.KeyMapper, src_prefix: str, dst: str, depth: int,
               num_fusers: int = 4) -> None:
  """MVSAnywhere CV ViT + fusers (`cost_volume_net.`) -> cv_encoder.CostVolumeViT at `dst`.

  Takes `model.{cls_token, pos_embed, blocks.*}` and `cv_feat_fusers.{m}.0`; the CV ViT's
  `patch_embed`, `norm` and `mask_token` are skipped (never used in its forward).
  """
  map_dinov2(mapper, f"{src_prefix}model.", dst, depth, patch_embed=False, final_norm=False)
  for m in range(num_fusers):
    mapper.linear(f"{src_prefix}cv_feat_fusers.{m}.0", _join(dst, f"fusers_{m}"))


# ----------------------------------------------------------------------------------------------
# Whole-module converters.
# ----------------------------------------------------------------------------------------------


def convert_dinov2(state_dict: StateDict, *, prefix: Optional[str] = None,
                   template: Template = None, final_norm: bool = True,
                   patch_embed: bool = True) -> Tuple[Dict[str, Any], common.ConversionReport]:
  """DINOv2 weights -> params of `vit.VisionTransformer`.

  Args:
    state_dict: flat PyTorch state dict (see `common.load_state_dict`).
    prefix: key prefix; None detects one of DINOV2_PREFIXES (first match of `<p>cls_token`).
    template: VisionTransformer variables (or params) to shape-check against.
    final_norm, patch_embed: take `norm` / `patch_embed` (the CV ViT uses neither).

  Returns:
    (params, report); report.unused lists keys under `prefix` that were not taken.
  """
  if prefix is None:
    prefix = detect_prefix(state_dict, "cls_token", DINOV2_PREFIXES)
  depth = dinov2_arch(state_dict, prefix)["depth"]
  template, layout = per_block_template(_as_variables(template))
  mapper = common.KeyMapper(state_dict, template=template,
                            source_name=f"DINOv2 ('{prefix}')")
  map_dinov2(mapper, prefix, "", depth, patch_embed=patch_embed, final_norm=final_norm)
  variables, report = mapper.finish(prefix=prefix)
  return _params_only(apply_block_layout(variables, layout)), report


def convert_mono_encoder(state_dict: StateDict, *, prefix: Optional[str] = None,
                         template: Template = None
                         ) -> Tuple[Dict[str, Any], common.ConversionReport]:
  """DINOv2 / DA-V2 / MVSAnywhere mono ViT -> params of `vit.MonoEncoder` ({'vit': ...})."""
  if prefix is None:
    prefix = detect_prefix(state_dict, "cls_token", DINOV2_PREFIXES)
  depth = dinov2_arch(state_dict, prefix)["depth"]
  template, layout = per_block_template(_as_variables(template))
  mapper = common.KeyMapper(state_dict, template=template,
                            source_name=f"mono encoder ('{prefix}')")
  map_dinov2(mapper, prefix, "vit", depth)
  variables, report = mapper.finish(prefix=prefix)
  return _params_only(apply_block_layout(variables, layout)), report


def convert_dpt_head(state_dict: StateDict, *, prefix: Optional[str] = None,
                     template: Template = None
                     ) -> Tuple[Dict[str, Any], common.ConversionReport]:
  """MVSAnywhere DPT head (or DA-V2 `depth_head.`) -> params of `dpt.DPTHead`.

  A DA-V2 head has no MVSAnywhere depth/sky heads: with a `template` holding initialised
  arrays those leaves are kept from it (listed in report.missing); without a template they are
  simply absent from the result.
  """
  if prefix is None:
    prefix = detect_prefix(state_dict, "projects.0.weight", DPT_PREFIXES)
  has_heads = f"{prefix}output_convs.0.0.weight" in state_dict
  has_sky = f"{prefix}sky_convs.0.0.weight" in state_dict
  mapper = common.KeyMapper(state_dict, template=_as_variables(template),
                            source_name=f"DPT head ('{prefix}')")
  map_dpt_head(mapper, prefix, "", output_heads=has_heads, sky_heads=has_sky)
  allow = []
  if not has_heads:
    allow.append(r"params/output_convs_\d/.*")
  if not has_sky:
    allow.append(r"params/sky_convs_\d/.*")
  variables, report = mapper.finish(prefix=prefix, allow_missing=allow)
  return _params_only(variables), report


def convert_cv_encoder(state_dict: StateDict, *, prefix: str = "cost_volume_net.",
                       template: Template = None
                       ) -> Tuple[Dict[str, Any], common.ConversionReport]:
  """MVSAnywhere `cost_volume_net.*` -> params of `cv_encoder.CostVolumeEncoder`.

  Result: {'patch_embed': ..., 'vit': {cls_token, pos_embed, blocks_i, fusers_m}}.
  """
  depth = dinov2_arch(state_dict, f"{prefix}model.")["depth"]
  template, layout = per_block_template(_as_variables(template))
  mapper = common.KeyMapper(state_dict, template=template,
                            source_name=f"CV encoder ('{prefix}')")
  map_cv_patch_embed(mapper, f"{prefix}patch_embed.", "patch_embed")
  map_cv_vit(mapper, prefix, "vit", depth)
  variables, report = mapper.finish(prefix=prefix)
  return _params_only(apply_block_layout(variables, layout)), report


def convert_mvsanywhere_vit_dpt(state_dict: StateDict, *, template: Template = None,
                                mono_name: str = "mono_encoder", cv_name: str = "cv_encoder",
                                decoder_name: str = "depth_decoder"
                                ) -> Tuple[Dict[str, Any], common.ConversionReport]:
  """The ViT/DPT parts of an MVSAnywhere DepthModel state dict in one pass.

  Args:
    state_dict: the checkpoint's flat state dict (Lightning `state_dict` entry).
    template: optional model params (or variables); only its `mono_name`, `cv_name` and
      `decoder_name` subtrees are used for shape checks.
    mono_name, cv_name, decoder_name: where the three modules sit in the model's params.

  Returns:
    ({mono_name: MonoEncoder params, cv_name: CostVolumeEncoder params, decoder_name: DPTHead
    params}, report over the `encoder.`, `cost_volume_net.` and `depth_decoder.` keys; other
    parts of the checkpoint are converted elsewhere and are marked skipped).
  """
  names = (mono_name, cv_name, decoder_name)
  sub_template = None
  if template is not None:
    tparams = _as_variables(template)["params"]
    missing = [n for n in names if n not in tparams]
    if missing:
      raise KeyError(f"template params have no {missing}; top-level names: {sorted(tparams)}")
    sub_template = {"params": {n: tparams[n] for n in names}}
  sub_template, layout = per_block_template(sub_template)
  mono_depth = dinov2_arch(state_dict, "encoder.model.")["depth"]
  cv_depth = dinov2_arch(state_dict, "cost_volume_net.model.")["depth"]
  mapper = common.KeyMapper(state_dict, template=sub_template,
                            source_name="MVSAnywhere checkpoint")
  map_dinov2(mapper, "encoder.model.", f"{mono_name}/vit", mono_depth)
  map_cv_patch_embed(mapper, "cost_volume_net.patch_embed.", f"{cv_name}/patch_embed")
  map_cv_vit(mapper, "cost_volume_net.", f"{cv_name}/vit", cv_depth)
  map_dpt_head(mapper, "depth_decoder.", decoder_name)
  mapper.skip(r"(?!encoder\.|cost_volume_net\.|depth_decoder\.).*")
  variables, report = mapper.finish()
  return _params_only(apply_block_layout(variables, layout)), report
