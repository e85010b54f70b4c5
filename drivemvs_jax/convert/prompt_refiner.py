"""The release's `PromptRefiner` weights -> our `models.prompt_refiner.PromptRefiner` params.

PyTorch names (`prompt_refiner.` in a DriveMVS checkpoint):
`feature_proj`, `stem` (Conv2d), `blocks.{i}.{norm1,conv1,norm2,conv2}`, `head.0` (GroupNorm),
`head.2` (Conv2d). Ours: `feature_proj`, `stem`, `blocks_{i}/{norm1,conv1,norm2,conv2}`,
`head_norm`, `head_conv`. Conv kernels go OIHW -> HWIO (`common.conv2d_kernel`), GroupNorm
weight -> scale.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from drivemvs_jax.convert import common

RELEASE_PREFIX = "prompt_refiner."
NUM_BLOCKS = 4


def _join(*parts: str) -> str:
  return "/".join(p for p in parts if p)


def map_prompt_refiner(mapper: common.KeyMapper, src_prefix: str = "",
                       dst_prefix: str = "") -> None:
  """Maps the refiner's tensors into `mapper`.

  Args:
    mapper: the KeyMapper to write into.
    src_prefix: source key prefix ('prompt_refiner.' in a release checkpoint, '' for the
      vector file's params).
    dst_prefix: module path of the PromptRefiner in the target tree ('' at the top,
      'prompt_refiner' inside DriveMVS).
  """
  d = lambda *parts: _join(dst_prefix, *parts)
  mapper.conv(f"{src_prefix}feature_proj", d("feature_proj"))
  mapper.conv(f"{src_prefix}stem", d("stem"))
  for i in range(NUM_BLOCKS):
    for name in ("norm1", "norm2"):
      mapper.norm(f"{src_prefix}blocks.{i}.{name}", d(f"blocks_{i}", name))
    for name in ("conv1", "conv2"):
      mapper.conv(f"{src_prefix}blocks.{i}.{name}", d(f"blocks_{i}", name))
  mapper.norm(f"{src_prefix}head.0", d("head_norm"))
  mapper.conv(f"{src_prefix}head.2", d("head_conv"))


def convert_prompt_refiner(state_dict: Mapping[str, np.ndarray], *, prefix: str = "",
                           template: Mapping[str, Any] | None = None
                           ) -> tuple[dict[str, Any], common.ConversionReport]:
  """A standalone refiner's variables `{"params": ...}` from a state dict (keys under
  `prefix`); `template` (the refiner's variables or their shapes) checks every shape."""
  mapper = common.KeyMapper(state_dict, template=template, source_name="prompt refiner")
  map_prompt_refiner(mapper, src_prefix=prefix)
  return mapper.finish(prefix=prefix, strict_unused=True)
