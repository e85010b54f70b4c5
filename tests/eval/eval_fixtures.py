"""Shared helpers of the evaluation tests: one exported synthetic clip per session, a stand-in model.

The clip (12 frames at 64x96 with LiDAR, eval seed 1,000,000) is exported once into pytest's
session base temp folder and reused by both test files; `no_lidar_copy` makes a LiDAR-free copy.
"""

from __future__ import annotations

import pathlib
import shutil

import flax.linen as nn
import jax.numpy as jnp

CLIP_FRAMES = 12
CLIP_HW = (64, 96)
CLIP_SEED = 1_000_000


def exported_clip(tmp_path_factory) -> pathlib.Path:
  """The session's exported synthetic clip folder (exported on first use)."""
  root = tmp_path_factory.getbasetemp() / "eval_clips"
  clip = root / "clip_000000"
  if not (clip / "clip.json").is_file():
    from drivemvs_jax.data.synthetic import export  # pylint: disable=g-import-not-at-top
    export.export_clip(clip, CLIP_SEED, "day", CLIP_FRAMES, CLIP_HW, sheet_path="")
  return clip


def clips_eval_config(clip: pathlib.Path, num_pictures: int):
  """An evaluation config whose `clips` suite (and sweeps) read the exported clip's folder,
  prompts from its LiDAR at 16 beams, batches of 2."""
  from drivemvs_jax import evaluate  # pylint: disable=g-import-not-at-top
  cfg = evaluate.with_defaults(None)
  cfg.eval.clips_dir = str(clip.parent)
  cfg.eval.clips_prompt = "lidar"
  cfg.eval.clips_beams = 16
  cfg.eval.sweep_base = "clips"
  cfg.eval.num_pictures = num_pictures
  cfg.eval.batch_size = 2
  return cfg


def no_lidar_copy(clip: pathlib.Path, dst: pathlib.Path) -> pathlib.Path:
  """A copy of `clip` without lidar/ and cam_T_lidar.txt."""
  shutil.copytree(clip, dst, ignore=shutil.ignore_patterns("lidar", "cam_T_lidar.txt"))
  return dst


class StandInDepth(nn.Module):
  """A tiny stand-in for DriveMVS: a 3x3 conv on the reference image mapped into the depth range.

  depth = exp(log d_min + log(d_max / d_min) * sigmoid(conv(image)))  ->  [B,T,H,W].
  It refuses ground truth in its input, so the eval path is checked not to pass it.
  """

  @nn.compact
  def __call__(self, batch, *, train: bool = False):
    assert "depth" not in batch, "ground truth reached the model"
    ref = jnp.asarray(batch["images"])[:, :, 0]                       # [B,T,H,W,3]
    b, t, h, w, _ = ref.shape
    x = nn.Conv(1, (3, 3), name="conv")(ref.reshape(b * t, h, w, 3))[..., 0]
    d_range = jnp.asarray(batch["depth_range"])                        # [B,2]
    lo = jnp.log(d_range[:, 0])[:, None, None, None]
    hi = jnp.log(d_range[:, 1])[:, None, None, None]
    logits = x.reshape(b, t, h, w)
    return {"depth": jnp.exp(lo + (hi - lo) * nn.sigmoid(logits)), "logits": logits,
            "aux": {"unused": logits}}
