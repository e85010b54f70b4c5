"""Transferred source prompts in the model (`model.transfer_source_prompts`): the prompt
encoder's two extra channels and token union, the PACV's two extra absolute inputs, their
zero-init equivalence, and the `test` variant end to end with gradients."""

import functools
import re

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drivemvs_jax.convert import common
from drivemvs_jax.geometry import prompt_transfer as pt
from drivemvs_jax.models import cost_volume as cv
from drivemvs_jax.models import drivemvs
from drivemvs_jax.models import prompt_encoder as pe
from drivemvs_jax.models import variants

INIT_KEY = jax.random.key(0, impl="unsafe_rbg")

# ------------------------------------------------------------------------------ prompt encoder

PB, PH, PW = 2, 32, 48  # token grid 2 x 3
PE_ON = pe.PromptEncoder(embed_dim=32, stage_channels=(8, 8, 16, 16), num_groups=4,
                         transfer=True)
PE_RANGE = np.array([[0.5, 100.0], [1.0, 50.0]], np.float32)


def _sparse(seed, density):
  rng = np.random.default_rng(seed)
  return np.where(rng.random((PB, PH, PW)) < density,
                  rng.uniform(1.0, 60.0, (PB, PH, PW)), 0.0).astype(np.float32)


@functools.lru_cache(maxsize=None)
def _pe_params():
  zero = np.zeros((PB, PH, PW), np.float32)
  return nn.meta.unbox(jax.jit(functools.partial(PE_ON.init, transferred=_sparse(1, 0.01)))(
      INIT_KEY, zero, PE_RANGE))


_pe_apply = jax.jit(PE_ON.apply)


def _cells(valid):
  """[B,H,W] bool -> [B,L]: any valid pixel in each 16x16 cell (row-major tokens)."""
  b, h, w = valid.shape
  return valid.reshape(b, h // 16, 16, w // 16, 16).any(axis=(2, 4)).reshape(b, -1)


def test_prompt_encoder_src_only_tokens_where_transferred_points_land():
  params = _pe_params()
  assert params["params"]["stage0"]["conv0"]["kernel"].shape[2] == 6
  transferred = np.zeros((PB, PH, PW), np.float32)
  transferred[0, 3, 5] = 7.0     # token 0
  transferred[0, 20, 40] = 30.0  # token 5
  transferred[1, 17, 18] = 2.0   # token 4
  zero = np.zeros_like(transferred)
  tokens, valid = map(np.asarray, _pe_apply(params, zero, PE_RANGE, transferred=transferred))
  np.testing.assert_array_equal(valid, _cells(transferred > 0))
  assert valid.sum() == 3
  assert np.all(np.abs(tokens[valid]).max(axis=-1) > 0) and not tokens[~valid].any()


def test_prompt_encoder_token_mask_is_the_union_and_masked_values_are_ignored():
  params = _pe_params()
  ref, transferred = _sparse(2, 0.002), _sparse(3, 0.002)
  _, valid = _pe_apply(params, ref, PE_RANGE, transferred=transferred)
  union = _cells((ref > 0) | (transferred > 0))
  assert union.sum() > _cells(ref > 0).sum()  # the transfer adds tokens
  np.testing.assert_array_equal(np.asarray(valid), union)
  dirty = np.where(transferred > 0, transferred, np.where(np.arange(PW) % 2, np.nan, -3.0))
  a = _pe_apply(params, ref, PE_RANGE, transferred=transferred)
  b = _pe_apply(params, ref, PE_RANGE, transferred=dirty.astype(np.float32))
  np.testing.assert_array_equal(np.asarray(a[0]), np.asarray(b[0]))
  # The transferred depth is used (not only its mask).
  c = _pe_apply(params, ref, PE_RANGE, transferred=transferred * 1.5)
  assert np.abs(np.asarray(c[0]) - np.asarray(a[0])).max() > 1e-4


def test_prompt_encoder_transfer_argument_checks():
  zero = np.zeros((PB, PH, PW), np.float32)
  with pytest.raises(ValueError, match="transferred"):
    PE_ON.init(INIT_KEY, zero, PE_RANGE)
  off = pe.PromptEncoder(embed_dim=32, stage_channels=(8, 8, 16, 16), num_groups=4)
  with pytest.raises(ValueError, match="transfer=False"):
    off.init(INIT_KEY, zero, PE_RANGE, transferred=zero)


# ------------------------------------------------------------------------------ PACV

B, H, W, C, D = 2, 12, 16, 16, 8
FX, CX, CY = 14.0, 8.0, 6.0
D_MIN, D_MAX = 1.0, 20.0


def _cv_inputs(seed=0):
  """Two sources beside the reference; the transferred prompts come from the sources'."""
  rng = np.random.default_rng(seed)
  K = np.array([[FX, 0, CX], [0, FX, CY], [0, 0, 1]])
  ref_T_src = np.tile(np.eye(4), (B, 2, 1, 1))
  ref_T_src[:, 0, 0, 3] = 0.3
  ref_T_src[:, 1, :2, 3] = [-0.25, 0.1]
  f32 = lambda x: np.asarray(x, np.float32)
  prompts = rng.uniform(D_MIN, D_MAX, size=(B, 3, H, W)) * (rng.random((B, 3, H, W)) < 0.4)
  prompts[:, 0] = 0.0  # src_only: no reference prompt
  src_K = np.broadcast_to(K, (B, 2, 3, 3))
  per_view, _ = pt.transfer_source_prompts(prompts[:, 1:], src_K, np.broadcast_to(K, (B, 3, 3)),
                                           ref_T_src)
  args = (f32(rng.normal(size=(B, H, W, C))), f32(rng.normal(size=(B, 2, H, W, C))),
          f32(np.broadcast_to(np.linalg.inv(K), (B, 3, 3))), f32(src_K),
          f32(np.linalg.inv(ref_T_src)), f32(ref_T_src), np.ones((B, 2), bool),
          f32(np.full(B, D_MIN)), f32(np.full(B, D_MAX)), f32(prompts))
  return args, np.asarray(per_view)


@functools.lru_cache(maxsize=None)
def _cv(pacv, transfer):
  return cv.CostVolume(num_planes=D, pacv=pacv, plane_chunk=4, transfer=transfer)


@functools.lru_cache(maxsize=None)
def _cv_apply(pacv, transfer):
  model = _cv(pacv, transfer)
  return jax.jit(lambda v, args, t: model.apply(v, *args, return_metadata=True,
                                                transferred_prompts=t))


@functools.lru_cache(maxsize=None)
def _cv_init():
  args, transferred = _cv_inputs()
  model = _cv(True, True)
  variables = jax.jit(lambda a, t: model.init(INIT_KEY, *a, transferred_prompts=t))(
      args, transferred)
  return jax.tree.map(np.asarray, nn.meta.unbox(variables))


def test_pacv_src_only_absolute_input_sees_the_transfer():
  args, transferred = _cv_inputs()
  assert (transferred > 0).sum() > 20
  _, aux = _cv_apply(True, True)(_cv_init(), args, transferred)
  abs_in = np.asarray(aux["abs_input"]).astype(np.float64)  # [B, N, D, h, w, 6]
  assert abs_in.shape[-1] == 6
  assert np.all(abs_in[..., 0] == cv.ABSENT_COST)  # no reference prompt
  valid = np.broadcast_to((transferred > 0)[:, :, None], abs_in.shape[:-1])
  np.testing.assert_array_equal(abs_in[..., 5], valid)
  np.testing.assert_array_equal(abs_in[..., 4] == cv.ABSENT_COST, ~valid)
  planes = np.asarray(aux["depth_planes"], np.float64)[:, None, :, None, None]
  safe = np.where(transferred > 0, transferred, 1.0)[:, :, None].astype(np.float64)
  expected = np.abs(np.log(planes) - np.log(safe))
  # float32 logs: measured max error 1.9e-7.
  np.testing.assert_allclose(abs_in[..., 4][valid], np.broadcast_to(expected, valid.shape)[valid],
                             atol=1e-6, rtol=0)


def test_pacv_transfer_at_init_equals_transfer_off():
  args, transferred = _cv_inputs(1)
  init = _cv_init()
  assert not init["params"]["fusion_abs"]["kernel"].any()
  assert init["params"]["abs_fc0"]["kernel"].shape == (6, 16)
  on, _ = _cv_apply(True, True)(init, args, transferred)
  off_params = {k: v for k, v in init["params"].items() if not k.startswith(("abs", "fusion_abs"))}
  off, _ = _cv_apply(False, False)({"params": off_params}, args, None)
  np.testing.assert_array_equal(np.asarray(on), np.asarray(off))


def test_pacv_transfer_with_zero_new_rows_equals_transfer_off():
  """Awake absolute branch: zero first-layer rows for (a_t, valid_t) give transfer-off's cost."""
  args, transferred = _cv_inputs(2)
  rng = np.random.default_rng(0)
  params = dict(_cv_init()["params"])
  params["abs_fc0"] = {"kernel": rng.normal(size=(6, 16)).astype(np.float32),
                       "bias": (0.1 * rng.normal(size=16)).astype(np.float32)}
  params["fusion_abs"] = {"kernel": (rng.normal(size=(16, 2)) / 4).astype(np.float32)}
  off_params = dict(params, abs_fc0={"kernel": params["abs_fc0"]["kernel"][:4],
                                     "bias": params["abs_fc0"]["bias"]})
  zero_rows = dict(params, abs_fc0={"kernel": np.concatenate(
      [off_params["abs_fc0"]["kernel"], np.zeros((2, 16), np.float32)]),
      "bias": params["abs_fc0"]["bias"]})
  off, _ = _cv_apply(True, False)({"params": off_params}, args, None)
  same, _ = _cv_apply(True, True)({"params": zero_rows}, args, transferred)
  used, _ = _cv_apply(True, True)({"params": params}, args, transferred)
  np.testing.assert_allclose(np.asarray(same), np.asarray(off), atol=1e-6, rtol=0)
  assert np.abs(np.asarray(used) - np.asarray(off)).max() > 1e-3
  # Gradients reach the new first-layer inputs.
  model = _cv(True, True)
  grad = jax.jit(jax.grad(lambda p: jnp.sum(model.apply(
      {"params": p}, *args, transferred_prompts=transferred)[0])))(params)
  assert np.all(np.abs(np.asarray(grad["abs_fc0"]["kernel"][4:])).sum(axis=1) > 0)


def test_pacv_transfer_needs_transferred_prompts():
  args, _ = _cv_inputs()
  with pytest.raises(ValueError, match="transferred_prompts"):
    jax.eval_shape(lambda: _cv(True, True).init(INIT_KEY, *args))


# ------------------------------------------------------------------------------ the model

MH, MW, T, N = 64, 96, 2, 2
ZERO_PROJ = re.compile(r"params/(cost_volume/fusion_abs|combiner/(mono_sa|metric_sa|metric_ca)"
                       r"_\d/proj|decoder/temporal_\d/proj_out)/kernel")


def _model_batch(seed=0):
  """Cameras moving forward 0.5 m per frame, sources +-0.3 m sideways; no reference prompt."""
  rng = np.random.default_rng(seed)
  v = 1 + N
  K = np.array([[70.0, 0, MW / 2], [0, 70.0, MH / 2], [0, 0, 1]], np.float32)
  cam_T_world = np.broadcast_to(np.eye(4, dtype=np.float32), (1, T, v, 4, 4)).copy()
  for t in range(T):
    for j in range(v):
      cam_T_world[0, t, j, 2, 3] = -0.5 * t - 0.2 * j
      cam_T_world[0, t, j, 0, 3] = 0.3 * (j % 2) - 0.15
  prompt = np.where(rng.random((1, T, v, MH, MW)) < 0.05,
                    rng.uniform(2.0, 20.0, (1, T, v, MH, MW)), 0.0).astype(np.float32)
  prompt[:, :, 0] = 0.0  # src_only
  return {"images": rng.random((1, T, v, MH, MW, 3), dtype=np.float32),
          "K": np.broadcast_to(K, (1, T, v, 3, 3)).copy(), "cam_T_world": cam_T_world,
          "view_valid": np.ones((1, T, v), bool), "prompt": prompt,
          "depth_range": np.array([[1.0, 40.0]], np.float32)}


def _flat(tree):
  return {"/".join(k): v for k, v in common.flatten_tree(tree).items()}


@pytest.mark.slow  # compiles init and forward + backward of the `test` model
@pytest.mark.heavy
def test_model_with_transferred_source_prompts_runs_and_learns():
  cfg = variants.model_config("test", transfer_source_prompts=True)
  assert not variants.model_config("test").transfer_source_prompts
  model = drivemvs.build_model(cfg)
  batch = _model_batch()
  variables = nn.meta.unbox(jax.jit(lambda k, b: model.init({"params": k, "dropout": k}, b))(
      INIT_KEY, batch))
  flat = _flat(variables)
  rng = np.random.default_rng(1)
  for k in flat:  # wake the zero-initialised branches so gradients reach the new inputs
    if ZERO_PROJ.fullmatch(k):
      flat[k] = (0.2 * rng.standard_normal(flat[k].shape)).astype(np.float32)
  variables = common.unflatten_tree({tuple(k.split("/")): v for k, v in flat.items()})
  params = variables["params"]
  rest = {k: v for k, v in variables.items() if k != "params"}
  assert params["cost_volume"]["abs_fc0"]["kernel"].shape[0] == 6
  assert params["prompt_encoder"]["stage0"]["conv0"]["kernel"].shape[2] == 6

  def loss(p):
    out = model.apply({"params": p, **rest}, batch, return_intermediates=True)
    return jnp.mean(jnp.log(out["depth"])), out

  (value, out), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(params)
  assert np.isfinite(float(value))
  transferred = np.asarray(out["aux"]["transferred_prompt"])
  assert transferred.shape == (1, T, MH, MW) and (transferred > 0).sum() > 100
  # It is the geometry function of the model's own poses and K.
  bt = lambda x: np.asarray(x).reshape((T,) + np.shape(x)[2:])
  _, want = pt.transfer_source_prompts(bt(batch["prompt"])[:, 1:], bt(batch["K"])[:, 1:],
                                       bt(batch["K"])[:, 0], bt(out["aux"]["ref_T_src"]))
  np.testing.assert_array_equal(transferred[0], np.asarray(want))
  # Without a reference prompt, metric tokens exist where transferred points land.
  metric_valid = np.asarray(out["aux"]["metric_valid"])[0]
  np.testing.assert_array_equal(metric_valid, _cells(transferred[0] > 0))
  g_cv = np.asarray(grads["cost_volume"]["abs_fc0"]["kernel"])
  g_pe = np.asarray(grads["prompt_encoder"]["stage0"]["conv0"]["kernel"])
  assert np.all(np.abs(g_cv[4:]).sum(axis=1) > 0)
  assert np.all(np.abs(g_pe[:, :, 2:4]).sum(axis=(0, 1, 3)) > 0)
