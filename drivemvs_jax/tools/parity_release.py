"""Parity of the release form with the DriveMVS release's full-model vectors (vectors README R.9).

    python -m drivemvs_jax.tools.parity tests/data/release_full_model_public.safetensors \
        tests/data/release_full_model_modes_public.safetensors \
        tests/data/release_full_model_n2_public.safetensors \
        tests/data/release_depth_range_public.safetensors

The release's `depth_range` set (R.9.5) runs `models.depth_range.release_depth_range` alone.
The other component sets are checked by their tests (`COMPONENT_TESTS`); the tool names them.

The sample files (`set` = `full_model` with a `release` metadata field, `full_model_modes`,
`full_model_n2`) carry inputs, outputs and intermediates; their weights are in the file their
`params_file` metadata names (next to them), converted once by `convert.release.
convert_release`. The model is the `release_vectors` variant with the widths, depth, heads,
planes and feature sizes of the file's `config`; it runs the release's test call: its
in-graph range (`depth_range_mode="release"`), no refinement pass, T = `num_frames`. The
modes file's prompt modes are applied to the stored (full) inputs here, as the release's
`apply_prompt_mode`: `cur_only` zeroes the source prompts, `src_only` the reference one,
`none` both.

Tolerances (`TOL`), |got - ref| <= atol + rtol |ref|, at about 10x the float32 error measured
on the public files (XLA:CPU): token / feature outputs and intermediates 2e-4, the decoder's
feature maps 4e-4, cost volumes and the hint MLP's input / output 1e-4, logits and log depths
7e-5, sky 2e-5 (all absolute); depths 5e-5 relative, ranges and depth planes 5e-6 relative;
transfer, hints, masks exact. Exclusions: `lowest_cost` outside near ties (top-1 / top-2
costs within 1e-4); `depth_masked` where |sky - 0.5| > 1e-4; the refined logits outside
`fragile_density_mask`; transferred samples within 1e-4 px of a pixel border may move by a
pixel (none does in the public files). Frames whose largest source translation is below 1 cm
are near-stationary and get R.10's looser tolerances.
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from drivemvs_jax.convert import common
from drivemvs_jax.convert import release as convert_release
from drivemvs_jax.geometry import cameras
from drivemvs_jax.models import cost_volume as cost_volume_lib
from drivemvs_jax.models import depth_range as depth_range_lib
from drivemvs_jax.models import drivemvs
from drivemvs_jax.models import variants
from drivemvs_jax.tools import parity
from drivemvs_jax.tools.parity import Check, Tol, compare, exact

# Release sample sets (header `set`), with the weights file they name in `params_file`.
SAMPLE_SETS = ("full_model", "full_model_modes", "full_model_n2")
WEIGHTS_SET = "full_model_weights"
# The title line of a weights file, which `file_checks` returns with no checks.
WEIGHTS_ONLY = ("\n   weights only (no inputs): checked through the sample files that name it "
                "in 'params_file'")
DEPTH_RANGE_SET = "depth_range"  # `estimate_depth_range` alone (R.9.5), also run here
# The component sets and the tests that check them.
COMPONENT_TESTS = {
    "cv_encoder": "tests/models/test_release_cv_encoder.py",
    "hint_cost_volume": "tests/models/test_release_hint_cost_volume.py",
    "motion_module": "tests/models/test_release_temporal.py",
    "temporal_dpt_head": "tests/models/test_release_temporal.py",
    "prompt_encoder": "tests/models/test_release_prompt_encoder.py",
    "prompt_refiner": "tests/models/test_prompt_refiner.py",
    "prompt_transfer": "tests/geometry/test_prompt_transfer.py",
    "temporal_metrics": "tests/test_metrics.py",
}
MODES = ("both", "cur_only", "src_only", "none")

# About 10x the float32 error the release form measures on the public release files (XLA:CPU,
# every mode, rounded up to one significant digit; as `parity.TOL`), the measured max |err|
# (max relative error for the rtol entries; the tensor that sets it) beside each. The
# near-stationary entries are R.10's (no public frame is near-stationary).
TOL = {
    # 1.4e-5 (cv_encoder/block11/patch_tokens; matching features 1.1e-5, mono tokens 4.2e-6,
    # prompt tokens 7.2e-6)
    "features": Tol(2e-4, 0.0),
    "decoder_features": Tol(4e-4, 0.0),  # 3.6e-5 (decoder/path_1 and path_2, |ref| ~ 30)
    # 9.2e-6 (none/cost_volume/with_hints; hint MLP input 5.5e-6, output 1.7e-6)
    "cost_volume": Tol(1e-4, 0.0, (1e-2, 1e-4)),
    "logits": Tol(7e-5, 0.0, (1e-3, 0.0)),  # 6.4e-6 (none/log_depth_pred_s0; refined 5.5e-6)
    "depth": Tol(0.0, 5e-5, (0.0, 1e-3)),  # 4.4e-6 relative (depth_masked_pred_s0)
    "sky": Tol(2e-5, 0.0),  # 1.6e-6 (src_only/sky_pred_s0)
    "range": Tol(0.0, 5e-6),  # 4.7e-7 relative (none/cost_volume/depth_planes_bd)
    "poses": parity.TOL["poses"],  # 0 (relative_poses/*: the same float32 products)
}
BORDER_PX = 1e-4  # transferred samples this close to a pixel border may land one pixel off
FRAGILE_DENSITY = 1e-6  # the refiner's upsampled densities in (0, this) are "fragile" (R.10)


def is_release_file(vf: common.VectorFile) -> bool:
  """A file of the release's sets (its metadata names the release)."""
  return "release" in vf.metadata


def release_model_config(vf: common.VectorFile) -> ml_collections.ConfigDict:
  """The `release_vectors` config with the sizes of the file's `config` metadata."""
  conf = vf.metadata["config"]
  widths = conf["reduced_widths"]
  cfg = variants.model_config("release_vectors")
  for part in (cfg.mono, cfg.combiner):
    part.embed_dim = int(widths["vit_embed_dim"])
    part.depth = int(widths["vit_depth"])
    part.num_heads = int(widths["vit_num_heads"])
    part.mlp_ratio = float(widths["vit_mlp_ratio"])
  cfg.patch_embed.num_ch_outs = tuple(int(c) for c in widths["cv_patch_embed_num_ch_outs"])
  cfg.patch_embed.num_ch_proj = tuple(int(c) for c in widths["cv_patch_embed_num_ch_proj"])
  cfg.decoder.features = int(widths["dpt"]["features"])
  cfg.decoder.out_channels = tuple(int(c) for c in widths["dpt"]["out_channels"])
  cfg.prompt_encoder.stage_channels = tuple(int(c) for c in widths["prompt_encoder_channels"])
  cfg.prompt_refiner.hidden = int(widths["prompt_refiner_hidden"])
  cfg.matching.feature_dim = int(conf["matching_feature_dims"])
  cfg.num_planes = int(widths.get("matching_num_depth_bins", conf["matching_num_depth_bins"]))
  if float(conf["prediction_scale"]) != 1.0 or float(conf["matching_scale"]) != 0.25:
    raise ValueError(f"release vectors: prediction_scale {conf['prediction_scale']} / "
                     f"matching_scale {conf['matching_scale']}: only 1.0 / 0.25 are built")
  for key in ("disable_prompt_hints", "disable_prompt_tokens", "disable_prompt_refiner",
              "disable_prompt_transfer"):
    if conf.get(key):
      raise ValueError(f"release vectors: config {key}=true is not built by this tool")
  return cfg


def weights_path(path: Any, vf: common.VectorFile) -> pathlib.Path:
  """The weights file a sample file names (`params_file`, in the same folder)."""
  name = vf.metadata.get("params_file")
  if not name:
    raise KeyError(f"{path}: header metadata has no 'params_file' (the release weights file)")
  return pathlib.Path(path).parent / name


@functools.lru_cache(maxsize=None)
def _convert_cached(weights_file: str, config_key: str,
                    config: ml_collections.FrozenConfigDict):
  del config_key
  from drivemvs_jax.convert import __main__ as convert_cli  # pylint: disable=g-import-not-at-top
  weights = common.load_vector_file(weights_file)
  template = convert_cli.template_variables(ml_collections.ConfigDict(config), 0, real=())
  return convert_release.convert_release(weights.params, template=template)


def convert_weights(weights_file: Any, config: ml_collections.ConfigDict
                    ) -> tuple[dict[str, Any], common.ConversionReport]:
  """(variables, report) of a release weights file for `config` (cached per file/config)."""
  frozen = ml_collections.FrozenConfigDict(config)
  return _convert_cached(str(pathlib.Path(weights_file).resolve()),
                         parity._freeze(frozen), frozen)  # pylint: disable=protected-access


@functools.lru_cache(maxsize=None)
def _forward(config_key: str, config: ml_collections.FrozenConfigDict):
  del config_key
  model = drivemvs.DriveMVS(config)
  return jax.jit(lambda v, batch: model.apply(v, batch, depth_range_mode="release",
                                              return_intermediates=True))


def release_batch(vf: common.VectorFile, mode: str = "both") -> dict[str, np.ndarray]:
  """The release inputs (B*T flattened frames, K sources) as a DriveMVS batch [B,T,V,...].

  Images back to [0, 1] channels-last; K of view 0 from `K_s0`, of the sources from
  `K_matching` rows 0-1 x 4 (exact, and inverted exactly to the file's `invK_s0`); the
  file's `world_T_cam` in the batch (`drivemvs.WORLD_T_CAM`); prompts with `mode` applied.
  """
  if mode not in MODES:
    raise ValueError(f"prompt mode {mode!r}: expected one of {MODES}")
  inp = vf.inputs
  t = int(inp["num_frames"])
  bt, n = inp["src/image_b3hw"].shape[:2]
  if bt % t:
    raise ValueError(f"release vectors: {bt} frames are not clips of num_frames={t}")
  b = bt // t
  images = np.concatenate([inp["cur/image_b3hw"][:, None], inp["src/image_b3hw"]], axis=1)
  images = parity.unnormalize_images(parity.nchw_to_nhwc(images))  # [BT, V, H, W, 3]
  h, w = images.shape[2:4]
  src_K = inp["src/K_matching_b44"][..., :3, :3].copy()
  src_K[..., :2, :] *= np.float32(1.0 / drivemvs.MATCHING_SCALE)
  K = np.concatenate([inp["cur/K_s0_b44"][:, None, :3, :3], src_K], axis=1)
  stack = lambda key: np.concatenate([inp[f"cur/{key}"][:, None], inp[f"src/{key}"]], axis=1)
  prompt = stack("sparse_prompt_b1hw")[:, :, 0].copy()  # [BT, V, H, W]
  if mode in ("src_only", "none"):
    prompt[:, 0] = 0.0
  if mode in ("cur_only", "none"):
    prompt[:, 1:] = 0.0
  clip = lambda x: np.ascontiguousarray(x.reshape((b, t) + x.shape[1:]), np.float32)
  return {
      "images": clip(images),
      "K": clip(K),
      "cam_T_world": clip(stack("cam_T_world_b44")),
      drivemvs.WORLD_T_CAM: clip(stack("world_T_cam_b44")),
      "view_valid": np.ones((b, t, n + 1), bool),
      "prompt": clip(prompt),
  }


def near_stationary(vf: common.VectorFile) -> np.ndarray:
  """[B*T] bool: the frame's largest source-to-reference translation is below 1 cm."""
  inp = vf.inputs
  rel = (inp["cur/cam_T_world_b44"].astype(np.float64)[:, None]
         @ inp["src/world_T_cam_b44"].astype(np.float64))
  return np.max(np.linalg.norm(rel[..., :3, 3], axis=-1), axis=1) < parity.NEAR_STATIONARY_M


@dataclasses.dataclass
class ReleaseRun:
  """The release form on one sample file in one prompt mode (arrays flattened to [B*T, ...])."""
  vf: common.VectorFile
  mode: str
  config: ml_collections.ConfigDict
  variables: dict[str, Any]
  report: common.ConversionReport
  batch: dict[str, np.ndarray]
  out: dict[str, Any]
  stationary: np.ndarray


def run_release(vf: common.VectorFile, mode: str = "both", *,
                weights_file: Any = None, path: Any = None,
                variables: dict[str, Any] | None = None, dtype: str = "float32"
                ) -> ReleaseRun:
  """Converts the file's weights (cached) and runs the release form on its inputs.

  Args:
    vf: a release sample file.
    mode: prompt mode applied to the inputs.
    weights_file: the weights file; default: the file's `params_file` next to `path`.
    path: where `vf` was read from (to find its weights file).
    variables: run these instead of the converted weights (e.g. a perturbed copy).
    dtype: the model's compute dtype (`model.dtype`; the parameters stay float32).
  """
  cfg = release_model_config(vf)
  if weights_file is None:
    if path is None:
      raise ValueError("run_release: pass the sample file's path or weights_file")
    weights_file = weights_path(path, vf)
  converted, report = convert_weights(weights_file, cfg)
  cfg.dtype = dtype  # after the conversion: its template and cache do not depend on it
  frozen = ml_collections.FrozenConfigDict(cfg)
  fn = _forward(parity._freeze(frozen), frozen)  # pylint: disable=protected-access
  batch = release_batch(vf, mode)
  out = jax.tree.map(np.asarray, fn(variables if variables is not None else converted, batch))
  flat = lambda x: np.asarray(x).reshape((-1,) + np.asarray(x).shape[2:])
  out = jax.tree.map(flat, out)
  return ReleaseRun(vf, mode, cfg, variables if variables is not None else converted, report,
                    batch, out, near_stationary(vf))


@functools.lru_cache(maxsize=None)
def _cost_volume_fn(num_planes: int, hints: bool):
  model = cost_volume_lib.CostVolume(num_planes, pacv=False, hints=hints)
  return jax.jit(lambda v, *a, **k: model.apply(v, *a, return_metadata=True, **k))


def cost_volume_views(run: ReleaseRun) -> dict[str, np.ndarray]:
  """The model's cost volume re-run as a module on the model's own inputs: without hints
  (the release's `cost_volume/without_hints`, a second call without `prompt_hints`) and with
  hints and the per-plane hint MLP input / output."""
  aux = run.out["aux"]
  feats = aux["matching_feats"]  # [BT, V, h, w, C]
  K_match = cameras.scale_intrinsics(jnp.asarray(run.batch["K"].reshape((-1,) + run.batch[
      "K"].shape[2:])), drivemvs.MATCHING_SCALE, drivemvs.MATCHING_SCALE)
  bt, v = feats.shape[:2]
  args = (feats[:, 0], feats[:, 1:], jnp.linalg.inv(K_match[:, 0]), K_match[:, 1:],
          aux["src_T_ref"], aux["ref_T_src"], np.ones((bt, v - 1), bool),
          run.out["depth_range"][:, 0], run.out["depth_range"][:, 1])
  params = run.variables["params"]["cost_volume"]
  num_planes = run.config.num_planes
  plain = {k: p for k, p in params.items() if not k.startswith("hint_")}
  without, _ = _cost_volume_fn(num_planes, False)({"params": plain}, *args)
  with_hints, meta = _cost_volume_fn(num_planes, True)(
      {"params": params}, *args, prompts=aux["prompts_low"],
      transferred_prompts=aux["transferred_low"])
  return {"without_hints": np.asarray(without), "with_hints": np.asarray(with_hints),
          "hint_input": np.asarray(meta["hint_input"]),
          "hint_output": np.asarray(meta["hint_output"])}


def _nchw(x: np.ndarray) -> np.ndarray:
  """[B, ..., H, W, C] -> [B, ..., C, H, W] (ours into the release layout)."""
  return np.moveaxis(np.asarray(x), -1, -3)


def _border_samples(vf: common.VectorFile, run: ReleaseRun) -> np.ndarray:
  """[B*T, H, W] bool: reference pixels a transferred sample within BORDER_PX of a pixel
  border may land on or leave (its pixel and the neighbours across that border)."""
  inp = vf.inputs
  h, w = inp["cur/sparse_prompt_b1hw"].shape[-2:]
  src = run.batch["prompt"].reshape((-1,) + run.batch["prompt"].shape[2:])[:, 1:]
  K = run.batch["K"].reshape((-1,) + run.batch["K"].shape[2:])
  ref_T_src = run.out["aux"]["ref_T_src"].astype(np.float64)
  mask = np.zeros((src.shape[0], h, w), bool)
  bi, ni, vi, ui = np.nonzero(src > 0)
  z = src[bi, ni, vi, ui].astype(np.float64)
  pix = np.stack([ui + 0.5, vi + 0.5, np.ones_like(z)], -1)
  p = np.einsum("sij,sj->si", np.linalg.inv(K[bi, 1 + ni].astype(np.float64)), pix) * z[:, None]
  p = np.einsum("sij,sj->si", ref_T_src[bi, ni, :3, :3], p) + ref_T_src[bi, ni, :3, 3]
  q = np.einsum("sij,sj->si", K[bi, 0].astype(np.float64), p)
  keep = q[:, 2] > 0.01
  x, y = q[keep, 0] / q[keep, 2], q[keep, 1] / q[keep, 2]
  near = (np.abs(x - np.round(x)) < BORDER_PX) | (np.abs(y - np.round(y)) < BORDER_PX)
  for b, xs, ys in zip(bi[keep][near], x[near], y[near]):
    for dx in (-1, 0):
      for dy in (-1, 0):
        u, v = int(np.floor(xs + 0.5)) + dx, int(np.floor(ys + 0.5)) + dy
        if 0 <= u < w and 0 <= v < h:
          mask[b, v, u] = True
  return mask


def release_checks(run: ReleaseRun, prefix: str = "", tol: Mapping[str, Tol] = TOL
                   ) -> list[Check]:
  """Every output and intermediate of the run's mode (names under `prefix`, e.g. 'none/')."""
  vf, out = run.vf, run.out
  ref_out = {k[len(prefix):]: v for k, v in vf.outputs.items() if k.startswith(prefix)}
  ref = {k[len(prefix):]: v for k, v in vf.intermediates.items() if k.startswith(prefix)}
  aux = out["aux"]
  rec = aux["passes"][-1]
  st = run.stationary
  checks: list[Check] = []

  def cmp(name, got, want, key, **kw):
    checks.append(compare(prefix + name, got, want, tol[key], stationary=st, **kw))

  # Outputs.
  for i in range(4):
    sfx = f"_s{i}_b1hw"
    if "log_depth_pred" + sfx in ref_out:
      cmp("log_depth_pred" + sfx, out["log_depth_scales"][i], ref_out["log_depth_pred" + sfx][:, 0],
          "logits")
    if "depth_pred" + sfx in ref_out:
      cmp("depth_pred" + sfx, out["depth_scales"][i], ref_out["depth_pred" + sfx][:, 0], "depth")
    if "sky_pred" + sfx in ref_out:
      sky_ref = ref_out["sky_pred" + sfx][:, 0]
      cmp("sky_pred" + sfx, out["sky_prob"][i], sky_ref, "sky")
    if "depth_masked_pred" + sfx in ref_out:
      cmp("depth_masked_pred" + sfx, out["depth_masked_scales"][i],
          ref_out["depth_masked_pred" + sfx][:, 0], "depth",
          where=np.abs(ref_out["sky_pred" + sfx][:, 0] - 0.5) > parity.SKY_MARGIN,
          note="|sky-0.5| <= 1e-4 skipped")
  cmp("log_depth_pred_prelim_b1hw", out["prelim_log_depth"],
      ref_out["log_depth_pred_prelim_b1hw"][:, 0], "logits")
  if "depth_pred_prelim_b1hw" in ref_out:
    cmp("depth_pred_prelim_b1hw", out["prelim_depth"], ref_out["depth_pred_prelim_b1hw"][:, 0],
        "depth")
  cost_ref = ref.get("cost_volume/with_hints")
  top2 = np.sort(cost_ref, axis=1)[:, -2:]
  clear = (top2[:, 1] - top2[:, 0]) > parity.NEAR_TIE
  flips = np.where(st, parity.NEAR_STATIONARY_FLIPS, 0.0)
  for name, got in (("lowest_cost_bhw", aux["lowest_cost"]),
                    ("cost_volume/lowest_cost_bhw", aux["lowest_cost"])):
    table = ref_out if name == "lowest_cost_bhw" else ref
    if name in table:
      cmp(name, got, table[name], "range", where=clear, max_bad_fraction=flips,
          note="as a plane, near ties skipped")
  checks.append(exact(prefix + "overall_mask_bhw", aux["overall_mask"].astype(np.float32),
                      ref_out["overall_mask_bhw"]))
  for j, name in enumerate(("min_depth", "max_depth")):
    cmp(name, out["depth_range"][:, j], ref_out[name].reshape(-1), "range")

  # Poses, encoders.
  for ours, theirs in (("src_T_ref", "src_cam_T_cur_cam"), ("ref_T_src", "cur_cam_T_src_cam")):
    cmp(f"relative_poses/{theirs}", aux[ours], ref[f"relative_poses/{theirs}"], "poses")
  if "matching/cur_feats_bchw" in ref:
    cmp("matching/cur_feats_bchw", _nchw(aux["matching_feats"][:, 0]),
        ref["matching/cur_feats_bchw"], "features")
  layers = run.config.mono.layers
  for (patch, cls), i in zip(aux["mono_feats"], layers):
    for kind, got in (("patch_tokens", patch), ("cls_token", cls)):
      name = f"mono/layer{i:02d}/{kind}"
      if name in ref:
        cmp(name, got, ref[name], "features")

  # Prompts and the depth range.
  transfer = aux["transferred_prompt"]
  border = _border_samples(vf, run)
  checks.append(compare(prefix + "prompts/transfer_b1hw", transfer,
                        ref["prompts/transfer_b1hw"][:, 0], Tol(0.0, 0.0), where=~border,
                        note="samples within 1e-4 px of a pixel border skipped"))
  low, tlow = aux["prompts_low"][:, 0], aux["transferred_low"]
  for name, got in (("cur_depth_b1hw", low), ("cur_mask_b1hw", (low > 0)),
                    ("src_depth_bk1hw", tlow), ("src_mask_bk1hw", (tlow > 0))):
    want = ref[f"prompts/hints/{name}"]
    want = want[:, 0] if name.startswith("cur") else want[:, :, 0]
    checks.append(exact(prefix + f"prompts/hints/{name}", np.asarray(got, np.float32), want))
  rule = aux["depth_range_rule"]
  for name in ("heuristic_min_per_frame", "heuristic_max_per_frame"):
    cmp(f"depth_range/{name}", rule[name], ref[f"depth_range/{name}"], "range")
  has = np.isfinite(ref["depth_range/prompt_min_per_clip"])
  for name in ("prompt_min_per_clip", "prompt_max_per_clip"):
    checks.append(exact(prefix + f"depth_range/{name} is NaN", np.isnan(rule[name]), ~has))
    checks.append(compare(prefix + f"depth_range/{name}", np.where(has, rule[name], 0.0),
                          np.where(has, ref[f"depth_range/{name}"], 0.0), tol["range"],
                          note="clips without a prompt: NaN, checked above"))
  checks.append(exact(prefix + "depth_range/has_prompt_per_clip",
                      rule["has_prompt_per_clip"].astype(np.float32),
                      ref["depth_range/has_prompt_per_clip"]))
  for name in ("min_depth", "max_depth"):
    j = 0 if name == "min_depth" else 1
    cmp(f"depth_range/{name}", out["depth_range"][:, j], ref[f"depth_range/{name}"], "range")

  # Cost volume.
  views = cost_volume_views(run)
  cmp("cost_volume/with_hints", np.moveaxis(rec["cost_volume"], -1, 1), cost_ref, "cost_volume")
  if "cost_volume/without_hints" in ref:
    cmp("cost_volume/without_hints", np.moveaxis(views["without_hints"], -1, 1),
        ref["cost_volume/without_hints"], "cost_volume")
  cmp("cost_volume/depth_planes_bd", rec["depth_planes"], ref["cost_volume/depth_planes_bd"],
      "range")
  for kind in ("input", "output"):
    name = f"cost_volume/hint_mlp/plane16_{kind}_bkhw{6 if kind == 'input' else 2}"
    if name in ref:
      cmp(name, views[f"hint_{kind}"][:, :, 16], ref[name], "cost_volume")

  # Prompt tokens and the CV encoder.
  if "prompt_tokens_in_b4hw" in ref:
    tokens_in, want = _nchw(rec["prompt_tokens_in"]), ref["prompt_tokens_in_b4hw"]
    cmp("prompt_tokens_in_b4hw[logits]", tokens_in[:, 0::2], want[:, 0::2], "features")
    checks.append(exact(prefix + "prompt_tokens_in_b4hw[masks]", tokens_in[:, 1::2],
                        want[:, 1::2]))
  cmp("cv_encoder/prompt_embed/tokens", rec["metric_tokens"], ref["cv_encoder/prompt_embed/tokens"],
      "features")
  checks.append(exact(prefix + "cv_encoder/prompt_embed/token_mask",
                      rec["metric_valid"].astype(np.float32),
                      ref["cv_encoder/prompt_embed/token_mask"]))
  for name, got in (("cv_encoder/patch_embed_tokens", rec["cv_patch_embed_tokens"]),
                    ("cv_encoder/block00_input", rec["cv_block0_input"])):
    if name in ref:
      cmp(name, got, ref[name], "features")
  for blk in run.config.combiner.fuse_blocks:
    for theirs, ours in (("mono_fuser_out", "fuser_out"), ("prompt_fuser_out",) * 2,
                         ("fused_tokens",) * 2):
      name = f"cv_encoder/{theirs}/before_block{blk:02d}"
      if name in ref:
        cmp(name, rec[f"{ours}/before_block{blk:02d}"], ref[name], "features")
  for (patch, cls), blk in zip(rec["cv_outputs"], run.config.combiner.output_blocks):
    for kind, got in (("patch_tokens", patch), ("cls_token", cls)):
      name = f"cv_encoder/block{blk:02d}/{kind}"
      if name in ref:
        cmp(name, got, ref[name], "features")

  # Decoder (the release's names: `layer{k}_rn` for our `layer_{k}_rn`).
  dec = rec["decoder"]
  for name in sorted(k for k in ref if k.startswith("decoder/")):
    key = name[len("decoder/"):]
    if key.endswith("_rn"):
      key = f"layer_{key[len('layer'):-len('_rn')]}_rn"
    cmp(name, _nchw(dec[key]), ref[name], "decoder_features")
  for i in range(4):
    name = f"decoder_raw/log_depth_pred_s{i}_b1hw"
    if name in ref:
      got = rec["prelim_logit"] if i == 0 else rec["depth_logits"][i]
      cmp(name, got, ref[name][:, 0], "logits")

  # Refiner.
  densities = np.asarray(rec["prompt_refiner"]["pyramid_densities"], np.float64) ** 2
  fragile = np.any((densities > 0) & (densities < FRAGILE_DENSITY), axis=-1)
  if "prompt_refiner/fragile_density_mask_b1hw" in ref:
    checks.append(exact(prefix + "prompt_refiner/fragile_density_mask_b1hw",
                        fragile.astype(np.float32),
                        ref["prompt_refiner/fragile_density_mask_b1hw"][:, 0]))
    fragile = fragile | (ref["prompt_refiner/fragile_density_mask_b1hw"][:, 0] > 0)
  cmp("prompt_refiner/refined_logits_b1hw", rec["depth_logits"][0],
      ref["prompt_refiner/refined_logits_b1hw"][:, 0], "logits", where=~fragile,
      note="fragile densities skipped")
  _check_nothing_left_out(vf, prefix, checks)
  return checks


def _check_nothing_left_out(vf: common.VectorFile, prefix: str, checks: list[Check]) -> None:
  """Raises if a tensor of the file (under `prefix`) has no row."""
  names = {c.name.split("[")[0].removesuffix(" is NaN") for c in checks}
  stored = [k for k in list(vf.intermediates) + list(vf.outputs) if k.startswith(prefix)]
  missing = [k for k in stored if k not in names]
  if missing:
    raise KeyError(f"parity: tensors of the release '{vf.metadata.get('set')}' file without a "
                   f"check: {missing}")


def depth_range_checks(vf: common.VectorFile, tol: Mapping[str, Tol] = TOL) -> list[Check]:
  """`release_depth_range` against the release's `estimate_depth_range` (R.9.5: modes auto
  and prompt, which are the same rule, and heuristic, which never reads prompts)."""
  inp = vf.inputs
  t = int(inp["num_frames"])
  src_T_ref = inp["src/cam_T_world_b44"] @ inp["cur/world_T_cam_b44"][:, None]
  src_fx = inp["src/K_matching_b44"][:, 0, 0, 0] * np.float32(1.0 / drivemvs.MATCHING_SCALE)
  width = inp["cur/image_b3hw"].shape[-1]
  cur, transfer = inp["prompts/cur_b1hw"][:, 0], inp["prompts/transfer_b1hw"][:, 0]
  fn = jax.jit(depth_range_lib.release_depth_range, static_argnums=(2, 5))
  checks: list[Check] = []
  for mode in ("auto", "prompt", "heuristic"):
    prompts = (cur, transfer) if mode != "heuristic" else (np.zeros_like(cur),) * 2
    d_min, d_max, rule = jax.tree.map(np.asarray, fn(src_T_ref, src_fx, width, *prompts, t))
    checks.append(compare(f"{mode}/min_depth", d_min, vf.outputs[f"{mode}/min_depth"],
                          tol["range"]))
    checks.append(compare(f"{mode}/max_depth", d_max, vf.outputs[f"{mode}/max_depth"],
                          tol["range"]))
    if mode == "auto":
      ref = vf.intermediates
      for name in ("heuristic_min_per_frame", "heuristic_max_per_frame"):
        checks.append(compare(name, rule[name], ref[name], tol["range"]))
      has = np.isfinite(ref["prompt_min_per_clip"])
      for name in ("prompt_min_per_clip", "prompt_max_per_clip"):
        checks.append(exact(f"{name} is NaN", np.isnan(rule[name]), ~has))
        checks.append(compare(name, np.where(has, rule[name], 0.0),
                              np.where(has, ref[name], 0.0), tol["range"],
                              note="clips without a prompt: NaN, checked above"))
      checks.append(exact("has_prompt_per_clip", rule["has_prompt_per_clip"].astype(np.float32),
                          ref["has_prompt_per_clip"]))
  _check_nothing_left_out(vf, "", checks)
  return checks


def file_modes(vf: common.VectorFile) -> list[tuple[str, str]]:
  """(mode, key prefix) pairs a sample file holds."""
  name = vf.metadata.get("set")
  if name == "full_model_modes":
    return [(m, f"{m}/") for m in vf.metadata["build"]["modes"]]
  return [(vf.metadata["build"].get("mode", "both"), "")]


def file_checks(path: Any, vf: common.VectorFile | None = None, tol: Mapping[str, Tol] = TOL
                ) -> tuple[str, list[Check]]:
  """(title, checks) of one release vector file (every mode it holds), at `tol`."""
  vf = common.load_vector_file(path) if vf is None else vf
  name = vf.metadata.get("set")
  title = (f"== {path}: release set={name} ({vf.metadata.get('release')}) "
           f"variant={vf.metadata.get('variant')} seed={vf.metadata.get('seed')}")
  if name == WEIGHTS_SET:  # nothing to run on its own: no checks, not a failure
    return title + WEIGHTS_ONLY, []
  if name == DEPTH_RANGE_SET:
    return title + "\n   models.depth_range.release_depth_range", depth_range_checks(vf, tol)
  if name not in SAMPLE_SETS:
    where = COMPONENT_TESTS.get(name)
    raise ValueError(f"{path}: release set {name!r}: this tool runs the release sets "
                     f"{SAMPLE_SETS + (DEPTH_RANGE_SET,)}"
                     + (f"; this one is checked by {where}" if where else ""))
  checks: list[Check] = []
  report = None
  for mode, prefix in file_modes(vf):
    run = run_release(vf, mode, path=path)
    report = run.report
    checks += release_checks(run, prefix, tol)
  title += (f"\n   model=release_vectors (model.form='release') at the file's widths, "
            f"depth_range_mode='release', modes={[m for m, _ in file_modes(vf)]}"
            f"\n   weights: {weights_path(path, vf).name}; conversion: "
            f"{str(report).replace(chr(10), '; ')}")
  return title, checks


__all__ = ["COMPONENT_TESTS", "DEPTH_RANGE_SET", "MODES", "ReleaseRun", "SAMPLE_SETS", "TOL",
           "WEIGHTS_ONLY", "WEIGHTS_SET", "convert_weights", "cost_volume_views",
           "depth_range_checks",
           "file_checks", "file_modes", "is_release_file",
           "release_batch", "release_checks", "release_model_config", "run_release",
           "weights_path"]
