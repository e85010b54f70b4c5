"""Parity of the Flax port with MVSAnywhere's PyTorch reference vectors.

    python -m drivemvs_jax.tools.parity tests/data/*_public.safetensors
    python -m drivemvs_jax.tools.parity tests/data/full_model_public.safetensors --as drivemvs \
        --prompts random
    python -m drivemvs_jax.tools.parity tests/data/release_full_model*_public.safetensors
    python -m drivemvs_jax.tools.parity tests/data/full_model_public.safetensors \
        tests/data/release_full_model*_public.safetensors --dtype bfloat16

For each vector file (layout: /work/shared/vectors/README.md) the header metadata names the
set (`dinov2`, `dpt_head`, `matching_encoder`, `cost_volume`, `full_model`) and the reduced
configuration; sizes, planes, views and the patch grid are read from the file and its tensors,
never assumed. The tool converts `params/` with the project's converters, runs the matching
Flax component on `inputs/`, and prints one table per file: for every output and intermediate
the max abs error, the max rel error (over elements with |ref| >= 1e-3 max|ref|), the
tolerance (`TOL`) and PASS / FAIL. The exit status is 0 only if every row passes.

The DriveMVS release's full-model files (metadata `release`; sets `full_model`,
`full_model_modes`, `full_model_n2`, whose weights are in the file their `params_file` names)
run through the release form (`model.form="release"`) at the file's widths, in every prompt
mode the file holds, at the release tolerances (`tools/parity_release.py`).

`--dtype bfloat16` runs the full-model files (MVSAnywhere's and the release's) with the model
computing in bfloat16 and bounds the error statistics of their outputs (`tools/parity_bf16.py`:
`BF16_TOL`); a release weights file (matched by the glob above) has no checks of its own.

`--as drivemvs` runs a full-model file through DriveMVS with every DriveMVS branch switched on
(`variants.model_config("vectors_drivemvs")`: PACV, prompt encoder, TCC refinements, temporal
layers; T = 1) with the new branches at their zero initialisation; it must reproduce MVSAnywhere
all the same, with `--prompts none` (all prompts invalid) or `--prompts random` (random sparse
LiDAR-like prompts in every view, which zero-initialised branches must ignore).

Tolerances (`TOL`): element-wise |got - ref| <= atol + rtol |ref|, at about 10x the float32
error this port measures on the public files (XLA:CPU), the measured values beside them;
`--tol_scale F` multiplies them all (for another backend, e.g. GPU matmul precision).
Exclusions (README §7): `lowest_cost` is compared as a plane (rtol of the planes) outside near
ties (reference top-1 and top-2 costs within 1e-4); `overall_mask` exactly; `depth_masked` where |sky - 0.5| > 1e-4;
samples whose largest source translation is below 1 cm are "near-stationary" and get the
looser tolerances (and up to 1 % of their `lowest_cost` pixels may change plane).

The tests (tests/models/, tests/tools/) import the helpers below (`compare` / `assert_checks`
and the per-set checkers), and the jitted forwards are cached per configuration, so the tool
and the tests share compilations.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import pathlib
import sys
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from drivemvs_jax import conventions
from drivemvs_jax.convert import common
from drivemvs_jax.convert import mvsanywhere as convert_mvsa
from drivemvs_jax.convert import vit_dpt
from drivemvs_jax.models import cost_volume as cost_volume_lib
from drivemvs_jax.models import dpt
from drivemvs_jax.models import drivemvs
from drivemvs_jax.models import matching_encoder as me
from drivemvs_jax.models import variants
from drivemvs_jax.models import vit

SETS = ("dinov2", "dpt_head", "matching_encoder", "cost_volume", "full_model")
NEAR_TIE = 1e-4  # lowest_cost: skip pixels whose reference top-1 / top-2 costs are this close
SKY_MARGIN = 1e-4  # depth_masked: skip pixels whose reference sky probability is this near 0.5
NEAR_STATIONARY_M = 0.01  # largest source translation of a near-stationary sample
NEAR_STATIONARY_FLIPS = 0.01  # fraction of lowest_cost pixels allowed to change plane there
ROUND_TRIP_ATOL = 1e-6  # images un-normalised to [0, 1] and normalised again by the model


@dataclasses.dataclass(frozen=True)
class Tol:
  """|got - ref| <= atol + rtol |ref| element-wise; `stationary` replaces it for near-stationary
  samples (None: the same)."""
  atol: float
  rtol: float
  stationary: tuple[float, float] | None = None

  def scaled(self, factor: float) -> Tol:
    """Every bound times `factor` (exact comparisons stay exact)."""
    st = None if self.stationary is None else tuple(factor * t for t in self.stationary)
    return Tol(factor * self.atol, factor * self.rtol, st)


# About 10x the float32 error the port measures on the public vector files (XLA:CPU, rounded
# up to one significant digit, never below 1e-6 absolute on O(1) tensors), so that a slip of
# the size of a wrong LayerNorm eps fails (tests/tools/test_mutations.py). Measured max |err|
# (or max relative error for the rtol entries; the tensor that sets it) in the comments. The
# near-stationary entries are the vectors README's (§7, R.10): the public files have no such
# sample to measure. Another backend (GPU matmuls, other thread counts) may need `--tol_scale`.
TOL = {
    "dinov2": Tol(4e-5, 0.0),  # 3.6e-6 (block_output_11; tokens 2.4e-6)
    "dinov2_resize": Tol(9e-6, 0.0),  # 8.6e-7 (pos_embed_interpolated; resized image 4.8e-7)
    "dpt_head": Tol(5e-5, 0.0),  # 4.8e-6 (sky_pred_s0; path_1 3.9e-6, layer_* <= 1.4e-6)
    "matching_encoder": Tol(7e-5, 0.0),  # 6.1e-6 (features; layer1 3.6e-6)
    "matching_feats": Tol(1e-4, 0.0),  # 9.5e-6 (full model matching_feats_cur)
    "cost_volume": Tol(6e-5, 0.0, (2e-4, 1e-4)),  # 5.7e-6 (mlp_output; cost_volume 1.7e-6)
    "mlp_input": Tol(8e-4, 0.0, (1e-3, 1e-4)),  # 7.7e-5 (46 metadata channels, depths in m)
    "depth_planes_set": Tol(0.0, 1e-6),  # 1.6e-7 relative (README §7: about one float32 ulp)
    "pose_distance": Tol(1e-5, 0.0),  # 9.2e-7 (r_measure)
    "poses": Tol(2e-6, 0.0),  # 1.2e-7 (src_cam_T_cur_cam; float32 products of 4x4 poses)
    "tokens": Tol(7e-5, 0.0, (1e-2, 1e-2)),  # 6.2e-6 (CV block11 patch tokens; mono 2.2e-6)
    "full_cost_volume": Tol(2e-4, 0.0, (1e-2, 1e-3)),  # 1.6e-5 (pass0/cost_volume)
    "decoder_raw": Tol(9e-5, 0.0, (1e-2, 1e-2)),  # 8.5e-6 (pass0 sky_pred_s0 logits)
    "depth": Tol(1e-6, 7e-5, (1e-5, 5e-3)),  # 6.6e-6 relative (pass0/depth_pred_s0)
    "log_depth": Tol(4e-5, 0.0, (5e-3, 0.0)),  # 4.0e-6 (log_depth_pred_s0)
    "sky": Tol(2e-5, 0.0, (1e-3, 1e-2)),  # 1.9e-6 (sky_pred_s0)
    # 5.4e-7 relative (lowest_cost as a plane; depth planes 5.0e-7, min / max depth 4.3e-7)
    "range": Tol(0.0, 6e-6, (0.0, 1e-3)),
}


def scaled_tolerances(tol: Mapping[str, Tol], factor: float) -> dict[str, Tol]:
  """`tol` with every entry times `factor` (`--tol_scale`)."""
  if not factor > 0:
    raise ValueError(f"tolerance scale must be > 0, found {factor}")
  return {k: t.scaled(factor) for k, t in tol.items()}


# ------------------------------------------------------------------------------------------
# Comparison.
# ------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Check:
  """One row of a parity table."""
  name: str
  shape: tuple[int, ...]
  max_abs: float
  max_rel: float
  tol: str
  num_bad: int
  num_compared: int
  passed: bool
  note: str = ""


def _max_rel(err: np.ndarray, ref: np.ndarray) -> float:
  """max |err| / |ref| over elements with |ref| >= 1e-3 max |ref| (0 for an all-zero ref)."""
  mag = np.abs(ref)
  if mag.size == 0 or mag.max() == 0:
    return 0.0
  sel = mag >= 1e-3 * mag.max()
  return float(np.max(err[sel] / mag[sel]))


def compare(name: str, got: Any, ref: Any, tol: Tol, *, stationary: np.ndarray | None = None,
            where: np.ndarray | None = None, max_bad_fraction: np.ndarray | float = 0.0,
            note: str = "") -> Check:
  """Compares `got` with `ref` (same shape) element-wise.

  Args:
    name: row name.
    got, ref: arrays; compared in float64.
    tol: the tolerance; its `stationary` entry applies to samples flagged in `stationary`.
    stationary: optional [B] bool (axis 0 of the arrays is the sample).
    where: optional bool mask broadcastable to the arrays: only these elements are compared.
    max_bad_fraction: per-sample fraction of compared elements allowed to fail ([B] or scalar).
    note: appended to the row (e.g. how many elements an exclusion skipped).
  """
  got = np.asarray(got, np.float64)
  ref = np.asarray(ref, np.float64)
  if got.shape != ref.shape:
    return Check(name, tuple(ref.shape), float("nan"), float("nan"), "", -1, 0, False,
                 f"shape {tuple(got.shape)} != reference {tuple(ref.shape)}")
  atol = np.full(ref.shape, tol.atol)
  rtol = np.full(ref.shape, tol.rtol)
  tol_str = f"{tol.atol:g}+{tol.rtol:g}|ref|"
  if stationary is not None and tol.stationary is not None and np.any(stationary):
    sel = np.asarray(stationary, bool).reshape((-1,) + (1,) * (ref.ndim - 1))
    atol = np.where(sel, tol.stationary[0], atol)
    rtol = np.where(sel, tol.stationary[1], rtol)
    tol_str += f" (near-stationary {tol.stationary[0]:g}+{tol.stationary[1]:g}|ref|)"
  mask = np.ones(ref.shape, bool) if where is None else np.broadcast_to(where, ref.shape)
  err = np.abs(got - ref)
  finite = np.isfinite(got)
  bad = (~finite | (err > atol + rtol * np.abs(ref))) & mask
  err_in = np.where(mask, np.where(finite, err, np.inf), 0.0)
  n_bad_sample = bad.reshape(ref.shape[0], -1).sum(1) if ref.ndim else bad.reshape(1).sum(
      keepdims=True)
  n_cmp_sample = mask.reshape(ref.shape[0], -1).sum(1) if ref.ndim else np.array([1])
  allowed = np.floor(np.broadcast_to(max_bad_fraction, n_bad_sample.shape) * n_cmp_sample)
  passed = bool(np.all(n_bad_sample <= allowed))
  if where is not None:
    skipped = int(mask.size - mask.sum())
    note = (note + "; " if note else "") + f"{skipped} excluded"
  if np.any(allowed > 0):
    note = (note + "; " if note else "") + f"allowed {int(allowed.sum())} flips"
  return Check(name, tuple(ref.shape), float(err_in.max()) if err_in.size else 0.0,
               _max_rel(np.where(mask, err, 0.0), np.where(mask, ref, 0.0)), tol_str,
               int(bad.sum()), int(mask.sum()), passed, note)


def exact(name: str, got: Any, ref: Any) -> Check:
  """Exact equality (masks)."""
  return compare(name, got, ref, Tol(0.0, 0.0))


def format_table(title: str, checks: Sequence[Check]) -> str:
  """A fixed-width table of checks, with a summary line."""
  width = max([len(c.name) for c in checks] + [4])
  lines = [title, f"{'tensor':<{width}}  {'shape':<18} {'max abs':>10} {'max rel':>10}  "
           f"{'status':<6} tolerance"]
  for c in checks:
    status = "PASS" if c.passed else "FAIL"
    bad = f" [{c.num_bad}/{c.num_compared} out]" if c.num_bad else ""
    note = f" ({c.note})" if c.note else ""
    lines.append(f"{c.name:<{width}}  {str(list(c.shape)):<18} {c.max_abs:>10.3g} "
                 f"{c.max_rel:>10.3g}  {status:<6} {c.tol}{bad}{note}")
  n_fail = sum(not c.passed for c in checks)
  lines.append(f"{len(checks) - n_fail}/{len(checks)} passed" + (
      f", {n_fail} FAILED" if n_fail else ""))
  return "\n".join(lines)


def assert_checks(title: str, checks: Sequence[Check]) -> None:
  """Raises AssertionError with the table of the failing rows (or if `checks` is empty)."""
  if not checks:
    raise AssertionError(f"{title}: nothing was compared")
  bad = [c for c in checks if not c.passed]
  if bad:
    raise AssertionError(format_table(f"{title}: {len(bad)} of {len(checks)} checks failed",
                                      bad))


# ------------------------------------------------------------------------------------------
# Reading vector files.
# ------------------------------------------------------------------------------------------


def nchw_to_nhwc(x: np.ndarray) -> np.ndarray:
  """[..., C, H, W] -> [..., H, W, C]."""
  return np.moveaxis(np.asarray(x), -3, -1)


def vector_set(vf: common.VectorFile, path: Any = "") -> str:
  """The set named in the header metadata; a clear error for anything else."""
  name = vf.metadata.get("set")
  if name not in SETS:
    raise ValueError(f"{path}: header metadata 'set' is {name!r}; expected one of {SETS}")
  return name


def unnormalize_images(images: np.ndarray) -> np.ndarray:
  """ImageNet-normalised RGB (channels last) -> [0, 1] RGB (the batch contract)."""
  mean = np.asarray(conventions.IMAGENET_MEAN, np.float32)
  std = np.asarray(conventions.IMAGENET_STD, np.float32)
  return (np.asarray(images, np.float32) * std + mean).astype(np.float32)


def near_stationary(vf: common.VectorFile) -> np.ndarray:
  """[B] bool: the sample's largest source-to-reference translation is below 1 cm.

  Uses `cur_cam_T_world @ src_world_T_cam` in float64 (the pose of each source in the
  reference frame) from the file's own inputs.
  """
  inp = vf.inputs
  if "cur_cam_T_world" in inp:
    ref_T_world = inp["cur_cam_T_world"].astype(np.float64)
    world_T_src = inp["src_world_T_cam"].astype(np.float64)
  else:  # cost_volume set: relative poses are given directly
    rel = inp["cur_cam_T_src_cam"].astype(np.float64)
    return np.max(np.linalg.norm(rel[..., :3, 3], axis=-1), axis=1) < NEAR_STATIONARY_M
  rel = ref_T_world[:, None] @ world_T_src
  return np.max(np.linalg.norm(rel[..., :3, 3], axis=-1), axis=1) < NEAR_STATIONARY_M


def full_model_batch(vf: common.VectorFile, prompts: str = "none", seed: int = 0
                     ) -> dict[str, np.ndarray]:
  """The full-model inputs as a DriveMVS batch (T = 1, view 0 the reference).

  Images NCHW -> NHWC and back to [0, 1] (the model normalises internally; see
  `image_round_trip_error`), K from `K_s0` (3x3), `cam_T_world` and the file's float64-derived
  `world_T_cam` (batch key `drivemvs.WORLD_T_CAM`), every view valid.

  Args:
    vf: a full_model vector file.
    prompts: 'none' (all prompts 0 = invalid) or 'random' (5 % of the pixels of every view get
      a depth drawn log-uniformly in [0.5, 30] m, the rest invalid).
    seed: numpy seed of the random prompts.
  """
  inp = vf.inputs
  images = np.concatenate([inp["cur_image"][:, None], inp["src_images"]], axis=1)
  images = unnormalize_images(nchw_to_nhwc(images))  # [B, V, H, W, 3]
  b, v, h, w, _ = images.shape
  stack = lambda cur, src: np.concatenate([inp[cur][:, None], inp[src]], axis=1)
  K = stack("cur_K_s0", "src_K_s0")[..., :3, :3]
  if prompts == "none":
    prompt = np.zeros((b, v, h, w), np.float32)
  elif prompts == "random":
    rng = np.random.default_rng(seed)
    depth = np.exp(rng.uniform(np.log(0.5), np.log(30.0), (b, v, h, w)))
    prompt = np.where(rng.random((b, v, h, w)) < 0.05, depth, 0.0).astype(np.float32)
  else:
    raise ValueError(f"prompts must be 'none' or 'random', found {prompts!r}")
  return {
      "images": images[:, None],
      "K": K[:, None].astype(np.float32),
      "cam_T_world": stack("cur_cam_T_world", "src_cam_T_world")[:, None].astype(np.float32),
      drivemvs.WORLD_T_CAM: stack("cur_world_T_cam", "src_world_T_cam")[:, None].astype(
          np.float32),
      "view_valid": np.ones((b, 1, v), bool),
      "prompt": prompt[:, None],
  }


def image_round_trip_error(vf: common.VectorFile) -> float:
  """Max |normalize(unnormalize(x)) - x| over the file's images (what the batch round trip
  costs before the model sees them)."""
  inp = vf.inputs
  images = nchw_to_nhwc(np.concatenate([inp["cur_image"][:, None], inp["src_images"]], 1))
  again = np.asarray(me.imagenet_normalize(jnp.asarray(unnormalize_images(images))))
  return float(np.max(np.abs(again - images)))


# ------------------------------------------------------------------------------------------
# Jitted forwards, cached per configuration (shared by the tool and the tests).
# ------------------------------------------------------------------------------------------


def _freeze(config: Mapping[str, Any]) -> str:
  return repr(sorted((k, repr(v)) for k, v in dict(config).items()))


@functools.lru_cache(maxsize=None)
def _mono_fn(key: str, embed_dim: int, depth: int, heads: int, mlp_ratio: float,
             layers: tuple[int, ...]):
  del key
  model = vit.MonoEncoder(embed_dim, depth, heads, mlp_ratio, layers)
  return model, jax.jit(lambda p, x: model.apply({"params": p}, x))


@functools.lru_cache(maxsize=None)
def _dpt_fn(features: int, out_channels: tuple[int, ...], patch_hw: tuple[int, int]):
  model = dpt.DPTHead(features, out_channels)
  return model, jax.jit(lambda p, f: model.apply({"params": p}, f, patch_hw))


@functools.lru_cache(maxsize=None)
def _matching_fn(feature_dim: int):
  model = me.MatchingEncoder(feature_dim)
  return model, jax.jit(lambda v, x: model.apply(v, x, mutable=["intermediates"]))


@functools.lru_cache(maxsize=None)
def _cost_volume_fn(num_planes: int):
  model = cost_volume_lib.CostVolume(num_planes=num_planes)
  return model, jax.jit(lambda v, *a: model.apply(v, *a, return_metadata=True))


def full_model_config(vf: common.VectorFile, as_drivemvs: bool = False
                      ) -> ml_collections.ConfigDict:
  """The `vectors` (or `vectors_drivemvs`) model config adapted to the file's metadata."""
  meta = vf.metadata
  cfg = variants.model_config("vectors_drivemvs" if as_drivemvs else "vectors")
  conf, build = meta["config"], meta["build"]
  v, d, pe = conf["vit"], conf["dpt"], conf["cv_patch_embed"]
  for part in (cfg.mono, cfg.combiner):
    part.embed_dim = int(v["embed_dim"])
    part.depth = int(v["depth"])
    part.num_heads = int(v["num_heads"])
    part.mlp_ratio = float(v["mlp_ratio"])
  cfg.mono.layers = tuple(int(i) for i in conf["mono_intermediate_layers"])
  cfg.combiner.fuse_blocks = tuple(int(i) for i in conf["cv_encoder_layers"])
  cfg.combiner.output_blocks = tuple(int(i) for i in conf["cv_encoder_layers"])
  cfg.patch_embed.num_ch_outs = tuple(int(i) for i in pe["num_ch_outs"])
  cfg.patch_embed.num_ch_proj = tuple(int(i) for i in pe["num_ch_proj"])
  cfg.decoder.features = int(d["features"])
  cfg.decoder.out_channels = tuple(int(i) for i in d["out_channels"])
  cfg.matching.feature_dim = int(conf["matching_feature_dims"])
  cfg.num_planes = int(build.get("num_depth_bins", conf["full_model_num_depth_bins"]))
  mlp = [int(c) for c in conf["mlp_channels"]]
  if mlp[1:] != [32, 32, 2]:
    raise ValueError(f"config mlp_channels {mlp}: only MVSAnywhere's [46, 32, 32, 2] is built")
  return cfg


@functools.lru_cache(maxsize=None)
def _full_model_fn(config_key: str, config: ml_collections.FrozenConfigDict,
                   num_refinement_steps: int):
  del config_key
  model = drivemvs.DriveMVS(config)
  fn = jax.jit(lambda v, batch: model.apply(
      v, batch, depth_range_mode="mvsanywhere", num_refinement_steps=num_refinement_steps,
      return_intermediates=True))
  return model, fn


@functools.lru_cache(maxsize=None)
def _template(config_key: str, config: ml_collections.FrozenConfigDict, seed: int,
              real: tuple[str, ...]):
  """Cached `convert.__main__.template_variables` (a jitted init compiles slowly)."""
  del config_key
  from drivemvs_jax.convert import __main__ as convert_cli  # pylint: disable=g-import-not-at-top
  return convert_cli.template_variables(ml_collections.ConfigDict(config), seed, real)


@dataclasses.dataclass
class FullModelRun:
  """A DriveMVS run on a full-model vector file."""
  vf: common.VectorFile
  config: ml_collections.ConfigDict
  model: drivemvs.DriveMVS
  variables: dict[str, Any]
  report: convert_mvsa.ModelConversionReport
  batch: dict[str, np.ndarray]
  out: dict[str, Any]
  stationary: np.ndarray


def convert_full_model(vf: common.VectorFile, as_drivemvs: bool = False, seed: int = 0
                       ) -> tuple[ml_collections.ConfigDict, dict[str, Any],
                                  convert_mvsa.ModelConversionReport]:
  """(config, variables, report) of the file's MVSAnywhere weights in DriveMVS's tree.

  For `as_drivemvs` the DriveMVS branches come from a real initialisation (seed `seed`) and
  keep their (zero-initialised output projection) values.
  """
  cfg = full_model_config(vf, as_drivemvs)
  frozen = ml_collections.FrozenConfigDict(cfg)
  template = _template(_freeze(frozen), frozen, seed,
                       tuple(convert_mvsa.NEW_BRANCHES) if as_drivemvs else ())
  variables, report = convert_mvsa.convert_mvsanywhere_checkpoint(vf.params, template=template)
  return cfg, variables, report


def run_full_model(vf: common.VectorFile, *, as_drivemvs: bool = False, prompts: str = "none",
                   variables: dict[str, Any] | None = None,
                   converted: tuple[Any, Any, Any] | None = None,
                   dtype: str = "float32") -> FullModelRun:
  """Converts the weights (unless `converted` is given) and runs pass 0 + one refinement,
  computing in `dtype` (`model.dtype`; the parameters stay float32)."""
  if converted is None:
    converted = convert_full_model(vf, as_drivemvs)
  cfg, conv_vars, report = converted
  if variables is None:
    variables = conv_vars
  if cfg.dtype != dtype:
    cfg = cfg.copy_and_resolve_references()
    cfg.dtype = dtype
  frozen = ml_collections.FrozenConfigDict(cfg)
  model, fn = _full_model_fn(_freeze(frozen), frozen, 1)
  batch = full_model_batch(vf, prompts)
  out = jax.tree.map(np.asarray, fn(variables, batch))
  return FullModelRun(vf, cfg, model, variables, report, batch, out, near_stationary(vf))


def _t0(x: Any) -> np.ndarray:
  """Drops the T = 1 axis of a [B, T, ...] output."""
  return np.asarray(x)[:, 0]


def full_model_checks(run: FullModelRun, tol: Mapping[str, Tol] = TOL) -> list[Check]:
  """Every output and intermediate of a full-model vector file against a DriveMVS run."""
  vf, out = run.vf, run.out
  ref_out, ref = vf.outputs, vf.intermediates
  st = run.stationary
  aux = out["aux"]
  passes = aux["passes"]
  checks = [compare("inputs/images round trip", [image_round_trip_error(vf)], [0.0],
                    Tol(ROUND_TRIP_ATOL, 0.0))]

  # Encoders and poses.
  checks.append(compare("src_cam_T_cur_cam", _t0(aux["src_T_ref"]), ref["src_cam_T_cur_cam"],
                        tol["poses"]))
  checks.append(compare("cur_cam_T_src_cam", _t0(aux["ref_T_src"]), ref["cur_cam_T_src_cam"],
                        tol["poses"]))
  feats = _t0(aux["matching_feats"])  # [B, V, h, w, C]
  checks.append(compare("matching_feats_cur", feats[:, 0], nchw_to_nhwc(ref["matching_feats_cur"]),
                        tol["matching_feats"]))
  checks.append(compare("matching_feats_src", feats[:, 1:],
                        nchw_to_nhwc(ref["matching_feats_src"]), tol["matching_feats"]))
  layers = vf.metadata["config"]["mono_intermediate_layers"]
  for (patch, cls), i in zip(aux["mono_feats"], layers):
    for kind, got in (("patch_tokens", patch), ("cls_token", cls)):
      name = f"mono_feats/layer{i:02d}/{kind}"
      checks.append(compare(name, _t0(got), ref[name], tol["tokens"], stationary=st))

  # Per pass.
  cv_layers = vf.metadata["config"]["cv_encoder_layers"]
  for p, rec in enumerate(passes):
    pre = f"pass{p}/"
    cost_ref = ref[pre + "cost_volume"]  # (B, D, h, w)
    cost = np.moveaxis(_t0(rec["cost_volume"]), -1, 1)
    checks.append(compare(pre + "cost_volume", cost, cost_ref, tol["full_cost_volume"],
                          stationary=st))
    checks.append(compare(pre + "depth_planes", _t0(rec["depth_planes"]),
                          ref[pre + "depth_planes"], tol["range"], stationary=st))
    rng = _t0(rec["depth_range"])  # [B, 2]
    for j, which in enumerate(("min_depth", "max_depth")):
      checks.append(compare(pre + which, rng[:, j], ref[pre + which].reshape(-1),
                            tol["range"], stationary=st))
    top2 = np.sort(cost_ref, axis=1)[:, -2:]
    clear = (top2[:, 1] - top2[:, 0]) > NEAR_TIE
    checks.append(compare(pre + "lowest_cost", _t0(rec["lowest_cost"]), ref[pre + "lowest_cost"],
                          Tol(0.0, tol["range"].rtol, tol["range"].stationary), stationary=st,
                          where=clear, max_bad_fraction=np.where(st, NEAR_STATIONARY_FLIPS, 0.0),
                          note="as a plane, near ties skipped"))
    checks.append(exact(pre + "overall_mask", _t0(rec["overall_mask"]).astype(np.float32),
                        ref[pre + "overall_mask"]))
    checks.append(compare(pre + "cv_patch_embed_tokens", _t0(rec["cv_patch_embed_tokens"]),
                          ref[pre + "cv_patch_embed_tokens"], tol["tokens"], stationary=st))
    checks.append(compare(pre + "cv_block0_input", _t0(rec["cv_block0_input"]),
                          ref[pre + "cv_block0_input"], tol["tokens"], stationary=st))
    for blk in cv_layers:
      name = f"cv_fuser_out/before_block{blk:02d}"
      checks.append(compare(pre + name, _t0(rec[f"fuser_out/before_block{blk:02d}"]),
                            ref[pre + name], tol["tokens"], stationary=st))
    for (patch, cls), blk in zip(rec["cv_outputs"], cv_layers):
      for kind, got in (("patch_tokens", patch), ("cls_token", cls)):
        name = f"cv_encoder/block{blk:02d}/{kind}"
        checks.append(compare(pre + name, _t0(got), ref[pre + name], tol["tokens"],
                              stationary=st))
    for i, logits in enumerate(rec["depth_logits"]):
      name = f"decoder_raw/log_depth_pred_s{i}_b1hw"
      checks.append(compare(pre + name, _t0(logits), ref[pre + name][:, 0], tol["decoder_raw"],
                            stationary=st))
    for i, logits in enumerate(rec.get("sky_logits", [])):
      name = f"decoder_raw/sky_pred_s{i}_b1hw"
      checks.append(compare(pre + name, _t0(logits), ref[pre + name][:, 0], tol["decoder_raw"],
                            stationary=st))
  for i, depth in enumerate(passes[0]["depth_scales"]):
    name = f"pass0/depth_pred_s{i}_b1hw"
    checks.append(compare("outputs/" + name, _t0(depth), ref_out[name][:, 0], tol["depth"],
                          stationary=st))

  # Final outputs (the last pass).
  for i in range(len(out["depth_scales"])):
    sfx = f"_s{i}_b1hw"
    checks.append(compare("outputs/depth_pred" + sfx, _t0(out["depth_scales"][i]),
                          ref_out["depth_pred" + sfx][:, 0], tol["depth"], stationary=st))
    checks.append(compare("outputs/log_depth_pred" + sfx, _t0(out["log_depth_scales"][i]),
                          ref_out["log_depth_pred" + sfx][:, 0], tol["log_depth"],
                          stationary=st))
    sky_ref = ref_out["sky_pred" + sfx][:, 0]
    checks.append(compare("outputs/sky_pred" + sfx, _t0(out["sky_prob"][i]), sky_ref,
                          tol["sky"], stationary=st))
    checks.append(compare("outputs/depth_masked_pred" + sfx,
                          _t0(out["depth_masked_scales"][i]),
                          ref_out["depth_masked_pred" + sfx][:, 0], tol["depth"],
                          stationary=st, where=np.abs(sky_ref - 0.5) > SKY_MARGIN,
                          note="|sky-0.5| <= 1e-4 skipped"))
  last = passes[-1]
  cost_ref = ref[f"pass{len(passes) - 1}/cost_volume"]
  top2 = np.sort(cost_ref, axis=1)[:, -2:]
  checks.append(compare("outputs/lowest_cost_bhw", _t0(last["lowest_cost"]),
                        ref_out["lowest_cost_bhw"],
                        Tol(0.0, tol["range"].rtol, tol["range"].stationary), stationary=st,
                        where=(top2[:, 1] - top2[:, 0]) > NEAR_TIE,
                        max_bad_fraction=np.where(st, NEAR_STATIONARY_FLIPS, 0.0),
                        note="as a plane, near ties skipped"))
  checks.append(exact("outputs/overall_mask_bhw", _t0(last["overall_mask"]).astype(np.float32),
                      ref_out["overall_mask_bhw"]))
  _check_nothing_left_out(vf, checks, [])
  return checks


def _check_nothing_left_out(vf: common.VectorFile, checks: Sequence[Check],
                            ignored: Sequence[str]) -> None:
  """Raises if an output/intermediate of the file has no row (a new tensor needs a check)."""
  names = {c.name.removeprefix("outputs/") for c in checks}
  stored = [k for k in vf.intermediates] + [k for k in vf.outputs]
  missing = [k for k in stored if k not in names and k not in ignored]
  if missing:
    raise KeyError(f"parity: tensors of the '{vf.metadata.get('set')}' file without a check: "
                   f"{missing}")


# ------------------------------------------------------------------------------------------
# Module sets.
# ------------------------------------------------------------------------------------------


def dinov2_checks(vf: common.VectorFile, tol: Mapping[str, Tol] = TOL) -> list[Check]:
  """MonoEncoder (DINOv2 + the 14/16 resize) against a dinov2 vector file."""
  conf = vf.metadata["config"]
  v = conf["vit"]
  layers = tuple(int(i) for i in conf["mono_intermediate_layers"])
  model, fn = _mono_fn(_freeze(v), int(v["embed_dim"]), int(v["depth"]), int(v["num_heads"]),
                       float(v["mlp_ratio"]), layers)
  images = nchw_to_nhwc(vf.inputs["image"])
  template = jax.eval_shape(model.init, jax.random.key(0), images)
  params, _ = vit_dpt.convert_mono_encoder(vf.params, template=template)
  feats, aux = jax.tree.map(np.asarray, fn(params, images))
  checks = []
  for (patch, cls), i in zip(feats, layers):
    checks.append(compare(f"layer{i:02d}/patch_tokens", patch,
                          vf.outputs[f"layer{i:02d}/patch_tokens"], tol["dinov2"]))
    checks.append(compare(f"layer{i:02d}/cls_token", cls, vf.outputs[f"layer{i:02d}/cls_token"],
                          tol["dinov2"]))
  ref = vf.intermediates
  for name in sorted(ref):
    want = nchw_to_nhwc(ref[name]) if name == "resized_image" else ref[name]
    resize = name in ("resized_image", "pos_embed_interpolated")
    row_tol = tol["dinov2_resize" if resize else "dinov2"]
    checks.append(compare(name, aux[name], want, row_tol))
  return checks


def dpt_head_checks(vf: common.VectorFile, tol: Mapping[str, Tol] = TOL) -> list[Check]:
  """DPTHead against a dpt_head vector file (raw logits and every intermediate)."""
  d = vf.metadata["config"]["dpt"]
  patch_hw = tuple(int(x) for x in vf.inputs["patch_hw"])
  model, fn = _dpt_fn(int(d["features"]), tuple(int(c) for c in d["out_channels"]), patch_hw)
  feats = [(vf.inputs[f"feat{i}/patch_tokens"], vf.inputs[f"feat{i}/cls_token"])
           for i in range(4)]
  template = jax.eval_shape(lambda: model.init(jax.random.key(0), feats, patch_hw))
  params, _ = vit_dpt.convert_dpt_head(vf.params, template=template)
  out, aux = jax.tree.map(np.asarray, fn(params, feats))
  checks = []
  for i in range(4):
    checks.append(compare(f"log_depth_pred_s{i}_b1hw", out["depth_logits"][i],
                          vf.outputs[f"log_depth_pred_s{i}_b1hw"][:, 0], tol["dpt_head"]))
    checks.append(compare(f"sky_pred_s{i}_b1hw", out["sky_logits"][i],
                          vf.outputs[f"sky_pred_s{i}_b1hw"][:, 0], tol["dpt_head"]))
  for name in sorted(vf.intermediates):
    want = nchw_to_nhwc(vf.intermediates[name])
    key, _, sample = name.partition("__sample")
    got = aux[key]
    if sample:
      got = got[int(sample):int(sample) + 1]
    checks.append(compare(name, got, want, tol["dpt_head"]))
  return checks


# Vector intermediate -> the name MatchingEncoder sows.
MATCHING_INTERMEDIATES = {
    "net.0_conv7x7_s2": "conv1_out",
    "net.3.0_maxpool2x2_s1": "max_pool_out",
    "net.3.1_blurpool_s2": "blur_pool_out",
    "net.4.0_basicblock": "layer1_0_out",
    "net.4.1_basicblock": "layer1_1_out",
    "net.5_conv1x1": "head_conv1x1_out",
    "net.6_instancenorm": "head_norm1_out",
    "net.8_conv3x3_replicate": "head_conv3x3_out",
}


def matching_encoder_checks(vf: common.VectorFile, tol: Mapping[str, Tol] = TOL
                            ) -> list[Check]:
  """MatchingEncoder against a matching_encoder vector file."""
  feature_dim = int(vf.metadata["config"]["matching_feature_dims"])
  model, fn = _matching_fn(feature_dim)
  image = nchw_to_nhwc(vf.inputs["image"])
  template = jax.eval_shape(model.init, jax.random.key(0), image)
  variables, _ = convert_mvsa.convert_matching_encoder(vf.params, template=template)
  features, state = fn(variables, image)
  inter = {k: np.asarray(v[0]) for k, v in state["intermediates"].items()}
  checks = [compare("features", features, nchw_to_nhwc(vf.outputs["features"]),
                    tol["matching_encoder"])]
  for name in sorted(vf.intermediates):
    base, _, sample = name.partition("__sample")
    if base not in MATCHING_INTERMEDIATES:
      raise KeyError(f"parity: unknown matching-encoder intermediate '{name}'")
    got = inter[MATCHING_INTERMEDIATES[base]]
    if sample:
      got = got[int(sample):int(sample) + 1]
    checks.append(compare(name, got, nchw_to_nhwc(vf.intermediates[name]),
                          tol["matching_encoder"]))
  return checks


def cost_volume_checks(vf: common.VectorFile, tol: Mapping[str, Tol] = TOL) -> list[Check]:
  """CostVolume (MVSAnywhere's view-agnostic MLP volume) against a cost_volume vector file."""
  inp = vf.inputs
  b, n = inp["src_feats"].shape[:2]
  args = (nchw_to_nhwc(inp["cur_feats"]), nchw_to_nhwc(inp["src_feats"]),
          inp["cur_invK_matching"][:, :3, :3], inp["src_K_matching"][:, :, :3, :3],
          inp["src_cam_T_cur_cam"], inp["cur_cam_T_src_cam"], np.ones((b, n), bool),
          inp["min_depth"].reshape(b), inp["max_depth"].reshape(b))
  num_planes = int(vf.params["linear_ramp_1d11"].size)
  model, fn = _cost_volume_fn(num_planes)
  template = jax.eval_shape(lambda: model.init(jax.random.key(0), *args))
  variables, _ = convert_mvsa.convert_cost_volume(vf.params, template=template)
  cost, aux = jax.tree.map(np.asarray, fn(variables, *args))
  st = near_stationary(vf)
  out = vf.outputs
  cost_ref = out["cost_volume"]
  checks = [compare("cost_volume", np.moveaxis(cost, -1, 1), cost_ref, tol["cost_volume"],
                    stationary=st)]
  checks.append(compare("depth_planes", np.broadcast_to(
      aux["depth_planes"][:, :, None, None], out["depth_planes"].shape), out["depth_planes"],
                        tol["depth_planes_set"]))
  top2 = np.sort(cost_ref, axis=1)[:, -2:]
  checks.append(compare("lowest_cost", aux["lowest_cost"], out["lowest_cost"],
                        tol["depth_planes_set"], where=(top2[:, 1] - top2[:, 0]) > NEAR_TIE,
                        max_bad_fraction=np.where(st, NEAR_STATIONARY_FLIPS, 0.0),
                        note="as a plane, near ties skipped"))
  checks.append(exact("overall_mask", aux["overall_mask"].astype(np.float32),
                      out["overall_mask"]))
  for name in sorted(vf.intermediates):
    if name in ("mlp_input", "mlp_output"):
      checks.append(compare(name, aux[name], vf.intermediates[name],
                            tol["mlp_input" if name == "mlp_input" else "cost_volume"],
                            stationary=st))
    elif name.startswith("pose_distance_raw/"):
      checks.append(compare(name, aux["pose_distance_raw"][name.split("/", 1)[1]],
                            vf.intermediates[name], tol["pose_distance"]))
    else:
      raise KeyError(f"parity: unknown cost-volume intermediate '{name}'")
  return checks


# ------------------------------------------------------------------------------------------
# Command line.
# ------------------------------------------------------------------------------------------


def file_checks(path: Any, *, as_drivemvs: bool = False, prompts: str = "none",
                tol_scale: float = 1.0) -> tuple[str, list[Check]]:
  """(title, checks) for one vector file, at the tolerances (`TOL`, or the release's) times
  `tol_scale`."""
  vf = common.load_vector_file(path)
  from drivemvs_jax.tools import parity_release  # pylint: disable=g-import-not-at-top
  if parity_release.is_release_file(vf):
    title, checks = parity_release.file_checks(
        path, vf, tol=scaled_tolerances(parity_release.TOL, tol_scale))
    if as_drivemvs:
      title += "\n   (--as drivemvs applies to MVSAnywhere full_model files only)"
    return title, checks
  tol = scaled_tolerances(TOL, tol_scale)
  name = vector_set(vf, path)
  title = (f"== {path}: set={name} variant={vf.metadata.get('variant')} "
           f"seed={vf.metadata.get('seed')} build={vf.metadata.get('build')}")
  if name == "full_model":
    run = run_full_model(vf, as_drivemvs=as_drivemvs, prompts=prompts)
    title += (f"\n   model={'vectors_drivemvs (new branches at zero init)' if as_drivemvs else 'vectors'}"
              f", prompts={prompts}, near-stationary samples={np.flatnonzero(run.stationary).tolist()}"
              f"\n   conversion: {str(run.report).replace(chr(10), '; ')}")
    return title, full_model_checks(run, tol)
  if as_drivemvs:
    title += "\n   (--as drivemvs applies to full_model files only; module set run as is)"
  runner: dict[str, Callable[[common.VectorFile], list[Check]]] = {
      "dinov2": dinov2_checks, "dpt_head": dpt_head_checks,
      "matching_encoder": matching_encoder_checks, "cost_volume": cost_volume_checks}
  return title, runner[name](vf, tol)


def main(argv: Sequence[str] | None = None) -> int:
  """Runs the parity checks; returns 0 only if every row of every file passes."""
  parser = argparse.ArgumentParser(prog="python -m drivemvs_jax.tools.parity",
                                   description=__doc__.split("\n\n")[0])
  parser.add_argument("files", nargs="+", help="reference vector .safetensors files")
  parser.add_argument("--as", dest="as_model", choices=("mvsanywhere", "drivemvs"),
                      default="mvsanywhere",
                      help="full_model files: run the MVSAnywhere-shaped port (default) or "
                           "DriveMVS with every branch on at zero init")
  parser.add_argument("--prompts", choices=("none", "random"), default="none",
                      help="full_model files: prompts in the batch (none = all invalid)")
  parser.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32",
                      help="bfloat16: run the full-model files with the model computing in "
                           "bfloat16 and bound their outputs' error statistics "
                           "(tools/parity_bf16.py)")
  parser.add_argument("--tol_scale", type=float, default=1.0,
                      help="multiply every tolerance (about 10x this port's float32 error on "
                           "XLA:CPU) by this, e.g. for GPU matmul precision; exact checks stay "
                           "exact")
  args = parser.parse_args(argv)
  if not args.tol_scale > 0:
    parser.error(f"--tol_scale must be > 0, found {args.tol_scale}")
  if args.dtype == "bfloat16" and (args.as_model != "mvsanywhere" or args.prompts != "none"):
    parser.error("--dtype bfloat16 runs the full-model files as they are: drop --as / --prompts")
  all_ok = True
  for path in args.files:
    try:
      if args.dtype == "bfloat16":
        from drivemvs_jax.tools import parity_bf16  # pylint: disable=g-import-not-at-top
        title, checks = parity_bf16.file_checks(path, tol_scale=args.tol_scale)
      else:
        title, checks = file_checks(path, as_drivemvs=args.as_model == "drivemvs",
                                    prompts=args.prompts, tol_scale=args.tol_scale)
    except (OSError, KeyError, ValueError) as e:
      print(f"== {path}: ERROR {type(e).__name__}: {e}")
      all_ok = False
      continue
    if not checks:  # a weights file: what it holds is checked through its sample files
      print(title + "\n")
      continue
    print(format_table(title, checks))
    print()
    all_ok &= all(c.passed for c in checks)
  print("PARITY PASSED" if all_ok else "PARITY FAILED")
  return 0 if all_ok else 1


if __name__ == "__main__":
  sys.exit(main())
