"""Converters from MVSAnywhere (and torchvision / antialiased-cnns ResNet-18) PyTorch weights.

Covered here: the matching encoder (`models.matching_encoder.MatchingEncoder`) and the cost
volume MLP (`models.cost_volume.CostVolume`). The ViT / DPT / patchifier converters live in
`convert/vit_dpt.py`; a whole-model converter composes both (later).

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

import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from drivemvs_jax.convert import common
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


_PACV_ONLY = r"params/(.*/)?(abs_fc\d+|fusion_abs)/.*"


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

