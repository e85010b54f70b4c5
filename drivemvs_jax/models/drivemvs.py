"""DriveMVS: the whole forward over clips `[B, T, V, ...]` (DESIGN.md §4).

    images ──► matching encoder (all views) ──► cost volume (relative + PACV absolute branch)
       │                                              │
       └──► mono encoder (reference) ──► layers 0,2 ──► cost-volume patchifier ──► tokens
                                        layers 4,5,8,11 ─┐                          │
    prompt (reference) ──► prompt encoder ──► metric tokens ──► Triple-Cues Combiner ◄┘
                                                                   │ after blocks 2,5,8,11
                                       Spatio-Temporal Decoder ◄───┘ (DPT + temporal layers)
                                                  │
                                  logits ──► exp(log d_min + log(d_max/d_min) σ(x))

Every branch DriveMVS adds to MVSAnywhere starts at a zero-initialised output projection, so
with MVSAnywhere weights and the new branches at init the model computes MVSAnywhere's depth
for any T. The `mvsanywhere` variant switches the new branches off entirely.

Two forms (`model.form`, docs/DECISIONS.md "Model"). "paper" is the above. "release" is the
authors' release (RELEASE.md §4, the `release*` variants), the same modules wired in the
release's order: reference prompt and the source prompts transferred into it; the depth
range (the release's in-graph rule with depth_range_mode="release"); the cost volume with
the prompt hint MLP; per pass, the release's prompt encoding with that pass's range
(`prompt_encoder.release_prompt_channels`: [logit_cur, mask_cur, logit_transfer,
mask_transfer]) into the release prompt encoder, whose tokens the CV ViT adds after its
fusers (`combiner.prompt_fusion="additive"`); the DPT head with x2 heads and VDA's temporal
modules; the prompt refiner on s0 with that same encoded tensor; the prelim (pre-refiner) s0
kept as an output. Each part keeps its own switch, as the release's `disable_prompt_*`
options: with the transfer off the transferred prompt is all zero, without the prompt
encoder no tokens are fused, and so on.

Top-level parameter names (used by the optimiser groups and the converters):
`matching_encoder`, `cost_volume`, `mono_encoder`, `patch_embed`, `combiner`,
`prompt_encoder`, `decoder`, `prompt_refiner` (with `model.prompt_refiner.enabled`).
"""

from __future__ import annotations

import functools
from typing import Any, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from drivemvs_jax import batch as batch_lib
from drivemvs_jax.geometry import cameras, depth_bins, prompt_transfer
from drivemvs_jax.models import combiner as combiner_lib
from drivemvs_jax.models import cost_volume as cost_volume_lib
from drivemvs_jax.models import cv_encoder, depth_range, dpt, layers, matching_encoder
from drivemvs_jax.models import prompt_encoder as prompt_encoder_lib
from drivemvs_jax.models import prompt_refiner as prompt_refiner_lib
from drivemvs_jax.models import temporal, variants, vit

Array = Any

DEPTH_RANGE_MODES = ("batch", "mvsanywhere", "release")

# Optional batch key: camera-to-world poses [B,T,V,4,4]. When given, the relative poses are
# formed from it exactly as MVSAnywhere does (`src_T_world @ world_T_ref`), instead of from our
# float32 inverse of `cam_T_world`; the reference vectors carry float64-derived inverses.
WORLD_T_CAM = "world_T_cam"

MATCHING_SCALE = 0.25  # matching features are at H/4 x W/4 (K scaled by 1/4, as MVSAnywhere)
# Positions in the mono encoder's 6 returned layers (0, 2, 4, 5, 8, 11).
PATCH_MONO_LAYERS = (0, 1)
FUSE_MONO_LAYERS = (2, 3, 4, 5)


def _dtype(name: str):
  return {"float32": jnp.float32, "bfloat16": jnp.bfloat16, "float16": jnp.float16}[name]


class DriveMVS(nn.Module):
  """LiDAR-prompted spatio-temporal MVS (and, with the new branches off, MVSAnywhere).

  Attributes:
    config: the model config (`drivemvs_jax.models.variants.model_config`), frozen.
  """
  config: ml_collections.FrozenConfigDict

  def setup(self):
    cfg = self.config
    dtype = _dtype(cfg.dtype)
    mcfg, ocfg, ccfg, dcfg = cfg.matching, cfg.mono, cfg.combiner, cfg.decoder
    # Configs written before the release form existed have no `form`: the paper's.
    self._form = cfg.get("form", "paper")
    if self._form not in variants.FORMS:
      raise ValueError(f"model.form={self._form!r}: expected one of {variants.FORMS}")
    remat = tuple(cfg.get("remat", ()))
    unknown = sorted(set(remat) - set(variants.REMAT_PARTS))
    if unknown:
      raise ValueError(f"model.remat: unknown parts {unknown}; expected a subset of "
                       f"{variants.REMAT_PARTS}")
    self._remat = remat
    self.matching_encoder = matching_encoder.MatchingEncoder(
        mcfg.feature_dim, mcfg.stem_dim, mcfg.head_dim)
    self.mono_encoder = vit.MonoEncoder(ocfg.embed_dim, ocfg.depth, ocfg.num_heads,
                                        ocfg.mlp_ratio, tuple(ocfg.layers), dtype=dtype,
                                        scan_blocks=cfg.get("scan_blocks", False),
                                        remat="mono" in remat)
    self.cost_volume = cost_volume_lib.CostVolume(
        cfg.num_planes, cfg.cost_volume.pacv, cfg.cost_volume.plane_chunk,
        abs_hidden=tuple(cfg.cost_volume.abs_hidden), remat=cfg.cost_volume.remat,
        transfer=cfg.get("transfer_source_prompts", False),
        hints=cfg.cost_volume.get("hints", False))
    self.patch_embed = cv_encoder.CostVolumePatchEmbed(
        ccfg.embed_dim, tuple(cfg.patch_embed.num_ch_outs), tuple(cfg.patch_embed.num_ch_proj),
        dtype=dtype)
    self.combiner = combiner_lib.TripleCuesCombiner(
        ccfg.embed_dim, ccfg.depth, ccfg.num_heads, ccfg.mlp_ratio,
        fuse_blocks=tuple(ccfg.fuse_blocks), output_blocks=tuple(ccfg.output_blocks),
        temporal_radius=ccfg.temporal_radius, spatial_radius=ccfg.spatial_radius,
        use_mono_refine=ccfg.mono_refine, use_metric=ccfg.metric,
        query_chunk=ccfg.get("query_chunk") or None,
        prompt_fusion=ccfg.get("prompt_fusion", "none"), dtype=dtype,
        scan_blocks=cfg.get("scan_blocks", False), remat="combiner" in remat)
    if cfg.prompt_encoder.enabled:
      self.prompt_encoder = prompt_encoder_lib.PromptEncoder(
          ccfg.embed_dim, tuple(cfg.prompt_encoder.stage_channels), remat="prompt" in remat,
          dtype=dtype, transfer=cfg.get("transfer_source_prompts", False),
          style=cfg.prompt_encoder.get("style", "paper"))
    temporal_layer = None
    if dcfg.temporal:
      temporal_layer = functools.partial(temporal.TemporalLayer, num_heads=dcfg.temporal_heads,
                                         use_motion=dcfg.motion, dtype=dtype)
    self.decoder = dpt.DPTHead(dcfg.features, tuple(dcfg.out_channels),
                               prediction_scale=dcfg.prediction_scale, sky_heads=dcfg.sky_heads,
                               temporal_layer=temporal_layer, remat="decoder" in remat,
                               head_scales=dcfg.get("head_scales", "mvsanywhere"), dtype=dtype)
    # Configs written before the refiner existed have no `prompt_refiner`: disabled.
    rcfg = cfg.get("prompt_refiner")
    self._refiner_enabled = bool(rcfg is not None and rcfg.get("enabled", False))
    if self._refiner_enabled:
      # float32 whatever the model dtype, as the release (autocast off).
      self.prompt_refiner = prompt_refiner_lib.PromptRefiner(
          hidden=rcfg.get("hidden", 64), levels=rcfg.get("levels", 7),
          feature_proj=rcfg.get("feature_proj", 32),
          max_residual=rcfg.get("max_residual", 8.0),
          nearest_fill=rcfg.get("nearest_fill", False), dtype=jnp.float32)

  def __call__(self, batch: Mapping[str, Array], *, train: bool = False,
               depth_range_mode: str = "batch", num_refinement_steps: int = 0,
               return_intermediates: bool = False) -> dict[str, Any]:
    """Predicts metric depth for every reference frame of the clips.

    Args:
      batch: arrays of the batch contract (`drivemvs_jax.batch`): `images [B,T,V,H,W,3]`,
        `K [B,T,V,3,3]`, `cam_T_world [B,T,V,4,4]`, `view_valid [B,T,V]`,
        `prompt [B,T,V,H,W]`, `depth_range [B,2]`; optionally `world_T_cam [B,T,V,4,4]`
        (see WORLD_T_CAM). H and W must be multiples of 16. With
        depth_range_mode="mvsanywhere" `depth_range` may be absent: the prompt encoder then
        maps prompts with the pass-0 heuristic range.
      train: batch statistics in BatchNorm, rematerialised cost volume, and modality dropout
        (needs a 'dropout' rng when the config's dropout probabilities are > 0).
      depth_range_mode: DEPTH_RANGE_MODES. "batch" uses `batch["depth_range"]` (training:
        from GT; evaluation: from prompts, computed by the data pipeline); "mvsanywhere" uses
        MVSAnywhere's pose heuristic per frame over the valid source views (for parity and
        prompt-free baselines; it degenerates for a static camera); "release" the release's
        test-time rule per clip (`depth_range.release_depth_range`: the guarded heuristic
        shared over the clip, replaced by 0.5 q(0.002) / 2 q(0.998) of the clip's reference
        and transferred prompts when it has any). With refinement passes the release form
        shares each refined range over the clip, as the release.
      num_refinement_steps: extra passes with MVSAnywhere's refined range (test time; the
        encoders run once and are reused).
      return_intermediates: also return, per pass, everything the reference vectors record
        (cost volume, planes, range, CV tokens, decoder logits, ...) in `aux["passes"]`, and
        the encoders' outputs in `aux` (parity and debugging; costs memory).

    Returns:
      dict with `depth [B,T,H,W]` (finest scale), `depth_scales` / `log_depth_scales` /
      `logits` (lists, finest first, each [B,T,h_i,w_i]); with sky heads `sky_logits`,
      `sky_prob` and `depth_masked_scales` (depth where sky_prob < 0.5, else 0);
      `depth_range [B,T,2]` used by the last pass; with the prompt refiner `prelim_log_depth`
      / `prelim_depth [B,T,H,W]` (s0 before the refiner; s0 is the refined one); and `aux`:
      `cost_volume [B,T,h,w,D]`,
      `depth_planes [B,T,D]`, `lowest_cost [B,T,h,w]`, `overall_mask [B,T,h,w]`,
      `cv_tokens [B,T,L,C]` of the last pass, `passes` (one dict per pass, last included:
      `depth_scales`, `depth_range`, and with return_intermediates `cost_volume`,
      `depth_planes`, `lowest_cost`, `overall_mask`, `cv_patch_embed_tokens`,
      `cv_block0_input`, `cv_fuser_out/before_blockXX`, the combiner's
      `prompt_fuser_out/...`, `fused_tokens/...` and `metric_ca/...`, `cv_outputs` (list of
      (patch, cls)), `depth_logits` (s0 refined with the refiner), `sky_logits`,
      `log_depth_scales`, `decoder` (the DPT head's aux: `layer_{i}`, `layer_{i}_rn`,
      `path_{i}`, `*_temporal`, channels-last), with the prompt encoder `metric_tokens`
      [B,T,L,C] and `metric_valid` [B,T,L], in the release form `prompt_tokens_in`
      [B,T,H,W,4], with the refiner `prelim_logit`, `prelim_log_depth`, `prompt_refiner`),
      `metric_dropped`, `mono_dropped` [B], `metric_valid` [B,T,L] (with the prompt encoder,
      of the last pass), `transferred_prompt` [B,T,H,W] (with `transfer_source_prompts`),
      with depth_range_mode="release" `depth_range_rule` (`release_depth_range`'s aux: per
      frame [B,T], per clip [B]) and, with return_intermediates, `mono_feats`,
      `matching_feats [B,T,V,h,w,C]`, `src_T_ref`, `ref_T_src` [B,T,N,4,4], and with the
      cost-volume prompts `prompts_low [B,T,V,h,w]` (min-pooled to the matching grid) and
      `transferred_low [B,T,N,h,w]`.
    """
    cfg = self.config
    dtype = _dtype(cfg.dtype)
    images = jnp.asarray(batch[batch_lib.IMAGES])
    b, t, v, h, w, _ = images.shape
    n = v - 1
    bt = b * t
    if n < 1:
      raise ValueError(f"DriveMVS needs at least one source view (V >= 2), got V={v}")
    if h % 16 or w % 16:
      raise ValueError(f"DriveMVS: image size {h}x{w} must be multiples of 16 "
                       "(DINOv2's 14/16 resize and the H/16 token grid)")
    if num_refinement_steps and depth_range_mode == "batch" and not cfg.get("allow_refine", True):
      raise ValueError("refinement is disabled by the config")
    if depth_range_mode not in DEPTH_RANGE_MODES:
      raise ValueError(f"depth_range_mode must be one of {DEPTH_RANGE_MODES}, got "
                       f"{depth_range_mode!r}")
    release = self._form == "release"

    K = jnp.asarray(batch[batch_lib.K], jnp.float32).reshape(bt, v, 3, 3)
    cam_T_world = jnp.asarray(batch[batch_lib.CAM_T_WORLD], jnp.float32).reshape(bt, v, 4, 4)
    view_valid = jnp.asarray(batch[batch_lib.VIEW_VALID], bool).reshape(bt, v)
    prompt = jnp.asarray(batch[batch_lib.PROMPT], jnp.float32).reshape(bt, v, h, w)
    prompt = jnp.where(view_valid[:, :, None, None], prompt, 0.0)

    # -------------------------------------------------------------------- modality dropout
    drop_metric = jnp.zeros((b,), bool)
    drop_mono = jnp.zeros((b,), bool)
    if train and (cfg.modality_dropout.metric > 0 or cfg.modality_dropout.mono > 0):
      if not self.has_rng("dropout"):
        raise ValueError("DriveMVS(train=True) applies modality dropout (config "
                         f"modality_dropout={dict(cfg.modality_dropout)}) and needs a 'dropout' "
                         "rng: apply(..., rngs={'dropout': key}); or set both probabilities "
                         "to 0")
      rng = self.make_rng("dropout")
      k_metric, k_mono = jax.random.split(rng)
      drop_metric = jax.random.bernoulli(k_metric, cfg.modality_dropout.metric, (b,))
      drop_mono = jax.random.bernoulli(k_mono, cfg.modality_dropout.mono, (b,))
    drop_metric_bt = jnp.repeat(drop_metric, t)
    drop_mono_bt = jnp.repeat(drop_mono, t)
    prompt = jnp.where(drop_metric_bt[:, None, None, None], 0.0, prompt)

    # -------------------------------------------------------------------- encoders
    normed = matching_encoder.imagenet_normalize(images.astype(jnp.float32))
    normed = normed.reshape(bt, v, h, w, 3)
    feats = layers.call_remat("matching" in self._remat, self.matching_encoder,
                              normed.reshape(bt * v, h, w, 3), train=train)
    fh, fw = feats.shape[1:3]
    feats = feats.reshape(bt, v, fh, fw, -1)

    mono_feats, _ = self.mono_encoder(normed[:, 0].astype(dtype))
    keep_mono = (~drop_mono_bt).astype(jnp.float32)
    mono_feats = [(p * keep_mono[:, None, None].astype(p.dtype),
                   c * keep_mono[:, None].astype(c.dtype)) for p, c in mono_feats]

    # -------------------------------------------------------------------- geometry
    ref_T_world = cam_T_world[:, 0]
    src_T_world = cam_T_world[:, 1:]
    if WORLD_T_CAM in batch:
      world_T_cam = jnp.asarray(batch[WORLD_T_CAM], jnp.float32)
      if world_T_cam.shape != (b, t, v, 4, 4):
        raise ValueError(f"batch[{WORLD_T_CAM!r}]: expected shape [{b},{t},{v},4,4] (the "
                         f"inverse of cam_T_world), found {world_T_cam.shape}")
      world_T_cam = world_T_cam.reshape(bt, v, 4, 4)
    else:
      world_T_cam = cameras.invert_pose(cam_T_world)
    # As MVSAnywhere: two float32 products, not one product and its inverse; the release form
    # sums them in PyTorch's order, so that its prompt transfer is the release's bit for bit.
    compose = cameras.compose_sequential if release else jnp.matmul
    src_T_ref = compose(src_T_world, world_T_cam[:, :1])
    ref_T_src = compose(ref_T_world[:, None], world_T_cam[:, 1:])
    K_match = cameras.scale_intrinsics(K, MATCHING_SCALE, MATCHING_SCALE)
    ref_invK = jnp.linalg.inv(K_match[:, 0])
    src_K = K_match[:, 1:]

    prompts_low = None
    # The release's hint MLP (`cost_volume.hints`) reads the same min-pooled prompts.
    cv_prompts = cfg.cost_volume.pacv or cfg.cost_volume.get("hints", False)
    if cv_prompts:
      prompts_low = cost_volume_lib.min_pool_prompts(prompt, 4, out_hw=(fh, fw))

    # Source prompts transferred into the reference view (after modality dropout, which
    # zeroes them with the reference prompt), at full resolution for the prompt encoder
    # and per source view at the matching resolution for the PACV.
    transferred_prompt = transferred_low = None
    if cfg.get("transfer_source_prompts", False):
      transferred_per_view, transferred_prompt = prompt_transfer.transfer_source_prompts(
          prompt[:, 1:], K[:, 1:], K[:, 0], ref_T_src, view_valid[:, 1:])  # [BT,N,H,W], [BT,H,W]
      if cv_prompts:
        transferred_low = cost_volume_lib.min_pool_prompts(transferred_per_view, 4,
                                                           out_hw=(fh, fw))

    metric_tokens = metric_valid = None
    temporal_ctx = temporal.TemporalContext(
        num_frames=t, image_hw=(h, w), K=K[:, 0].reshape(b, t, 3, 3),
        cam_T_world=ref_T_world.reshape(b, t, 4, 4))

    # -------------------------------------------------------------------- depth range
    range_rule = None
    if depth_range_mode == "batch":
      ranges = self._frame_ranges(batch, b, t)
      d_min, d_max = ranges[:, 0], ranges[:, 1]
    elif depth_range_mode == "mvsanywhere":
      d_min, d_max = depth_range.heuristic_depth_range(src_T_ref, K[:, 1, 0, 0], w,
                                                       view_valid[:, 1:])
      ranges = (self._frame_ranges(batch, b, t) if batch_lib.DEPTH_RANGE in batch
                else jnp.stack([d_min, d_max], -1))
    else:  # "release"
      d_min, d_max, range_rule = depth_range.release_depth_range(
          src_T_ref, K[:, 1, 0, 0], w, prompt[:, 0], transferred_prompt, t, view_valid[:, 1:])
      ranges = jnp.stack([d_min, d_max], -1)
    if cfg.prompt_encoder.enabled and not release:
      # The prompts are encoded once, with the clip's range (not re-encoded per pass; the
      # release form encodes them in each pass, with that pass's range).
      metric_tokens, metric_valid = self.prompt_encoder(prompt[:, 0], ranges, num_frames=t,
                                                        transferred=transferred_prompt)

    unflat = lambda x: x.reshape((b, t) + x.shape[1:])
    pass_inputs = dict(feats=feats, ref_invK=ref_invK, src_K=src_K, src_T_ref=src_T_ref,
                       ref_T_src=ref_T_src, view_valid=view_valid, prompts_low=prompts_low,
                       mono_feats=mono_feats, metric_tokens=metric_tokens,
                       metric_valid=metric_valid, temporal_ctx=temporal_ctx,
                       transferred_prompt=transferred_prompt, transferred_low=transferred_low)
    # The prompt refiner's reference prompt (kind 0): after modality dropout.
    pass_inputs["ref_prompt"] = prompt[:, 0]
    statics = dict(b=b, t=t, train=train, return_intermediates=return_intermediates,
                   refine=num_refinement_steps > 0)
    if num_refinement_steps == 0:
      _, (record, final) = self._one_pass((d_min, d_max), pass_inputs, **statics)
      passes = [record]
    else:
      # All passes share one traced (and compiled) body: a scan over the passes whose carry is
      # the depth range, refined after each pass (the last refinement is unused).
      body = lambda mdl, carry, _: mdl._one_pass(carry, pass_inputs, **statics)
      scan = nn.scan(body, variable_broadcast="params", split_rngs={"params": False},
                     length=num_refinement_steps + 1)
      _, (stacked, finals) = scan(self, (d_min, d_max), None)
      passes = [jax.tree.map(lambda x, i=i: x[i], stacked)
                for i in range(num_refinement_steps + 1)]
      final = jax.tree.map(lambda x: x[-1], finals)
    cost, cv_aux, tokens, heads, log_depths = (final["cost"], final["cv_aux"], final["tokens"],
                                               final["heads"], final["log_depths"])
    d_min, d_max = final["d_min"], final["d_max"]

    out: dict[str, Any] = {
        "log_depth_scales": [unflat(x) for x in log_depths],
        "depth_scales": [unflat(jnp.exp(x)) for x in log_depths],
        "logits": [unflat(x.astype(jnp.float32)) for x in heads["depth_logits"]],
        "depth_range": jnp.stack([d_min, d_max], -1).reshape(b, t, 2),
    }
    out["depth"] = out["depth_scales"][0]
    if "prelim_log_depth" in final:
      # The decoder's s0 before the prompt refiner (supervised by `loss.prelim_weight`).
      out["prelim_log_depth"] = unflat(final["prelim_log_depth"])
      out["prelim_depth"] = jnp.exp(out["prelim_log_depth"])
    if "sky_logits" in heads:
      out["sky_logits"] = [unflat(x.astype(jnp.float32)) for x in heads["sky_logits"]]
      out["sky_prob"] = [jax.nn.sigmoid(x) for x in out["sky_logits"]]
      # MVSAnywhere's depth_masked_pred: depth where the sky probability is below 0.5.
      out["depth_masked_scales"] = [jnp.where(s < 0.5, d, 0.0) for d, s in
                                    zip(out["depth_scales"], out["sky_prob"])]
    out["aux"] = {
        "cost_volume": unflat(cost),
        "depth_planes": unflat(cv_aux["depth_planes"]),
        "lowest_cost": unflat(cv_aux["lowest_cost"]),
        "overall_mask": unflat(cv_aux["overall_mask"]),
        "cv_tokens": unflat(tokens),
        "passes": passes,
        "metric_dropped": drop_metric,
        "mono_dropped": drop_mono,
    }
    if "metric_valid" in final:
      out["aux"]["metric_valid"] = unflat(final["metric_valid"])
    if transferred_prompt is not None:
      out["aux"]["transferred_prompt"] = unflat(transferred_prompt)
    if range_rule is not None:
      out["aux"]["depth_range_rule"] = {
          k: (unflat(a) if k.endswith("_per_frame") else a) for k, a in range_rule.items()}
    if return_intermediates:
      out["aux"].update({
          "mono_feats": [(unflat(p), unflat(c)) for p, c in mono_feats],
          "matching_feats": unflat(feats),
          "src_T_ref": unflat(src_T_ref),
          "ref_T_src": unflat(ref_T_src),
      })
      if prompts_low is not None:
        out["aux"]["prompts_low"] = unflat(prompts_low)
      if transferred_low is not None:
        out["aux"]["transferred_low"] = unflat(transferred_low)
    return out

  def _one_pass(self, carry: tuple[Array, Array], inputs: Mapping[str, Any], *, b: int, t: int,
                train: bool, return_intermediates: bool, refine: bool):
    """One pass from the depth range on: cost volume, patchifier, combiner, decoder.

    Args:
      carry: (d_min, d_max) [B*T] of this pass.
      inputs: the encoders' outputs and the geometry (see __call__).

    Returns:
      (refined range for the next pass (carry), (record for aux["passes"], final tensors)).
    """
    d_min, d_max = carry
    unflat = lambda x: x.reshape((b, t) + x.shape[1:])
    feats, mono_feats = inputs["feats"], inputs["mono_feats"]
    dtype = _dtype(self.config.dtype)
    metric_tokens, metric_valid = inputs["metric_tokens"], inputs["metric_valid"]
    prompt_tokens_in = None
    if self._form == "release":
      # The release's `prompt_tokens_in` with this pass's range: the prompt encoder's input
      # and the refiner's prompts.
      transferred = inputs.get("transferred_prompt")
      if transferred is None:  # the release's disable_prompt_transfer: an empty transfer
        transferred = jnp.zeros_like(inputs["ref_prompt"])
      prompt_tokens_in, union_valid = prompt_encoder_lib.release_prompt_channels(
          inputs["ref_prompt"], transferred, jnp.stack([d_min, d_max], -1))
      if self.config.prompt_encoder.enabled:
        metric_tokens, metric_valid = self.prompt_encoder.encode(prompt_tokens_in, union_valid,
                                                                 num_frames=t)
    cost, cv_aux = self.cost_volume(
        feats[:, 0], feats[:, 1:], inputs["ref_invK"], inputs["src_K"], inputs["src_T_ref"],
        inputs["ref_T_src"], inputs["view_valid"][:, 1:], d_min, d_max,
        prompts=inputs["prompts_low"], train=train,
        transferred_prompts=inputs.get("transferred_low"))
    tokens, grid = self.patch_embed(cost.astype(dtype), mono_feats[PATCH_MONO_LAYERS[0]][0],
                                    mono_feats[PATCH_MONO_LAYERS[1]][0])
    outputs, tcc_aux = self.combiner(tokens, grid, [mono_feats[j] for j in FUSE_MONO_LAYERS],
                                     metric_tokens, metric_valid, num_frames=t)
    heads, dec_aux = self.decoder(outputs, grid, temporal_ctx=inputs["temporal_ctx"])
    prelim_log_depth = refiner_aux = None
    if self._refiner_enabled:
      # Only s0 is refined; the preliminary s0 stays in the outputs (it is supervised too).
      prelim_logit = heads["depth_logits"][0].astype(jnp.float32)
      if prompt_tokens_in is not None:
        # The release: values are channels 0, 2 and masks channels 1, 3 of the encoding.
        prompt_logits, prompt_masks = prompt_tokens_in[..., 0::2], prompt_tokens_in[..., 1::2]
      else:
        prompt_logits, prompt_masks = self._paper_refiner_prompts(inputs, d_min, d_max)
      refined, refiner_aux = self._refine(prelim_logit, dec_aux["path_1"], prompt_logits,
                                          prompt_masks, t)
      heads = dict(heads, depth_logits=[refined] + list(heads["depth_logits"][1:]))
      prelim_log_depth = depth_bins.logits_to_log_depth(prelim_logit, d_min[:, None, None],
                                                        d_max[:, None, None])
    log_depths = [depth_bins.logits_to_log_depth(x.astype(jnp.float32),
                                                 d_min[:, None, None], d_max[:, None, None])
                  for x in heads["depth_logits"]]
    record = {"depth_scales": [unflat(jnp.exp(x)) for x in log_depths],
              "depth_range": unflat(jnp.stack([d_min, d_max], -1))}
    if return_intermediates:
      record.update({
          "cost_volume": unflat(cost),
          "depth_planes": unflat(cv_aux["depth_planes"]),
          "lowest_cost": unflat(cv_aux["lowest_cost"]),
          "overall_mask": unflat(cv_aux["overall_mask"]),
          "cv_patch_embed_tokens": unflat(tokens),
          "cv_block0_input": unflat(tcc_aux["block0_input"]),
          "cv_outputs": [(unflat(p), unflat(c)) for p, c in outputs],
          "depth_logits": [unflat(x.astype(jnp.float32)) for x in heads["depth_logits"]],
          "log_depth_scales": [unflat(x) for x in log_depths],
      })
      record.update({k: unflat(a) for k, a in tcc_aux.items()
                     if k.startswith(("fuser_out/", "metric_ca/", "prompt_fuser_out/",
                                      "fused_tokens/"))})
      # The head's full-resolution upsampled features are left out (memory).
      record["decoder"] = {k: unflat(a) for k, a in dec_aux.items()
                           if not k.startswith("output_convs_")}
      if "sky_logits" in heads:
        record["sky_logits"] = [unflat(x.astype(jnp.float32)) for x in heads["sky_logits"]]
      if metric_tokens is not None:
        record["metric_tokens"] = unflat(metric_tokens)
        record["metric_valid"] = unflat(metric_valid)
      if prompt_tokens_in is not None:
        record["prompt_tokens_in"] = unflat(prompt_tokens_in)
    final = {"cost": cost, "cv_aux": {k: cv_aux[k] for k in
                                      ("depth_planes", "lowest_cost", "overall_mask")},
             "tokens": tokens, "heads": heads, "log_depths": log_depths, "d_min": d_min,
             "d_max": d_max}
    if metric_valid is not None:
      final["metric_valid"] = metric_valid
    if prelim_log_depth is not None:
      final["prelim_log_depth"] = prelim_log_depth
      if return_intermediates:
        record["prelim_logit"] = unflat(prelim_logit)
        record["prelim_log_depth"] = unflat(prelim_log_depth)
        record["prompt_refiner"] = {k: unflat(a) for k, a in refiner_aux.items()}
    if refine:
      new_min, new_max = depth_range.refine_depth_range(jnp.exp(log_depths[0]), d_min, d_max)
      if self._form == "release":
        # The release keeps one refined range per clip: min of the mins, max of the maxes.
        new_min = jnp.repeat(jnp.min(new_min.reshape(b, t), axis=1), t)
        new_max = jnp.repeat(jnp.max(new_max.reshape(b, t), axis=1), t)
      carry = (new_min, new_max)
    return carry, (record, final)

  @staticmethod
  def _paper_refiner_prompts(inputs: Mapping[str, Any], d_min: Array, d_max: Array
                             ) -> tuple[Array, Array]:
    """The paper form's refiner prompts: (logits, masks) [B*T,H,W,2] of the reference and
    transferred prompts (`ref_prompt`, `transferred_prompt` of `inputs`, metres, 0 = none)
    with `depth_bins.depth_to_logit` and this pass's range [B*T], the mapping the decoder's
    logits use, so the refiner's residuals live in the prediction's space."""
    ref_prompt = inputs["ref_prompt"]
    transferred = inputs.get("transferred_prompt")
    if transferred is None:
      transferred = jnp.zeros_like(ref_prompt)
    prompts = jnp.stack([ref_prompt, transferred], -1).astype(jnp.float32)  # [B*T,H,W,2]
    masks = jnp.isfinite(prompts) & (prompts > 0)
    prompts = jnp.where(masks, prompts, 0.0)
    logits = depth_bins.depth_to_logit(prompts, d_min[:, None, None, None],
                                       d_max[:, None, None, None])
    return logits, masks.astype(jnp.float32)

  def _refine(self, prelim_logit: Array, path_1: Array, prompt_logits: Array,
              prompt_masks: Array, t: int):
    """The prompt refiner on s0 (RELEASE.md §5.7).

    Args:
      prelim_logit: [B*T,H,W] float32, the decoder's s0 logit.
      path_1: [B*T,H/2,W/2,F] the decoder's finest fusion features.
      prompt_logits, prompt_masks: [B*T,H,W,2] (reference, transferred) prompts in the
        logit space of the prediction and their 0/1 validity.

    Returns:
      (refined [B*T,H,W], the refiner's aux).
    """
    args = (prelim_logit, path_1.astype(jnp.float32), prompt_logits.astype(jnp.float32),
            prompt_masks.astype(jnp.float32))
    if "decoder" in self._remat:
      # Full-resolution activations like the decoder's heads: one frame at a time.
      return layers.call_per_frame_remat(self.prompt_refiner, args, t,
                                         fn=lambda mdl, a: mdl(*a))
    return self.prompt_refiner(*args)

  @staticmethod
  def _frame_ranges(batch: Mapping[str, Array], b: int, t: int) -> jax.Array:
    """The clip's `depth_range [B,2]` repeated for each of its T frames: [B*T, 2]."""
    ranges = jnp.asarray(batch[batch_lib.DEPTH_RANGE], jnp.float32)
    if ranges.shape != (b, 2):
      raise ValueError(f"batch['depth_range']: expected shape [{b},2], found {ranges.shape}")
    return jnp.repeat(ranges, t, axis=0)


def build_model(model_config: ml_collections.ConfigDict) -> DriveMVS:
  """The model for a config (frozen so that the module is hashable)."""
  return DriveMVS(ml_collections.FrozenConfigDict(model_config))


def init_variables(model: DriveMVS, batch: Mapping[str, Array], rng: jax.Array):
  """Initial variables (`params`, `batch_stats`) for a batch's shapes (eval-mode forward)."""
  return model.init({"params": rng, "dropout": rng}, batch, train=False)


def example_batch(model_config: ml_collections.ConfigDict, *, batch_size: int = 1,
                  frames: int = 1, views: int = 2, image_hw: tuple[int, int] = (64, 64)
                  ) -> dict[str, np.ndarray]:
  """A valid batch of the given shapes (grey images, identity-rotation cameras 1 m apart, no
  prompts): for `init`, shape inference and compile-only analyses. Parameter shapes do not
  depend on these sizes."""
  del model_config  # the batch contract is the same for every variant
  b, t, v, (h, w) = batch_size, frames, views, image_hw
  K = np.array([[0.8 * w, 0, w / 2], [0, 0.8 * w, h / 2], [0, 0, 1]], np.float32)
  cam_T_world = np.broadcast_to(np.eye(4, dtype=np.float32), (b, t, v, 4, 4)).copy()
  cam_T_world[..., 0, 3] = -np.arange(v, dtype=np.float32)  # view j at x = j metres
  return {
      batch_lib.IMAGES: np.full((b, t, v, h, w, 3), 0.5, np.float32),
      batch_lib.K: np.broadcast_to(K, (b, t, v, 3, 3)).copy(),
      batch_lib.CAM_T_WORLD: cam_T_world,
      batch_lib.VIEW_VALID: np.ones((b, t, v), bool),
      batch_lib.PROMPT: np.zeros((b, t, v, h, w), np.float32),
      batch_lib.DEPTH_RANGE: np.tile(np.array([[0.5, 50.0]], np.float32), (b, 1)),
  }
