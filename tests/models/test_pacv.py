"""Prompt-Anchored Cost Volume (DESIGN §4.3): invariances, the -1 sentinel, masking, wiring,
zero-init equivalence with MVSAnywhere, and the memory bound of the chunked volume."""

import functools
import pathlib

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drivemvs_jax.convert import common
from drivemvs_jax.convert import mvsanywhere as convert_mvsa
from drivemvs_jax.models import cost_volume as cv

DATA_DIR = pathlib.Path(__file__).resolve().parents[1] / "data"
B, H, W, C, D = 2, 12, 16, 16, 8
FX, CX, CY = 14.0, 8.0, 6.0
D_MIN, D_MAX = 1.0, 20.0


def _pose(tx=0.0, ty=0.0, tz=0.0, yaw=0.0):
  """src_T_ref for a source camera at centre (tx, ty, tz) in the reference frame."""
  c, s = np.cos(yaw), np.sin(yaw)
  ref_T_src = np.eye(4)
  ref_T_src[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
  ref_T_src[:3, 3] = [tx, ty, tz]
  return np.linalg.inv(ref_T_src), ref_T_src


def make_inputs(rng, n=3, sources=None):
  """Synthetic inputs; source 2 (if present) sits 3 m ahead, so near planes are behind it."""
  sources = sources or [dict(tx=0.3, yaw=0.05), dict(tx=-0.25, ty=0.1), dict(tz=3.0, tx=0.1)]
  K = np.array([[FX, 0, CX], [0, FX, CY], [0, 0, 1]])
  src_T_ref, ref_T_src = zip(*[_pose(**kw) for kw in sources[:n]])
  f32 = lambda x: np.asarray(x, np.float32)
  prompts = rng.uniform(D_MIN, D_MAX, size=(B, 1 + n, H, W))
  prompts *= rng.uniform(size=prompts.shape) < 0.6
  return dict(
      ref_feat=f32(rng.normal(size=(B, H, W, C))),
      src_feats=f32(rng.normal(size=(B, n, H, W, C))),
      ref_invK=f32(np.broadcast_to(np.linalg.inv(K), (B, 3, 3))),
      src_K=f32(np.broadcast_to(K, (B, n, 3, 3))),
      src_T_ref=f32(np.broadcast_to(np.stack(src_T_ref), (B, n, 4, 4))),
      ref_T_src=f32(np.broadcast_to(np.stack(ref_T_src), (B, n, 4, 4))),
      view_valid=np.ones((B, n), bool),
      min_depth=f32(np.full(B, D_MIN)), max_depth=f32(np.full(B, D_MAX)),
      prompts=f32(prompts))


def _args(inp):
  return tuple(inp[k] for k in ("ref_feat", "src_feats", "ref_invK", "src_K", "src_T_ref",
                                "ref_T_src", "view_valid", "min_depth", "max_depth",
                                "prompts"))


@functools.lru_cache(maxsize=None)
def _fn(pacv: bool):
  model = cv.CostVolume(num_planes=D, pacv=pacv, plane_chunk=4)
  return jax.jit(lambda v, *a: model.apply(v, *a, return_metadata=True))


def _abs_params(rng):
  """Random (non-zero) absolute-branch params, so the invariance tests exercise it."""
  return {"abs_fc0": {"kernel": rng.normal(size=(4, 16)), "bias": rng.normal(size=16) * 0.1},
          "abs_fc1": {"kernel": rng.normal(size=(16, 16)) / 4, "bias": rng.normal(size=16) * 0.1},
          "fusion_abs": {"kernel": rng.normal(size=(16, 2)) / 4}}


@pytest.fixture(scope="module")
def mvsa_params():
  """MVSAnywhere's relative MLP from the public vectors (46 -> 32 -> 32 -> 2)."""
  vf = common.load_vector_file(DATA_DIR / "cost_volume_public.safetensors")
  variables, _ = convert_mvsa.convert_cost_volume(vf.params)
  return variables["params"]


@pytest.fixture(scope="module")
def pacv_params(mvsa_params):
  rng = np.random.default_rng(7)
  params = {**mvsa_params, **_abs_params(rng)}
  return {"params": jax.tree.map(lambda x: np.asarray(x, np.float32), params)}


def _cost(params, inp, pacv=True):
  cost, aux = _fn(pacv)(params, *_args(inp))
  return np.asarray(cost), jax.tree.map(np.asarray, aux)


def test_permuting_source_views_leaves_cost_unchanged(pacv_params):
  inp = make_inputs(np.random.default_rng(0))
  perm = [2, 0, 1]
  permuted = dict(inp)
  for k in ("src_feats", "src_K", "src_T_ref", "ref_T_src", "view_valid"):
    permuted[k] = inp[k][:, perm]
  permuted["prompts"] = inp["prompts"][:, [0] + [p + 1 for p in perm]]
  a, _ = _cost(pacv_params, inp)
  b, _ = _cost(pacv_params, permuted)
  assert np.abs(a).max() > 0.1
  np.testing.assert_allclose(b, a, atol=1e-5, rtol=1e-5)


def test_padded_view_changes_nothing(pacv_params):
  rng = np.random.default_rng(1)
  base = make_inputs(rng, n=2)
  garbage = make_inputs(rng, n=3, sources=[{}, {}, dict(tx=40.0, ty=-7.0, yaw=1.0)])
  padded = {}
  for k in ("src_feats", "src_K", "src_T_ref", "ref_T_src", "view_valid"):
    padded[k] = np.concatenate([base[k], garbage[k][:, 2:]], axis=1)
  padded["view_valid"][:, 2] = False
  padded["prompts"] = np.concatenate([base["prompts"], garbage["prompts"][:, 3:]], axis=1)
  padded = {**base, **padded}
  model2 = cv.CostVolume(num_planes=D, pacv=True, plane_chunk=4)
  want, _ = jax.jit(model2.apply)(pacv_params, *_args(base))
  got, _ = _cost(pacv_params, padded)
  np.testing.assert_allclose(got, np.asarray(want), atol=1e-5, rtol=1e-5)


def _np_min_pool(prompt, valid, factor, out_hw):
  out = np.zeros(prompt.shape[:-2] + out_hw)
  for idx in np.ndindex(prompt.shape[:-2]):
    for i in range(out_hw[0]):
      for j in range(out_hw[1]):
        cell = prompt[idx][i * factor:(i + 1) * factor, j * factor:(j + 1) * factor]
        ok = valid[idx][i * factor:(i + 1) * factor, j * factor:(j + 1) * factor] & (cell > 0)
        out[idx + (i, j)] = cell[ok].min() if ok.any() else 0.0
  return out


@pytest.mark.parametrize("hw", [(48, 64), (51, 66), (50, 63)])
def test_min_pool_prompts_matches_numpy_and_matching_size(hw):
  from drivemvs_jax.models import matching_encoder as me  # pylint: disable=g-import-not-at-top
  rng = np.random.default_rng(hw[0])
  prompt = rng.uniform(1, 50, size=(2,) + hw) * (rng.uniform(size=(2,) + hw) < 0.2)
  valid = rng.uniform(size=prompt.shape) < 0.8
  got = np.asarray(cv.min_pool_prompts(jnp.asarray(prompt, jnp.float32), 4,
                                       valid=jnp.asarray(valid)))
  assert got.shape[-2:] == me.output_hw(*hw)
  np.testing.assert_allclose(got, _np_min_pool(prompt, valid, 4, got.shape[-2:]), rtol=1e-6)


def test_invalid_prompt_values_change_nothing(pacv_params):
  rng = np.random.default_rng(2)
  inp = make_inputs(rng)
  full = rng.uniform(D_MIN, D_MAX, size=(B, 4, 4 * H, 4 * W)).astype(np.float32)
  valid = rng.uniform(size=full.shape) < 0.1
  pooled = cv.min_pool_prompts(jnp.asarray(full), 4, valid=jnp.asarray(valid))
  junk = np.where(valid, full, rng.choice([np.nan, -5.0, 1e6, 0.0], size=full.shape))
  pooled_junk = cv.min_pool_prompts(jnp.asarray(junk, jnp.float32), 4, valid=jnp.asarray(valid))
  np.testing.assert_array_equal(np.asarray(pooled_junk), np.asarray(pooled))
  a, _ = _cost(pacv_params, {**inp, "prompts": np.asarray(pooled)})
  b, _ = _cost(pacv_params, {**inp, "prompts": np.asarray(pooled_junk)})
  np.testing.assert_array_equal(a, b)
  assert np.isfinite(a).all()


def test_sentinel_exactly_where_invalid(pacv_params):
  """a_r, a_j are -1 exactly where the prompt is invalid / off-image / behind; float64 ref."""
  inp = make_inputs(np.random.default_rng(3))
  _, aux = _cost(pacv_params, inp)
  abs_in = aux["abs_input"]  # [B, N, D, h, w, 4]
  planes = aux["depth_planes"].astype(np.float64)  # [B, D]
  n = inp["src_feats"].shape[1]
  ref_p = inp["prompts"][:, 0].astype(np.float64)
  # Reference cost.
  want_r = np.where(ref_p[:, None] > 0,
                    np.abs(np.log(planes[:, :, None, None]) - np.log(np.where(
                        ref_p > 0, ref_p, 1.0))[:, None]), -1.0)
  for j in range(n):
    np.testing.assert_allclose(abs_in[:, j, ..., 0], want_r, atol=1e-5)
    np.testing.assert_array_equal(abs_in[:, j, ..., 2], np.broadcast_to(
        (ref_p > 0)[:, None], want_r.shape).astype(np.float32))
  # Source cost: project in float64.
  xs, ys = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
  pix = np.stack([xs, ys, np.ones_like(xs)], -1)
  rays = pix @ inp["ref_invK"][0].astype(np.float64).T  # [h, w, 3]
  checked_invalid = 0
  for bi in range(B):
    for j in range(n):
      T = inp["src_T_ref"][bi, j].astype(np.float64)
      K = inp["src_K"][bi, j].astype(np.float64)
      pts = planes[bi][:, None, None, None] * rays  # [D, h, w, 3]
      cam = (pts @ T[:3, :3].T + T[:3, 3]) @ K.T
      z = cam[..., 2]
      u = cam[..., 0] / np.where(np.abs(z) > 1e-8, z, 1.0)
      v = cam[..., 1] / np.where(np.abs(z) > 1e-8, z, 1.0)
      ui, vi = np.floor(u).astype(int), np.floor(v).astype(int)
      inside = (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
      src_p = inp["prompts"][bi, 1 + j].astype(np.float64)
      sampled = np.where(inside, src_p[np.clip(vi, 0, H - 1), np.clip(ui, 0, W - 1)], 0.0)
      valid = inside & (z > 0) & (sampled > 0)
      # Skip projections within 1e-3 px of a pixel boundary (float32 may round either way).
      clear = (np.abs(u - np.round(u)) > 1e-3) & (np.abs(v - np.round(v)) > 1e-3)
      got = abs_in[bi, j, ..., 1]
      assert ((got == -1.0) == ~valid)[clear].all()
      np.testing.assert_array_equal(abs_in[bi, j, ..., 3][clear], valid[clear])
      want = np.abs(np.log(np.where(valid, z, 1)) - np.log(np.where(valid, sampled, 1)))
      np.testing.assert_allclose(got[valid & clear], want[valid & clear], atol=1e-4)
      checked_invalid += int((~valid & clear & (z <= 0)).sum())
  assert checked_invalid > 0  # some hypotheses really are behind source 2


def test_no_valid_view_gives_zero_and_no_nan(pacv_params):
  inp = make_inputs(np.random.default_rng(4))
  inp["view_valid"][1] = False
  cost, _ = _cost(pacv_params, inp)
  assert np.isfinite(cost).all()
  np.testing.assert_array_equal(cost[1], 0.0)
  assert np.abs(cost[0]).max() > 0
  model = cv.CostVolume(num_planes=D, pacv=True, plane_chunk=4)
  grads = jax.jit(jax.grad(lambda p: jnp.sum(model.apply(p, *_args(inp), train=True)[0])))(
      pacv_params)
  assert all(np.isfinite(np.asarray(g)).all() for g in jax.tree.leaves(grads))


def test_zero_init_pacv_equals_mvsanywhere(mvsa_params):
  """Initialised PACV + converted MVSAnywhere weights == MVSAnywhere (pacv=False)."""
  inp = make_inputs(np.random.default_rng(5))
  model = cv.CostVolume(num_planes=D, pacv=True, plane_chunk=4)
  init = jax.jit(lambda *a: model.init(jax.random.key(0), *a))(*_args(inp))
  init = jax.tree.map(np.asarray, nn.meta.unbox(init))
  assert np.all(init["params"]["fusion_abs"]["kernel"] == 0)
  assert np.abs(init["params"]["abs_fc0"]["kernel"]).max() > 0
  vf = common.load_vector_file(DATA_DIR / "cost_volume_public.safetensors")
  variables, report = convert_mvsa.convert_cost_volume(vf.params, template=init)
  assert sorted(report.missing) == sorted(
      f"params/{m}/{p}" for m, p in [("abs_fc0", "kernel"), ("abs_fc0", "bias"),
                                     ("abs_fc1", "kernel"), ("abs_fc1", "bias"),
                                     ("fusion_abs", "kernel")])
  with_pacv, aux = _cost(variables, inp, pacv=True)
  without, _ = _cost({"params": mvsa_params}, inp, pacv=False)
  assert np.abs(aux["abs_input"]).max() > 0  # the absolute branch did see prompts
  np.testing.assert_allclose(with_pacv, without, atol=1e-6, rtol=0)


def _wired_params():
  """Score = 10 - a_r - a_j + 2 valid_j (the absolute cost is penalised); uniform weights."""
  z = lambda *s: np.zeros(s, np.float32)
  abs_fc0 = z(4, 16)
  abs_fc0[:, 0] = [-1.0, -1.0, 0.0, 2.0]
  b0 = z(16)
  b0[0] = 10.0
  fusion_abs = z(16, 2)
  fusion_abs[0, 0] = 1.0
  return {"params": {
      "rel_fc0": {"kernel": z(46, 32), "bias": z(32)},
      "rel_fc1": {"kernel": z(32, 32), "bias": z(32)},
      "fusion_rel": {"kernel": z(32, 2), "bias": z(2)},
      "abs_fc0": {"kernel": abs_fc0, "bias": b0},
      "abs_fc1": {"kernel": np.eye(16, dtype=np.float32), "bias": z(16)},
      "fusion_abs": {"kernel": fusion_abs}}}


@pytest.mark.parametrize("use_ref_prompt", [True, False])
def test_best_plane_follows_the_prompt(use_ref_prompt):
  """Textureless fronto-parallel plane; the argmax plane tracks the prompt's depth."""
  sources = [dict(tx=0.3), dict(tx=-0.3), dict(tx=0.2, ty=0.1)]
  inp = make_inputs(np.random.default_rng(6), sources=sources)
  inp["ref_feat"] = np.zeros_like(inp["ref_feat"])
  inp["src_feats"] = np.zeros_like(inp["src_feats"])
  params = _wired_params()
  planes = None
  for k in (2, 5):
    if planes is None:
      _, aux = _cost(params, inp)
      planes = aux["depth_planes"][0]
    depth = planes[k] * 1.03  # near plane k, not on it
    prompts = np.full_like(inp["prompts"], depth)  # a fronto-parallel plane in every view
    if not use_ref_prompt:
      prompts[:, 0] = 0.0
    cost, aux = _cost(params, {**inp, "prompts": prompts})
    best = np.argmax(cost, axis=-1)
    centre = best[:, 3:-3, 4:-4]  # pixels whose true plane projects into every source
    np.testing.assert_array_equal(centre, k)


def test_memory_of_full_size_volume_is_far_below_the_metadata_tensor(capsys):
  """640x480 config: matching 120x160, 7 sources, 64 planes; compile only, no run."""
  n, h, w, d = 7, 120, 160, 64
  s = jax.ShapeDtypeStruct
  f32 = jnp.float32
  args = (s((1, h, w, 16), f32), s((1, n, h, w, 16), f32), s((1, 3, 3), f32),
          s((1, n, 3, 3), f32), s((1, n, 4, 4), f32), s((1, n, 4, 4), f32), s((1, n), jnp.bool_),
          s((1,), f32), s((1,), f32), s((1, 1 + n, h, w), f32))
  model = cv.CostVolume(num_planes=d, pacv=True)
  params = jax.eval_shape(lambda *a: model.init(jax.random.key(0), *a), *args)
  compiled = jax.jit(lambda p, *a: model.apply(p, *a)[0]).lower(params, *args).compile()
  temp = compiled.memory_analysis().temp_size_in_bytes
  full_meta = n * d * h * w * 46 * 4
  with capsys.disabled():
    print(f"\n[cost volume memory] plane_chunk={model.plane_chunk}: temp "
          f"{temp / 2**20:.0f} MiB vs full metadata {full_meta / 2**20:.0f} MiB")
  assert temp < 0.25 * full_meta
